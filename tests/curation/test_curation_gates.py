"""Pre-filter gates at their thresholds, on constructed inputs (paper appendix A.1.1)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.curation.hands import HandDetection, SideTracker, box_from_landmarks, suppress_duplicates
from services.curation.prefilter import (CameraGate, PrefilterConfig, box_valid, calibrate_min_area,
                                         camera_gate_decision, grid_points, hand_gate, segments_from_valid,
                                         similarity_translation)

CFG = PrefilterConfig()


def det(x0, y0, x1, y1, score=0.9, side="left") -> HandDetection:
    return HandDetection(np.array([x0, y0, x1, y1], float), score, side)


def square(area: float, cx: float = 0.5, cy: float = 0.7) -> HandDetection:
    s = np.sqrt(area) / 2
    return det(cx - s, cy - s, cx + s, cy + s)


def test_paper_numbers_are_the_defaults():
    assert (CFG.grid_points, CFG.lookback, CFG.max_translation_frac) == (128, 15, 0.10)
    assert (CFG.min_score, CFG.min_area, CFG.max_area, CFG.min_hands, CFG.min_invalid_run) == (0.30, 0.02, 0.50, 2, 3)
    assert CFG.region == (0.075, 0.075, 0.925, 1.0)


def test_grid_has_128_points_inside_the_image():
    g = grid_points(960, 540)
    assert g.shape == (128, 2)
    assert g[:, 0].min() > 0 and g[:, 0].max() < 960 and g[:, 1].min() > 0 and g[:, 1].max() < 540


@pytest.mark.parametrize("frac,ok", [(0.0999, True), (0.10, True), (0.1001, False)])
def test_camera_gate_translation_boundary(frac, ok):
    assert camera_gate_decision(frac * 960, 960, 128).ok is ok


def test_similarity_translation_is_centre_relative():
    rng = np.random.default_rng(0)
    pts = rng.uniform([0, 0], [960, 540], (128, 2))
    c = np.array([480, 270])
    # a pure rotation about the image centre translates nothing; a shift of 50 px is 50 px
    a = np.radians(5)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    t, inl = similarity_translation(pts, (pts - c) @ R.T + c, c)
    assert np.linalg.norm(t) < 1e-3 and inl == 128
    t, _ = similarity_translation(pts, pts + [30, 40], c)
    assert np.linalg.norm(t) == pytest.approx(50, abs=1e-3)


def _textured(h=540, w=960, seed=0):
    """Noise at several scales, like a real scene, so every pyramid level has texture."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for k in (4, 8, 16, 32, 64):
        img += cv2.resize(rng.standard_normal((max(2, h // k), max(2, w // k))).astype(np.float32), (w, h),
                          interpolation=cv2.INTER_CUBIC)
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return cv2.GaussianBlur(img.astype(np.uint8), (3, 3), 0)


@pytest.mark.parametrize("shift_frac,ok", [(0.085, True), (0.115, False)])
def test_camera_gate_on_images_tracked_15_frames_back(shift_frac, ok):
    """A camera panning steadily: the gate looks 15 frames back and compares with 10 %."""
    big = _textured(700, 1400)
    gate = CameraGate(CFG)
    per = shift_frac * 960 / 15
    res = None
    for i in range(16):
        x = int(round(200 + i * per))
        res = gate(np.ascontiguousarray(big[80:620, x:x + 960]))
    assert res.translation_frac == pytest.approx(round(15 * per) / 960, abs=0.004)
    assert res.ok is ok


def test_camera_gate_fails_when_tracking_is_lost():
    gate = CameraGate(CFG)
    gate(_textured(seed=1))
    r = gate(np.zeros((540, 960), np.uint8))
    assert not r.ok


@pytest.mark.parametrize("score,ok", [(0.2999, False), (0.30, True), (0.31, True)])
def test_confidence_boundary(score, ok):
    d = square(0.05)
    d.score = score
    assert box_valid(d, CFG)[0] is ok


@pytest.mark.parametrize("area,ok", [(0.0199, False), (0.0201, True), (0.4999, True), (0.5001, False)])
def test_area_boundary(area, ok):
    assert box_valid(square(area, cy=0.6), CFG)[0] is ok


def test_area_counts_only_the_part_inside_the_image():
    # 0.3 x 0.1 box, half of it below the image: 0.015 inside -> too small
    assert box_valid(det(0.4, 0.95, 0.7, 1.05), CFG) == (False, "too small")


@pytest.mark.parametrize("box,ok", [
    ((0.0, 0.3, 0.0749, 0.6), False),   # left of the region
    ((0.0, 0.3, 0.0751, 0.6), True),    # just touches it
    ((0.9249, 0.3, 1.0, 0.6), True),
    ((0.9251, 0.3, 1.0, 0.6), False),   # right of the region
    ((0.3, 0.0, 0.6, 0.0749), False),   # above the region
    ((0.3, 0.0, 0.6, 0.0751), True),
    ((0.3, 0.9, 0.6, 1.0), True),       # the region reaches the bottom edge
])
def test_lower_central_region_boundary(box, ok):
    # widen small boxes so the area rule does not interfere
    d = det(*box)
    x0, y0, x1, y1 = d.box
    assert (x1 - x0) * (y1 - y0) >= 0.02
    assert box_valid(d, CFG)[0] is ok


def test_hand_gate_needs_two_valid_hands():
    good = [square(0.05, 0.3), square(0.05, 0.7)]
    assert hand_gate(good, CFG).ok
    assert not hand_gate(good[:1], CFG).ok
    small = square(0.01, 0.7)
    r = hand_gate([good[0], small], CFG)
    assert not r.ok and r.n_valid == 1 and r.reasons == ["too small"]
    assert hand_gate([good[0], small, good[1]], CFG).ok  # a bystander's small hand does not matter


@pytest.mark.parametrize("inside, dropped", [(1.0, True), (0.81, True), (0.79, False), (0.3, False)])
def test_the_same_hand_reported_twice_counts_once(inside, dropped):
    """A box that lies mostly (>= 0.8 of its area) inside a higher-scoring one is that hand again:
    without this a one-hand frame passed the two-hand rule."""
    outer = det(0.50, 0.50, 0.80, 0.90, score=0.95, side="right")
    x0 = 0.80 - inside * 0.12  # a 0.12 x 0.2 box, ``inside`` of its width within the outer box
    inner = det(x0, 0.60, x0 + 0.12, 0.80, score=0.90, side="left")
    assert hand_gate([inner, outer], CFG).ok  # both boxes valid on their own
    got = suppress_duplicates([inner, outer])
    assert got[0] is outer and (len(got) == 1) == dropped
    assert hand_gate(got, CFG).ok is (not dropped)


def test_separate_hands_are_not_suppressed():
    hands = [det(0.20, 0.60, 0.45, 0.95, 0.8), det(0.40, 0.55, 0.70, 0.95, 0.9, "right")]  # touching, overlapping a little
    assert suppress_duplicates(hands) == [hands[1], hands[0]]
    assert suppress_duplicates([]) == []


def test_segments_cut_only_at_three_invalid_frames():
    v = np.ones(40, bool)
    v[10:12] = False  # two invalid frames: kept inside the segment
    v[20:23] = False  # three: cut
    segs = segments_from_valid(v, 3, 1)
    assert [(s.start, s.stop) for s in segs] == [(0, 20), (23, 40)]


def test_segments_trim_invalid_ends_and_drop_short_ones():
    v = np.array([0, 1, 1, 1, 0, 0, 0, 1, 1, 0, 1, 1, 1, 1, 0], bool)
    assert [(s.start, s.stop) for s in segments_from_valid(v, 3, 1)] == [(1, 4), (7, 14)]
    assert [(s.start, s.stop) for s in segments_from_valid(v, 3, 4)] == [(7, 14)]
    assert segments_from_valid(np.zeros(10, bool)) == []


def test_box_from_landmarks_pads_each_side():
    xy = np.array([[0.4, 0.5], [0.6, 0.7]])
    np.testing.assert_allclose(box_from_landmarks(xy, 0.15), [0.37, 0.47, 0.63, 0.73])


def test_side_tracker_keeps_identities_when_hands_pass_each_other():
    st = SideTracker()
    a = st([det(0.2, 0.5, 0.3, 0.7, side="right"), det(0.6, 0.5, 0.7, 0.7, side="right")])
    assert [d.side for d in a] == ["left", "right"]
    # hands move towards each other; labels from the classifier are swapped: continuity wins
    b = st([det(0.33, 0.5, 0.43, 0.7, side="right"), det(0.47, 0.5, 0.57, 0.7, side="left")])
    assert [d.side for d in b] == ["left", "right"]
    # a lone hand takes the side whose last position is nearest
    c = st([det(0.48, 0.5, 0.58, 0.7, side="left", score=0.99)])
    assert c[0].side == "right"


def test_calibrate_min_area_keeps_most_operator_boxes():
    areas = np.linspace(0.01, 0.05, 101)
    assert calibrate_min_area(areas, 0.05) == pytest.approx(0.012)
    with pytest.raises(ValueError):
        calibrate_min_area(np.zeros(0))
