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


@pytest.mark.xfail(strict=True, reason=(
    "manifest says keep, the paper's rules say reject: the head pans >10 % of the width within 15 frames "
    "(camera gate), the left hand leaves the view (hand gate needs two) and MediaPipe loses the reaching "
    "hand for 5 frames; reported to the lead"))
def test_vitra_spray_bottle_kept_under_paper_rules(clip_cache):
    res = clip_cache.curate("vitra__ego4d_03cc49c3_spray_bottle.mp4", **KEEP_KW)
    assert res.report.clips[0]["verdict"] == "kept"


def test_vitra_spray_bottle_fails_both_gates_for_the_stated_reasons(clip_cache):
    res = clip_cache.curate("vitra__ego4d_03cc49c3_spray_bottle.mp4", **KEEP_KW)
    s = res.scan
    assert s.n == 25
    assert np.nanmax(np.where(np.isfinite(s.cam_frac), s.cam_frac, np.nan)) > 0.10
    assert s.hand_ok.mean() < 0.2  # at most one valid hand in most frames: the left hand leaves the view
    # and MediaPipe loses the reaching hand for a run of frames (motion blur), so even a
    # single-hand profile leaves only pieces shorter than the 15-frame minimum
    n_hands = np.array([len(d) for d in s.dets])
    assert (n_hands[10:20] == 0).sum() >= 3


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
