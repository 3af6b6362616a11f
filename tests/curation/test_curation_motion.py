"""4D motion estimation on constructed scenes with a known answer, plus the EgoDex importer."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from shared.geometry import axis_angle_to_matrix, invert_transform, make_transform, world_from_camera_points
from shared.layout import LEFT, RIGHT
from services.curation.fakes import FakeDetector, camera_hand
from services.curation.metrics import ate_mm, rpe_mm, umeyama, w_mpjpe_mm, wa_mpjpe_mm
from services.curation.motion import (CameraHands, LKVisualOdometry, MediaPipePnPHands, NativeDepth, Trajectory,
                                      default_intrinsics, estimate_world_motion, interpolate_gaps, metric_scale,
                                      reject_rotation_flips, states_from_world_keypoints)


def test_pnp_recovers_metric_camera_frame_hands():
    det = FakeDetector()
    img = np.zeros((480, 640, 3), np.uint8)
    dets = det.detect([img] * 3)
    K = default_intrinsics(640, 480, 90)
    h = MediaPipePnPHands().reconstruct(dets, K)
    assert h.valid.all()
    for t in range(3):
        for j, side in enumerate(("left", "right")):
            np.testing.assert_allclose(h.kp[t, j], camera_hand(side, t), atol=1e-4)
    assert np.nanmax(h.reproj_px) < 0.1


def test_rotation_flips_are_rejected_and_interpolated():
    T = 20
    kp = np.stack([np.stack([camera_hand("left", t), camera_hand("right", t)]) for t in range(T)])
    valid = np.ones((T, 2), bool)
    flipped = kp.copy()
    R = axis_angle_to_matrix([0, 0, 1], np.pi)  # hand turned over for one frame
    c = flipped[7, 1].mean(axis=0)
    flipped[7, 1] = (flipped[7, 1] - c) @ R.T + c
    n = reject_rotation_flips(flipped, valid)
    assert n == 1 and not valid[7, 1] and valid[:, 0].all()
    filled, ok = interpolate_gaps(flipped, valid, 3)
    assert ok.all()
    np.testing.assert_allclose(filled[7, 1], kp[7, 1], atol=2e-3)


def test_world_hands_follow_the_papers_formula():
    T_c_w = make_transform(axis_angle_to_matrix([0, 1, 0], 0.3), [0.1, -0.2, 0.3])
    x_w = np.array([[0.2, 0.1, 1.0]])
    x_c = x_w @ T_c_w[:3, :3].T + T_c_w[:3, 3]
    np.testing.assert_allclose(world_from_camera_points(T_c_w, x_c), x_w)


def test_states_are_wrist_pose_and_fingertips_in_the_wrist_frame():
    kp = np.stack([camera_hand("left", 0), camera_hand("right", 0)])[None]
    S = states_from_world_keypoints(kp)
    assert S.shape == (1, 48)
    np.testing.assert_allclose(S[0, LEFT.wrist_pos], kp[0, 0, 0])
    np.testing.assert_allclose(S[0, RIGHT.wrist_pos], kp[0, 1, 0])
    # tips in the wrist frame: the middle tip lies along +z
    tips = S[0, RIGHT.fingertips].reshape(5, 3)
    assert tips[2, 2] > 0.15 and abs(tips[2, 0]) < 0.03


def _render_scene(T: int = 50, seed: int = 0):
    """Random textured blobs at 1-3 m; the camera slides 6 mm a frame and turns a little."""
    rng = np.random.default_rng(seed)
    w, h = 640, 480
    K = default_intrinsics(w, h, 70)
    P = np.c_[rng.uniform(-2.5, 2.5, 900), rng.uniform(-1.8, 1.8, 900), rng.uniform(1.0, 3.0, 900)]
    col = rng.integers(40, 255, 900)
    poses = []
    frames, depths = [], []
    for t in range(T):
        T_w_c = make_transform(axis_angle_to_matrix([0, 1, 0], 0.002 * t), [0.006 * t, 0.001 * t, 0])
        T_c_w = invert_transform(T_w_c)
        pc = P @ T_c_w[:3, :3].T + T_c_w[:3, 3]
        uv = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
        img = np.full((h, w), 20, np.uint8)
        dep = np.full((h, w), np.nan, np.float32)
        for k in np.argsort(-pc[:, 2]):
            if pc[k, 2] > 0.2 and 0 <= uv[k, 0] < w and 0 <= uv[k, 1] < h:
                r = int(np.clip(18 / pc[k, 2], 3, 12))
                cv2.circle(img, (int(uv[k, 0]), int(uv[k, 1])), r, int(col[k]), -1)
                cv2.circle(dep, (int(uv[k, 0]), int(uv[k, 1])), r, float(pc[k, 2]), -1)
        frames.append(cv2.GaussianBlur(img, (5, 5), 0))
        depths.append(dep)
        poses.append(T_w_c)
    return K, frames, np.array(depths), np.array(poses)


@pytest.fixture(scope="module")
def vo_run():
    K, frames, depths, gt = _render_scene()
    vo = LKVisualOdometry()
    vo.reset(K, (640, 480))
    for f in frames:
        vo.step(f, [])
    return K, depths, gt, vo.finish()


def test_visual_odometry_tracks_the_camera_up_to_scale(vo_run):
    K, depths, gt, traj = vo_run
    assert traj.initialized and traj.tracked.mean() > 0.8
    s, R, t = umeyama(traj.T_w_c[:, :3, 3], gt[:, :3, 3])
    path = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum()
    assert ate_mm(traj.T_w_c[:, :3, 3], gt[:, :3, 3]) < 0.05 * path * 1000


def test_metric_scale_from_native_depth_recovers_metric_translation(vo_run):
    K, depths, gt, traj = vo_run
    s, n = metric_scale(traj, NativeDepth(depths, (640, 480)))
    assert n > 500
    est = traj.T_w_c.copy()
    est[:, :3, 3] *= s
    # metric without any alignment: the RPE sees scale errors
    assert rpe_mm(est, gt) < 1.5  # mm per frame, on 6 mm steps
    travelled = np.linalg.norm(est[-1, :3, 3] - est[0, :3, 3])
    assert travelled == pytest.approx(np.linalg.norm(gt[-1, :3, 3] - gt[0, :3, 3]), rel=0.08)


def test_estimate_world_motion_puts_hands_in_world_space():
    T = 10
    kp = np.stack([np.stack([camera_hand("left", t), camera_hand("right", t)]) for t in range(T)])
    hands = CameraHands(kp, np.ones((T, 2), bool), np.zeros((T, 2)))
    T_w_c = np.stack([make_transform(np.eye(3), [0.01 * t, 0, 0]) for t in range(T)])
    traj = Trajectory(T_w_c, np.ones(T, bool), True)
    res = estimate_world_motion(hands, traj, None, smooth_window=1)
    np.testing.assert_allclose(res.kp_world, kp + np.array([0.01, 0, 0]) * np.arange(T)[:, None, None, None])
    assert res.state.shape == (T, 48) and res.action.shape == (T, 48)
    np.testing.assert_allclose(res.action[:-1], res.state[1:])


def test_metrics_are_zero_on_ground_truth_and_see_scale():
    rng = np.random.default_rng(0)
    gt = np.stack([make_transform(axis_angle_to_matrix([0, 1, 0], 0.01 * t), rng.normal(size=3) * 0.01 + [0.002 * t, 0, 0]) for t in range(150)])
    assert rpe_mm(gt, gt) < 1e-9 and ate_mm(gt[:, :3, 3], gt[:, :3, 3]) < 1e-9
    half = gt.copy()
    half[:, :3, 3] *= 0.5
    assert ate_mm(half[:, :3, 3], gt[:, :3, 3]) < 1e-6  # Sim(3) absorbs scale
    assert rpe_mm(half, gt) > 1.0  # RPE does not
    J = rng.normal(size=(150, 12, 3))
    assert wa_mpjpe_mm(J * 2 + 1, J) < 1e-6
    assert w_mpjpe_mm(J + [1, 0, 0], J) < 1e-6
    assert w_mpjpe_mm(J * 1.1, J) > 10


def test_egodex_importer_maps_native_joints(tmp_path):
    from pathlib import Path

    from services.curation.egodex import ARKIT_21, egodex_instructions, load_egodex

    p = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "egocentric" / "egodex__open_close_1.hdf5"
    if not p.is_file():
        pytest.skip("EgoDex sample not found under ../shared/data/egocentric/")
    n = load_egodex(str(p))
    assert len(ARKIT_21) == 21 and n["kp_world"].shape == (171, 2, 21, 3)
    np.testing.assert_allclose(n["T_c_w"][0] @ n["T_w_c"][0], np.eye(4), atol=1e-9)
    assert egodex_instructions(n["attrs"])
    S = states_from_world_keypoints(n["kp_world"])
    # palm lengths from the wrist frame's fingertips are those of a human hand
    tips = S[:, RIGHT.fingertips].reshape(-1, 5, 3)
    assert 0.12 < np.median(np.linalg.norm(tips[:, 2], axis=1)) < 0.22
    # the projected joints land in the image
    K, Tc = n["K"], n["T_c_w"][50]
    pc = n["kp_world"][50, 1] @ Tc[:3, :3].T + Tc[:3, 3]
    uv = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    m = np.median(uv, axis=0)
    assert 0 < m[0] < 1920 and 0 < m[1] < 1080
