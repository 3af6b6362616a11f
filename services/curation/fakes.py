"""Constructed inputs for tests and offline demos: a textured clip and a detector that 'sees' two
hands of a fixed hand model at known camera-frame poses (so reconstruction has a ground truth)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from services.curation.hands import HandDetection, box_from_landmarks
from services.curation.motion import default_intrinsics

# A right hand, palm facing the camera's -z... coordinates in metres, hand-local, MediaPipe order.
_RIGHT = np.array([
    [0.000, 0.000, 0.000],
    [-0.025, -0.020, -0.005], [-0.040, -0.045, -0.010], [-0.050, -0.065, -0.012], [-0.055, -0.085, -0.015],
    [-0.020, -0.085, 0.000], [-0.022, -0.120, -0.008], [-0.023, -0.140, -0.014], [-0.024, -0.160, -0.020],
    [0.000, -0.090, 0.000], [0.000, -0.130, -0.008], [0.000, -0.155, -0.014], [0.000, -0.175, -0.020],
    [0.018, -0.085, 0.000], [0.019, -0.120, -0.008], [0.020, -0.140, -0.014], [0.021, -0.160, -0.020],
    [0.035, -0.075, 0.000], [0.038, -0.100, -0.006], [0.040, -0.115, -0.010], [0.042, -0.130, -0.014],
])


def hand_model(side: str) -> np.ndarray:
    k = _RIGHT.copy()
    if side == "left":
        k[:, 0] *= -1
    return k


def camera_hand(side: str, t: int, fps: float = 30.0) -> np.ndarray:
    """Camera-frame keypoints (21, 3) of a hand moving slowly in front of the camera."""
    x0 = -0.12 if side == "left" else 0.12
    w = 2 * np.pi * 0.5 * t / fps
    c = np.array([x0 + 0.02 * np.sin(w), 0.12 + 0.01 * np.cos(w), 0.45])
    return hand_model(side) + c


def write_clip(path: str | Path, n: int = 40, size: tuple[int, int] = (640, 480), fps: float = 30.0, seed: int = 0) -> Path:
    """A static, textured scene (mp4v): the camera gate passes, features are trackable."""
    rng = np.random.default_rng(seed)
    w, h = size
    img = np.zeros((h, w), np.float32)
    for k in (4, 8, 16, 32):
        img += cv2.resize(rng.standard_normal((h // k, w // k)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    img = ((img - img.min()) / (img.max() - img.min()) * 255).astype(np.uint8)
    bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for _ in range(n):
        vw.write(bgr)
    vw.release()
    return Path(path)


@dataclass
class FakeDetector:
    """Two hands at :func:`camera_hand` poses, projected with the pipeline's default intrinsics."""

    hfov_deg: float = 90.0
    box_pad: float = 0.15
    drop_frames: dict = field(default_factory=dict)  # frame -> sides to leave out
    name: str = "fake"
    t: int = 0

    def reset(self) -> None:
        self.t = 0

    def detect(self, frames_rgb: list[np.ndarray]) -> list[list[HandDetection]]:
        out = []
        for img in frames_rgb:
            h, w = img.shape[:2]
            K = default_intrinsics(w, h, self.hfov_deg)
            dets = []
            for side in ("left", "right"):
                if side in self.drop_frames.get(self.t, ()):
                    continue
                kc = camera_hand(side, self.t)
                px = kc[:, :2] / kc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
                world = kc - kc.mean(axis=0)
                dets.append(HandDetection(box_from_landmarks(px / [w, h], self.box_pad), 0.95, side, px, world))
            out.append(dets)
            self.t += 1
        return out
