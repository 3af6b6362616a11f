"""Post-filter rules at their boundaries (paper appendix A.1.4), on constructed trajectories."""

from __future__ import annotations

import numpy as np
import pytest

from shared.geometry import axis_angle_to_matrix, invert_transform, make_transform
from shared.layout import LEFT, RIGHT, state_vector
from services.curation.postfilter import (PostFilterConfig, camera_stats, canonical_windows, chunk_limit_reasons,
                                          dataset_outliers, frame_level_reasons, iqr_fences)

CFG = PostFilterConfig()
TIPS = np.array([[0.02, 0.0, 0.08 + 0.01 * i] for i in range(5)])


def still_episode(T: int = 60):
    """Camera at the origin, hands 40 cm ahead, nothing moves."""
    T_c_w = np.repeat(np.eye(4)[None], T, 0)
    s = state_vector(make_transform(np.eye(3), [-0.15, 0.1, 0.4]), TIPS, make_transform(np.eye(3), [0.15, 0.1, 0.4]), TIPS)
    return T_c_w, np.repeat(s[None], T, 0), np.ones((T, 2), bool)


def test_paper_numbers_are_the_defaults():
    assert CFG.iqr_k == 2.5
    assert (CFG.max_cam_trans_m, CFG.max_cam_rot_deg) == (0.20, 28.0)
    assert (CFG.max_wrist_trans_m, CFG.max_finger_trans_m, CFG.max_wrist_rot_deg) == (0.30, 0.30, 41.0)
    assert (CFG.chunk_past_s, CFG.chunk_future_frames, CFG.abs_limit_m) == (5.0, 30, 1.5)


def test_a_still_episode_passes():
    T_c_w, S, hv = still_episode()
    assert frame_level_reasons(T_c_w, S, hv) == []
    lo, hi, _ = canonical_windows(T_c_w, S, 30.0)
    assert chunk_limit_reasons(lo, hi) == []


@pytest.mark.parametrize("step,ok", [(0.1999, True), (0.2001, False)])
def test_camera_translation_per_frame(step, ok):
    T_c_w, S, hv = still_episode()
    T_w_c = invert_transform(T_c_w)
    T_w_c[30:, 0, 3] += step  # one jump between frames 29 and 30
    assert (frame_level_reasons(invert_transform(T_w_c), S, hv) == []) is ok


@pytest.mark.parametrize("deg,ok", [(27.9, True), (28.1, False)])
def test_camera_rotation_per_frame(deg, ok):
    T_c_w, S, hv = still_episode()
    R = axis_angle_to_matrix([0, 1, 0], np.radians(deg))
    T_c_w[30:, :3, :3] = R
    r = frame_level_reasons(T_c_w, S, hv)
    assert (r == []) is ok
    if not ok:
        assert "cam_rot" in r[0]


@pytest.mark.parametrize("step,ok", [(0.2999, True), (0.3001, False)])
def test_wrist_translation_per_frame(step, ok):
    T_c_w, S, hv = still_episode()
    S[30:, RIGHT.wrist_pos.start] += step
    assert (frame_level_reasons(T_c_w, S, hv) == []) is ok


@pytest.mark.parametrize("deg,ok", [(40.9, True), (41.1, False)])
def test_wrist_rotation_per_frame(deg, ok):
    T_c_w, S, hv = still_episode()
    R = axis_angle_to_matrix([1, 0, 0], np.radians(deg))
    S[30:, LEFT.wrist_rot6d] = np.concatenate([R[:, 0], R[:, 1]])
    assert (frame_level_reasons(T_c_w, S, hv) == []) is ok


@pytest.mark.parametrize("step,ok", [(0.2999, True), (0.3001, False)])
def test_finger_translation_per_frame(step, ok):
    T_c_w, S, hv = still_episode()
    S[30:, LEFT.fingertips.start + 4] += step  # index tip y
    assert (frame_level_reasons(T_c_w, S, hv) == []) is ok


def test_jumps_across_a_missing_hand_are_not_counted():
    T_c_w, S, hv = still_episode()
    S[30:, RIGHT.wrist_pos.start] += 0.5
    hv[30, 1] = False  # the hand is not observed at the frame where it "jumps"
    assert frame_level_reasons(T_c_w, S, hv) == []
    hv[30, 1] = True
    assert frame_level_reasons(T_c_w, S, hv)


@pytest.mark.parametrize("x,ok", [(1.4999, True), (1.5001, False)])
def test_chunk_absolute_limit_in_the_current_camera_frame(x, ok):
    T_c_w, S, hv = still_episode()
    S[:, LEFT.wrist_pos.start] = x
    lo, hi, _ = canonical_windows(T_c_w, S, 30.0)
    assert (chunk_limit_reasons(lo, hi) == []) is ok


def test_chunk_limit_is_measured_from_the_current_camera_not_the_world():
    """Hands 3 m from the world origin but 40 cm from a camera that walked there: fine."""
    T_c_w, S, hv = still_episode()
    T_w_c = invert_transform(T_c_w)
    T_w_c[:, 0, 3] = 3.0
    S[:, LEFT.wrist_pos.start] += 3.0
    S[:, RIGHT.wrist_pos.start] += 3.0
    lo, hi, _ = canonical_windows(invert_transform(T_w_c), S, 30.0)
    assert chunk_limit_reasons(lo, hi) == []


def test_chunk_windows_see_other_frames_through_the_current_camera():
    """The camera walks 2 m at frame 10 and the hands come along: each frame alone is fine, but the
    windows (5 s back, 30 frames ahead) put the other part of the episode 2 m from the camera."""
    T_c_w, S, hv = still_episode(60)
    T_w_c = invert_transform(T_c_w)
    T_w_c[10:, 0, 3] = 2.0
    S[10:, LEFT.wrist_pos.start] += 2.0
    S[10:, RIGHT.wrist_pos.start] += 2.0
    T_c_w = invert_transform(T_w_c)
    lo, hi, _ = canonical_windows(T_c_w, S, 30.0, PostFilterConfig(chunk_past_s=0.0, chunk_future_frames=0))
    assert chunk_limit_reasons(lo, hi) == []
    lo, hi, _ = canonical_windows(T_c_w, S, 30.0)
    assert chunk_limit_reasons(lo, hi)
    # 9 frames ahead is not enough for frame 0 to see frame 10; frames 1.. see it
    lo, hi, _ = canonical_windows(T_c_w[:10 + 1], S[:11], 30.0, PostFilterConfig(chunk_past_s=0.0, chunk_future_frames=9))
    assert chunk_limit_reasons(lo, hi)  # frame 1 sees frame 10
    lo, hi, _ = canonical_windows(T_c_w[:11], S[:11], 30.0, PostFilterConfig(chunk_past_s=0.0, chunk_future_frames=0))
    assert chunk_limit_reasons(lo, hi) == []


def test_iqr_fences_are_q1_minus_and_q3_plus_2_5_iqr():
    v = np.arange(1, 101, dtype=float)  # q1 = 25.75, q3 = 75.25, iqr = 49.5
    lo, hi = iqr_fences(v, 2.5)
    assert lo == pytest.approx(25.75 - 2.5 * 49.5) and hi == pytest.approx(75.25 + 2.5 * 49.5)


def _episode_stats(key, dataset, trans_per_frame, seed=0):
    T_c_w, S, hv = still_episode(40)
    T_w_c = invert_transform(T_c_w)
    T_w_c[:, 0, 3] = np.arange(40) * trans_per_frame
    T_c_w = invert_transform(T_w_c)
    S[:, LEFT.wrist_pos] = (np.arange(40)[:, None] * trans_per_frame) + np.array([-0.15, 0.1, 0.4])
    S[:, RIGHT.wrist_pos] = (np.arange(40)[:, None] * trans_per_frame) + np.array([0.15, 0.1, 0.4])
    lo, hi, sample = canonical_windows(T_c_w, S, 30.0)
    return {"key": key, "dataset": dataset, "camera_stats": camera_stats(T_c_w), "canon_min": lo,
            "canon_max": hi, "canon_sample": sample}


def test_dataset_iqr_drops_the_outlier_episode_with_its_reason():
    base = [0.001, 0.0012, 0.0011, 0.0009, 0.001, 0.0013, 0.0008, 0.001, 0.0011]
    eps = [_episode_stats(f"e{i}", "ds", v) for i, v in enumerate(base)]
    # fences on trans per frame: q1 0.0009.. q3 0.0011 -> hi = 0.0011 + 2.5 * 0.0002 = 0.0016
    eps.append(_episode_stats("in", "ds", 0.0015))
    eps.append(_episode_stats("out", "ds", 0.01))
    drops, notes = dataset_outliers(eps, CFG)
    assert "out" in drops and "in" not in drops
    assert any("cam_trans_per_frame" in r and "IQR" in r for r in drops["out"])
    assert notes["ds"]["episodes"] == 11


def test_dataset_iqr_is_per_dataset_and_needs_enough_episodes():
    eps = [_episode_stats(f"a{i}", "a", 0.001 * (1 + 0.01 * i)) for i in range(9)]
    eps += [_episode_stats(f"b{i}", "b", 0.01 * (1 + 0.01 * i)) for i in range(9)]  # faster cameras, own fences
    drops, _ = dataset_outliers(eps, CFG)
    assert drops == {}
    drops, notes = dataset_outliers(eps[:3] + [_episode_stats("x", "a", 1.0)], CFG)
    assert drops == {} and "skipped" in notes["a"]


def test_chunk_iqr_flags_a_hand_far_from_the_dataset_distribution():
    eps = [_episode_stats(f"e{i}", "ds", 0.001) for i in range(10)]
    odd = _episode_stats("odd", "ds", 0.001)
    odd["canon_max"] = np.array(odd["canon_max"]).copy()
    odd["canon_max"][LEFT.wrist_pos.start + 2] = 1.2  # the left wrist 1.2 m ahead in some window
    drops, _ = dataset_outliers(eps + [odd], CFG)
    assert list(drops) == ["odd"] and drops["odd"][0].startswith("chunk: left.wrist.pos.z")


def test_hard_head_rotation_threshold_is_optional():
    eps = [_episode_stats("e", "ds", 0.001)]
    eps[0]["camera_stats"]["cam_rot_extent"] = 50.0
    assert dataset_outliers(eps, CFG)[0] == {}
    d, _ = dataset_outliers(eps, PostFilterConfig(max_cam_rot_total_deg=45.0))
    assert "head rotation" in d["e"][0]
