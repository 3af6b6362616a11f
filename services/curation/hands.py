"""Hand detectors behind one interface: MediaPipe (CPU default) and a YOLO/WiLoR slot.

One detector pass serves two stages: the pre-filter's hand gate needs boxes and confidences, the
4D motion stage needs 21 image landmarks and MediaPipe's metric "world" landmarks per hand. A
detector that gives only boxes (YOLO) leaves the landmarks empty and needs a hand reconstructor
(HaWoR/WiLoR slot in :mod:`services.curation.motion`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Literal, Protocol

import cv2
import numpy as np

Side = Literal["left", "right"]


@dataclass
class HandDetection:
    box: np.ndarray  # (4,) x0, y0, x1, y1, normalised to [0, 1] of the image
    score: float
    side: Side | None = None
    landmarks_px: np.ndarray | None = None  # (21, 2) pixel coords at work resolution
    landmarks_world: np.ndarray | None = None  # (21, 3) metres, hand-centred (MediaPipe world)

    @property
    def area(self) -> float:
        x0, y0, x1, y1 = self.box
        return float(max(0.0, x1 - x0) * max(0.0, y1 - y0))


class HandDetector(Protocol):
    """Per-frame hand detections for a run of consecutive frames (RGB uint8, work resolution).

    ``reset`` is called at the start of each clip so tracking state never leaks across clips.
    """

    name: str

    def reset(self) -> None: ...

    def detect(self, frames_rgb: list[np.ndarray]) -> list[list[HandDetection]]: ...


def box_from_landmarks(xy_norm: np.ndarray, pad: float) -> np.ndarray:
    """Hand box from normalised landmarks, widened by ``pad`` of its size on every side.

    Landmarks sit inside the hand (fingertip points are mid-nail, the palm edge lies outside
    the knuckle line), so their tight box is smaller than the silhouette box a hand detector
    such as WiLoR's YOLO returns; the padding brings the two onto the same footing for the
    area rule.
    """
    x0, y0 = xy_norm.min(axis=0)
    x1, y1 = xy_norm.max(axis=0)
    w, h = x1 - x0, y1 - y0
    return np.array([x0 - pad * w, y0 - pad * h, x1 + pad * w, y1 + pad * h], dtype=np.float64)


@dataclass
class MediaPipeHandDetector:
    """MediaPipe Hands (offline models in the wheel) in video mode.

    Settings from DESIGN.md section 7: model complexity 1, detection and tracking confidence 0.3;
    complexity 0 with defaults finds about one hand per frame on EgoDex. MediaPipe labels
    handedness for a mirrored selfie image, so ``head_mounted=True`` swaps the labels. The legacy
    graph reports only hands whose presence passed ``min_detection_confidence``; the score we
    expose (and gate on) is the handedness classifier's score of that hand. The same hand reported
    twice (tracked and re-detected) is kept once (:func:`suppress_duplicates`).
    """

    model_complexity: int = 1
    min_detection_confidence: float = 0.3
    min_tracking_confidence: float = 0.3
    max_num_hands: int = 2
    head_mounted: bool = True
    box_pad: float = 0.15
    duplicate_overlap: float = 0.8  # see suppress_duplicates
    name: str = "mediapipe"
    _hands: object | None = field(default=None, init=False, repr=False)

    def _make(self):
        import mediapipe as mp  # heavy import, only when used

        return mp.solutions.hands.Hands(
            static_image_mode=False,
            max_num_hands=self.max_num_hands,
            model_complexity=self.model_complexity,
            min_detection_confidence=self.min_detection_confidence,
            min_tracking_confidence=self.min_tracking_confidence,
        )

    def reset(self) -> None:
        if self._hands is not None:
            self._hands.close()
        self._hands = self._make()

    def close(self) -> None:
        if self._hands is not None:
            self._hands.close()
            self._hands = None

    def detect(self, frames_rgb: list[np.ndarray]) -> list[list[HandDetection]]:
        if self._hands is None:
            self.reset()
        out: list[list[HandDetection]] = []
        for img in frames_rgb:
            h, w = img.shape[:2]
            res = self._hands.process(img)
            dets: list[HandDetection] = []
            lms = res.multi_hand_landmarks or []
            wlms = res.multi_hand_world_landmarks or [None] * len(lms)
            hds = res.multi_handedness or [None] * len(lms)
            for lm, wl, hd in zip(lms, wlms, hds):
                xy = np.array([[p.x, p.y] for p in lm.landmark], dtype=np.float64)
                side: Side | None = None
                score = 1.0
                if hd is not None:
                    c = hd.classification[0]
                    label = c.label.lower()
                    if self.head_mounted:
                        label = "right" if label == "left" else "left"
                    side = label  # type: ignore[assignment]
                    score = float(c.score)
                world = None if wl is None else np.array([[p.x, p.y, p.z] for p in wl.landmark], dtype=np.float64)
                dets.append(HandDetection(box_from_landmarks(xy, self.box_pad), score, side,
                                          xy * np.array([w, h]), world))
            out.append(resolve_sides(suppress_duplicates(dets, self.duplicate_overlap)))
        return out


def suppress_duplicates(dets: list[HandDetection], max_overlap: float = 0.8) -> list[HandDetection]:
    """Drop a detection whose box lies mostly inside a higher-scoring one: the same hand twice.

    In video mode MediaPipe now and then reports a tracked hand and a fresh palm detection of the
    same hand as two hands (a box fully inside the other, IoU 0.6-0.7); the hand gate would count
    them as two hands. A detector with non-maximum suppression (YOLO) reports such a hand once.
    ``max_overlap`` is the intersection over the smaller box's area.
    """
    keep: list[HandDetection] = []
    for d in sorted(dets, key=lambda d: -d.score):
        if all(_overlap_of_smaller(d.box, k.box) < max_overlap for k in keep):
            keep.append(d)
    return keep


def _overlap_of_smaller(a: np.ndarray, b: np.ndarray) -> float:
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    if iw <= 0 or ih <= 0:
        return 0.0
    small = min((a[2] - a[0]) * (a[3] - a[1]), (b[2] - b[0]) * (b[3] - b[1]))
    return float(iw * ih / small) if small > 0 else 0.0


def resolve_sides(dets: list[HandDetection]) -> list[HandDetection]:
    """Two hands with the same label: the one further left in the image is the left hand.

    The handedness classifier often labels both hands alike when one is seen edge-on; in a
    head-mounted view the left hand is almost always the one on the image's left.
    """
    if len(dets) == 2 and dets[0].side == dets[1].side:
        cx = [0.5 * (d.box[0] + d.box[2]) for d in dets]
        li = int(np.argmin(cx))
        dets[li].side = "left"
        dets[1 - li].side = "right"
    return dets


@dataclass
class YoloHandDetector:
    """WiLoR's YOLOv8 hand detector (``detector.pt``) loaded from a local path with ultralytics.

    WiLoR's detector has two classes, 0 = left and 1 = right, and gives boxes only; pair it with a
    hand reconstructor for keypoints. Raises a clear error when the weights or the package are
    missing: nothing is ever downloaded.
    """

    weights: str
    device: str = "cpu"
    conf: float = 0.3
    batch_size: int = 16
    name: str = "yolo-wilor"
    _model: object | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if not os.path.isfile(self.weights):
            raise FileNotFoundError(
                f"YOLO hand detector weights not found at {self.weights!r}; download WiLoR's "
                "detector.pt yourself and pass its local path (nothing is fetched at run time)")
        try:
            from ultralytics import YOLO  # type: ignore[import-not-found]
        except ImportError as e:
            raise ImportError("the YOLO back-end needs the 'ultralytics' package: pip install ultralytics") from e
        self._model = YOLO(self.weights)

    def reset(self) -> None:
        pass

    def detect(self, frames_rgb: list[np.ndarray]) -> list[list[HandDetection]]:
        out: list[list[HandDetection]] = []
        for i in range(0, len(frames_rgb), self.batch_size):
            batch = [cv2.cvtColor(f, cv2.COLOR_RGB2BGR) for f in frames_rgb[i:i + self.batch_size]]
            results = self._model.predict(batch, conf=self.conf, device=self.device, verbose=False)  # type: ignore[union-attr]
            for img, r in zip(batch, results):
                h, w = img.shape[:2]
                dets = []
                for xyxy, c, cls in zip(r.boxes.xyxy.cpu().numpy(), r.boxes.conf.cpu().numpy(),
                                        r.boxes.cls.cpu().numpy()):
                    box = np.asarray(xyxy, dtype=np.float64) / np.array([w, h, w, h])
                    dets.append(HandDetection(box, float(c), "right" if int(cls) == 1 else "left"))
                out.append(dets)
        return out


class SideTracker:
    """Keeps left/right identities consistent over time (stateful; one per clip).

    The handedness classifier is right most of the time when both hands are in view but flips
    on single, edge-on hands. With history, a lone hand takes the side whose last wrist position
    is nearest (within ``max_jump`` of the image width); two hands keep their labels unless
    swapping them is clearly more consistent with the previous frame.
    """

    def __init__(self, max_jump: float = 0.2, memory: int = 15, trust_score: float = 0.9) -> None:
        self.trust_score = trust_score
        self.max_jump = max_jump
        self.memory = memory
        self.reset()

    def reset(self) -> None:
        self.last: dict[str, tuple[np.ndarray, int]] = {}
        self.t = -1

    @staticmethod
    def _center(d: HandDetection) -> np.ndarray:
        return np.array([0.5 * (d.box[0] + d.box[2]), 0.5 * (d.box[1] + d.box[3])])

    def __call__(self, dets: list[HandDetection]) -> list[HandDetection]:
        self.t += 1
        recent = {s: c for s, (c, t) in self.last.items() if self.t - t <= self.memory}
        if len(dets) == 2:
            # Two hands: continuity with the last positions when both are known, else image
            # order. MediaPipe carries a (possibly wrong) label along with a tracked hand, so its
            # labels can come out swapped; crossed arms at the start of a clip are the rarer case.
            c = [self._center(d) for d in dets]
            li = int(np.argmin([p[0] for p in c]))
            if len(recent) == 2:
                keep = np.linalg.norm(c[li] - recent["left"]) + np.linalg.norm(c[1 - li] - recent["right"])
                swap = np.linalg.norm(c[li] - recent["right"]) + np.linalg.norm(c[1 - li] - recent["left"])
                if swap < keep:
                    li = 1 - li
            dets[li].side, dets[1 - li].side = "left", "right"
        elif len(dets) == 1:
            c = self._center(dets[0])
            dist = {s: float(np.linalg.norm(c - p)) for s, p in recent.items()}
            s_near = min(dist, key=dist.get) if dist else None
            if s_near is not None and dist[s_near] < self.max_jump:
                dets[0].side = s_near  # type: ignore[assignment]
            elif dets[0].side is None or dets[0].score < self.trust_score:
                dets[0].side = "left" if c[0] < 0.5 else "right"
        for d in dets:
            if d.side is not None:
                self.last[d.side] = (self._center(d), self.t)
        return dets


def make_detector(kind: str = "mediapipe", weights: str | None = None, **kw) -> HandDetector:
    if kind == "mediapipe":
        return MediaPipeHandDetector(**kw)
    if kind in ("yolo", "wilor", "yolo-wilor"):
        if not weights:
            raise ValueError("the YOLO/WiLoR detector needs weights=<local path to detector.pt>")
        return YoloHandDetector(weights=weights, **kw)
    raise ValueError(f"unknown hand detector {kind!r} (mediapipe, yolo)")
