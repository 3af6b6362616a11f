"""Pre-filter (paper appendix A.1.1): a camera gate and a hand gate per frame, then segments.

Camera gate: a 128-point grid in frame t is tracked back to frame t-15 with pyramidal
Lucas-Kanade; a similarity transform fitted with RANSAC (``cv2.estimateAffinePartial2D``) must
translate by at most 10 % of the image's longer side. Coordinates are taken relative to the image
centre, so "translation" is the image centre's displacement and does not depend on where the
pixel origin is (a pure in-plane rotation about the centre translates nothing).

Hand gate: a box is valid when score >= 0.30, area in [2 %, 50 %] of the image and it intersects
the lower-central region [0.075, 0.925] x [0.075, 1.0]; a frame passes with >= 2 valid boxes.

Segments: a frame is valid when both gates pass; a run of >= 3 consecutive invalid frames cuts
the clip, shorter runs are kept inside a segment (isolated failures hardly hurt reconstruction).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import cv2
import numpy as np

from services.curation.hands import HandDetection


@dataclass(frozen=True)
class PrefilterConfig:
    grid_points: int = 128
    lookback: int = 15
    max_translation_frac: float = 0.10
    min_score: float = 0.30
    min_area: float = 0.02
    max_area: float = 0.50
    region: tuple[float, float, float, float] = (0.075, 0.075, 0.925, 1.0)  # x0, y0, x1, y1
    min_hands: int = 2
    min_invalid_run: int = 3
    min_segment_frames: int = 15  # 0.5 s at 30 fps; the paper gives none, shorter is useless for h=32 chunks at 1 FPS history
    lk_win: int = 21
    lk_levels: int = 4
    ransac_thresh_px: float = 3.0
    min_tracked: int = 16
    #: fewer RANSAC inliers than this and the fit is not trusted. On low-texture egocentric
    #: scenes (EgoDex) only ~30 of the 128 grid points track at all and 4-10 agree, so the bound
    #: is absolute and small, not a fraction of the grid.
    min_inliers: int = 3


def grid_points(width: int, height: int, n: int = 128) -> np.ndarray:
    """``n`` points on a regular grid with the image's aspect ratio (16 x 8 for 128 on 16:9)."""
    best = None
    for cols in range(1, n + 1):
        if n % cols:
            continue
        rows = n // cols
        err = abs(np.log((cols / rows) / (width / height)))
        if best is None or err < best[0]:
            best = (err, cols, rows)
    _, cols, rows = best  # type: ignore[misc]
    xs = (np.arange(cols) + 0.5) * width / cols
    ys = (np.arange(rows) + 0.5) * height / rows
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.float32)


@dataclass
class CameraGateResult:
    ok: bool
    translation_px: float  # image-centre displacement of the fitted similarity, work pixels
    translation_frac: float  # of the longer side
    inliers: int
    reason: str = ""


def similarity_translation(src: np.ndarray, dst: np.ndarray, center: np.ndarray,
                           thresh: float = 3.0) -> tuple[np.ndarray | None, int]:
    """Fit dst ~ sR src + t (RANSAC) in centre-relative coordinates; return (t, inliers)."""
    M, inl = cv2.estimateAffinePartial2D((src - center).astype(np.float32), (dst - center).astype(np.float32),
                                         method=cv2.RANSAC, ransacReprojThreshold=thresh,
                                         maxIters=2000, confidence=0.99)
    if M is None:
        return None, 0
    return M[:, 2].astype(np.float64), int(inl.sum()) if inl is not None else 0


class CameraGate:
    """Streaming camera gate: feed grayscale frames in order, get one result per frame."""

    def __init__(self, cfg: PrefilterConfig = PrefilterConfig()) -> None:
        self.cfg = cfg
        self._hist: deque[np.ndarray] = deque(maxlen=cfg.lookback + 1)
        self._grid: np.ndarray | None = None
        self._pyr_cache: dict = {}

    def reset(self) -> None:
        self._hist.clear()

    def __call__(self, gray: np.ndarray) -> CameraGateResult:
        cfg = self.cfg
        h, w = gray.shape[:2]
        if self._grid is None or self._grid_shape != (h, w):
            self._grid = grid_points(w, h, cfg.grid_points)
            self._grid_shape = (h, w)
        self._hist.append(gray)
        longer = float(max(h, w))
        if len(self._hist) == 1:
            return CameraGateResult(True, 0.0, 0.0, len(self._grid), "first frame")
        past = self._hist[0]  # up to `lookback` frames back (fewer at the clip start)
        win = (cfg.lk_win, cfg.lk_win)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(gray, past, self._grid, None, winSize=win, maxLevel=cfg.lk_levels,
                                             criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        good = st.ravel() == 1
        if good.sum() < cfg.min_tracked:
            return CameraGateResult(False, float("inf"), float("inf"), int(good.sum()), "tracking lost")
        t, inl = similarity_translation(self._grid[good], p1[good], np.array([w / 2, h / 2]), cfg.ransac_thresh_px)
        if t is None:
            return CameraGateResult(False, float("inf"), float("inf"), 0, "no similarity fit")
        if inl < cfg.min_inliers:
            return CameraGateResult(False, float(np.linalg.norm(t)), float("inf"), inl, "unreliable flow")
        return camera_gate_decision(float(np.linalg.norm(t)), longer, inl, cfg)


def camera_gate_decision(translation_px: float, longer_side: float, inliers: int,
                         cfg: PrefilterConfig = PrefilterConfig()) -> CameraGateResult:
    frac = translation_px / longer_side
    ok = frac <= cfg.max_translation_frac
    return CameraGateResult(ok, translation_px, frac, inliers, "" if ok else "camera moved")


def box_valid(det: HandDetection, cfg: PrefilterConfig = PrefilterConfig()) -> tuple[bool, str]:
    """The paper's three box criteria; the box is clipped to the image before its area is taken."""
    if det.score < cfg.min_score:
        return False, "low confidence"
    x0, y0, x1, y1 = np.clip(det.box, 0.0, 1.0)
    area = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    if area < cfg.min_area:
        return False, "too small"
    if area > cfg.max_area:
        return False, "too large"
    rx0, ry0, rx1, ry1 = cfg.region
    if x1 < rx0 or x0 > rx1 or y1 < ry0 or y0 > ry1:
        return False, "outside lower-central region"
    return True, ""


@dataclass
class HandGateResult:
    ok: bool
    n_valid: int
    n_detected: int
    reasons: list[str] = field(default_factory=list)


def hand_gate(dets: list[HandDetection], cfg: PrefilterConfig = PrefilterConfig()) -> HandGateResult:
    reasons = []
    n = 0
    for d in dets:
        ok, why = box_valid(d, cfg)
        n += ok
        if not ok:
            reasons.append(why)
    return HandGateResult(n >= cfg.min_hands, n, len(dets), reasons)


@dataclass(frozen=True)
class Segment:
    start: int  # first frame, inclusive
    stop: int  # exclusive

    def __len__(self) -> int:
        return self.stop - self.start


def segments_from_valid(valid: np.ndarray, min_invalid_run: int = 3, min_len: int = 1) -> list[Segment]:
    """Cut at runs of >= ``min_invalid_run`` invalid frames; trim invalid frames at the ends.

    Invalid runs shorter than the cut length stay inside a segment. Segments shorter than
    ``min_len`` frames are dropped.
    """
    valid = np.asarray(valid, dtype=bool)
    n = len(valid)
    cut = np.zeros(n, dtype=bool)
    i = 0
    while i < n:
        if not valid[i]:
            j = i
            while j < n and not valid[j]:
                j += 1
            if j - i >= min_invalid_run:
                cut[i:j] = True
            i = j
        else:
            i += 1
    segs: list[Segment] = []
    i = 0
    while i < n:
        if cut[i]:
            i += 1
            continue
        j = i
        while j < n and not cut[j]:
            j += 1
        s, e = i, j
        while s < e and not valid[s]:
            s += 1
        while e > s and not valid[e - 1]:
            e -= 1
        if e - s >= max(1, min_len):
            segs.append(Segment(s, e))
        i = j
    return segs


def calibrate_min_area(operator_areas: np.ndarray, quantile: float = 0.05) -> float:
    """The paper's calibration of the area lower bound, from boxes known to be the operator's.

    The paper labelled small boxes by hand on Egocentric-10K/100K and chose the bound that drops
    most bystanders' hands while keeping the operator's; with boxes that are known to be the
    operator's (a natively annotated dataset, or a manual pass), the bound is the area that keeps
    ``1 - quantile`` of them. Area scales with the camera's field of view, so the bound belongs
    to a dataset (camera), not to the pipeline.
    """
    a = np.asarray(operator_areas, np.float64)
    if len(a) == 0:
        raise ValueError("no operator boxes to calibrate on")
    return float(np.floor(np.quantile(a, quantile) * 1000) / 1000)
