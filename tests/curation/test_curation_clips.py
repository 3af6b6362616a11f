"""The real clips of ../shared/data/egocentric: the manifest's rejects are rejected by the pre-filter
and its keeps are kept (one pass per clip per session, at the work resolution of DESIGN.md)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from services.curation.pipeline import prefilter_segments
from services.curation.prefilter import PrefilterConfig, box_valid, calibrate_min_area

REJECT = ["egoblur__aria_gen2_parking_lot_walk.mp4", "egoblur__gen1_thirdperson_selfie_5s.mp4",
          "mmaction2__thirdperson_arm_wrestling.mp4"]

# Rejects only need the hand gate to fail: a smaller work size and fewer frames keep this quick.
REJECT_KW = {"work_long_side": 640, "max_frames": 150}
KEEP_KW = {"work_long_side": 960, "max_frames": 180}


@pytest.mark.parametrize("name", REJECT)
def test_manifest_rejects_are_rejected_by_the_prefilter(clip_cache, name):
    res = clip_cache.curate(name, **REJECT_KW)
    clip = res.report.clips[0]
    assert clip["verdict"] == "rejected"
    assert res.episodes == []
    assert [d["stage"] for d in res.report.drops] == ["prefilter"], res.report.drops
    assert "fewer than two valid hands" in clip["reason"]


@pytest.mark.parametrize("name", ["egodex__open_close_1.mp4", "egodex__basic_pick_and_place_0.mp4",
                                  "lavila__ego4d_3c0dffd0_cooking_stir.mp4"])
def test_manifest_keeps_are_kept_from_video_alone(clip_cache, name):
    """Paper thresholds, MediaPipe, reconstruction from the video only (native annotations ignored)."""
    res = clip_cache.curate(name, **KEEP_KW)
    clip = res.report.clips[0]
    assert clip["verdict"] == "kept", (clip, res.report.drops)
    for ep in res.episodes:
        ep.validate()
        assert len(ep) >= 15
        assert ep.hand_valid.any(axis=0).all()
        assert np.abs(ep.state).max() < 2.0


def _operator_areas(res) -> np.ndarray:
    """Detector boxes on an EgoDex clip: no one else is in these clips, so every hand is the operator's."""
    return np.array([float(np.prod(np.clip(d.box[2:], 0, 1) - np.clip(d.box[:2], 0, 1)))
                     for ds in res.scan.dets for d in ds])


def test_egodex_lid_needs_the_dataset_calibrated_area_bound(clip_cache):
    """EgoDex's wide field of view (105 deg) makes hands small: with the paper's 2 % bound, which it
    calibrated on Egocentric-10K's cameras, one hand of the lid clip is too small in most frames.
    Calibrating the bound as the paper did (keep 95 % of the operator's boxes) on the EgoDex clips
    keeps the clip, and the calibrated bound still rejects the manifest's rejects."""
    name = "egodex__add_remove_lid_0.mp4"
    res = clip_cache.curate(name, **KEEP_KW)
    assert res.report.clips[0]["verdict"] == "rejected"
    small = [why for ds in res.scan.dets for d in ds for ok, why in [box_valid(d)] if not ok]
    assert small and set(small) == {"too small"}
    areas = np.concatenate([_operator_areas(clip_cache.curate(n, **KEEP_KW)) for n in
                            ("egodex__add_remove_lid_0.mp4", "egodex__basic_pick_and_place_0.mp4",
                             "egodex__open_close_1.mp4")])
    min_area = calibrate_min_area(areas, 0.05)
    assert 0.002 < min_area < 0.02
    egodex = replace(PrefilterConfig(), min_area=min_area)
    _, segs = prefilter_segments(res.scan, egodex)
    assert segs and max(len(s) for s in segs) >= 30
    for rej in REJECT:
        r = clip_cache.curate(rej, **REJECT_KW)
        assert prefilter_segments(r.scan, egodex)[1] == [], rej
    # end to end with the calibrated profile
    res2 = clip_cache.curate(name, prefilter=egodex, **KEEP_KW)
    assert res2.report.clips[0]["verdict"] == "kept", res2.report.drops


VITRA = "vitra__ego4d_03cc49c3_spray_bottle.mp4"


@pytest.mark.xfail(strict=True, reason=(
    "manifest says keep; the paper's rules reject it and no faithful reading of them keeps it. Hand gate "
    "(>= 2 valid hands per frame): only the right hand is in view (VITRA's own annotation marks the left hand "
    "invalid in all 25 frames), so no frame can pass; MediaPipe's second detections are the right hand twice "
    "(frames 2 and 5, now suppressed) or a 0.8-1.1 % false positive on the bottle top (frames 5-13, under the 2 % "
    "area bound). Camera gate: the head turns 17-36 deg within 15 frames from frame 8 on (VITRA's camera poses); "
    "the LK similarity translation is 0.14-0.22 of the longer side in frames 11-14 and 18-24 (bound 0.10). "
    "Details in services/curation/README.md"))
def test_vitra_spray_bottle_kept_under_paper_rules(clip_cache):
    res = clip_cache.curate(VITRA, **KEEP_KW)
    assert res.report.clips[0]["verdict"] == "kept"


def _vitra_pose_shift(ann: dict, lookback: int = 15) -> np.ndarray:
    """Image-centre displacement over ``lookback`` frames implied by VITRA's camera rotations, as a
    fraction of the 480 px longer side (the camera gate's quantity for a rotating head)."""
    K = np.array(ann["intrinsics"], float) * np.array([[480 / 1440], [368 / 1080], [1]])
    E = np.asarray(ann["extrinsics"], float)  # world to camera
    out = []
    for t in range(len(E)):
        p = max(0, t - lookback)
        d = E[p][:3, :3] @ E[t][:3, :3].T @ np.array([0.0, 0.0, 1.0])  # frame t's optical axis, in camera p
        out.append(np.hypot(K[0, 0] * d[0] / d[2], K[1, 1] * d[1] / d[2]) / 480)
    return np.array(out)


def test_vitra_spray_bottle_fails_both_gates_for_the_stated_reasons(clip_cache):
    res = clip_cache.curate(VITRA, **KEEP_KW)
    s = res.scan
    assert s.n == 25 and s.work_size == (480, 368)  # native size: the 960 work side never upscales
    # the clip's own (pseudo) ground truth: one hand in view the whole time
    ann_path = res.report.clips[0]["path"].replace(".mp4", "_annotation.npy")
    ann = np.load(ann_path, allow_pickle=True).item()
    assert not np.asarray(ann["left"]["kept_frames"]).any() and np.asarray(ann["right"]["kept_frames"]).all()
    # hand gate: never two valid hands; confidence is never what decides (every score >= 0.30)
    n_valid = np.array([sum(box_valid(d)[0] for d in ds) for ds in s.dets])
    assert n_valid.max() <= 1 and not s.hand_ok.any()
    assert all(d.score >= 0.30 for ds in s.dets for d in ds)
    n_hands = np.array([len(d) for d in s.dets])
    assert (n_hands[10:20] == 0).sum() >= 3  # MediaPipe loses the reaching hand (motion blur, image edge)
    # camera gate: the head turns; the poses put the 15-frame centre shift over 10 % from frame 8 on,
    # and the LK fit measures over 10 % in most of those frames
    shift = _vitra_pose_shift(ann)
    assert (shift[8:] > 0.10).all() and shift.max() > 0.25
    frac = np.where(np.isfinite(s.cam_frac), s.cam_frac, np.inf)
    assert (frac[8:] > 0.10).sum() >= 8 and (frac[:8] <= 0.10).all()
    assert prefilter_segments(s, PrefilterConfig())[1] == []


def test_egodex_native_import_keeps_all_three(clip_cache):
    """The importer path: native joints give the boxes, no detector or reconstruction runs."""
    for name in ("egodex__add_remove_lid_0.mp4", "egodex__basic_pick_and_place_0.mp4", "egodex__open_close_1.mp4"):
        res = clip_cache.curate(name, use_native=True, **KEEP_KW)
        assert res.report.clips[0]["verdict"] == "kept", (name, res.report.drops)
        ep = res.episodes[0]
        assert ep.instruction_source == "native" and ep.instructions
        assert ep.provenance["trajectory"] == "native"
        # world = the first camera of the segment
        np.testing.assert_allclose(ep.T_c_w[0], np.eye(4), atol=1e-6)
