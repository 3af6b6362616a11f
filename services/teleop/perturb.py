"""Noise injected into demonstrations (DART, Laskey et al. 2017), so the data shows how to recover.

Scripted demonstrations follow one clean path per seed. A policy trained on them never sees the
states its own small errors lead to, and there it does something the data never taught: in the
session-18 traces the hand stops at the pre-grasp pose 15 cm from the object and never descends.
DART's remedy is to disturb the *executed* motion while recording the operator's *intended* one.
The data then holds off-path states labelled with the way back to the path.

:class:`WristPerturbation` gives each wrist a smooth random offset. :class:`~services.teleop.stack.
RobotStack` adds it to the wrist targets it sends the controller while the operator drives, and
reports the commanded wrists without it. So the recorded action is the operator's command, while
the recorded state and images are where the disturbed robot really is. The offsets are raised-cosine
moves between random points drawn every ``hold_s``. A random walk would add jerk at 100 Hz, and a
smooth path is what a tremor or a servo lag does. The first
``ramp_s`` seconds are undisturbed, so the relative motion mapping engages on the clean pose.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

SIDES = ("left", "right")


@dataclass(frozen=True)
class PerturbConfig:
    sigma_m: float = 0.02  #: std of each translation coordinate of the offset (m)
    hold_s: tuple[float, float] = (0.5, 1.0)  #: time between two offset draws, uniform (s)
    ramp_s: float = 0.5  #: undisturbed start (s)

    def __post_init__(self) -> None:
        if not np.isfinite(self.sigma_m) or self.sigma_m < 0.0:
            raise ValueError(f"perturbation sigma must be a finite length >= 0 m, got {self.sigma_m}")
        if not 0.0 < self.hold_s[0] <= self.hold_s[1]:
            raise ValueError(f"need 0 < hold_s[0] <= hold_s[1], got {self.hold_s}")
        if self.ramp_s < 0.0:
            raise ValueError(f"ramp_s must be >= 0, got {self.ramp_s}")


class WristPerturbation:
    """Per-wrist smooth random translation offsets over one episode (seeded, reproducible)."""

    def __init__(self, config: PerturbConfig, seed: int, task: str = "") -> None:
        self.config = config
        self.rng = np.random.default_rng([int(seed), zlib.crc32(task.encode()), 0xDA27])
        # per side: (segment start time, segment end time, offset at start, offset at end)
        self._seg: dict[str, tuple[float, float, np.ndarray, np.ndarray]] = {
            s: (0.0, config.ramp_s, np.zeros(3), np.zeros(3)) for s in SIDES}
        self.max_norm = 0.0

    def _draw(self) -> np.ndarray:
        return self.rng.normal(0.0, self.config.sigma_m, 3)

    def offset(self, side: str, t: float) -> np.ndarray:
        """The offset (m) of ``side``'s wrist target at time ``t`` (t non-decreasing per side)."""
        if self.config.sigma_m == 0.0:
            return np.zeros(3)
        t0, t1, a, b = self._seg[side]
        while t >= t1:  # next segment: from where the last one ended to a fresh random point
            dur = float(self.rng.uniform(*self.config.hold_s))
            t0, t1, a, b = t1, t1 + dur, b, self._draw()
        self._seg[side] = (t0, t1, a, b)
        w = 0.5 - 0.5 * np.cos(np.pi * (t - t0) / max(t1 - t0, 1e-9))
        off = (1.0 - w) * a + w * b
        self.max_norm = max(self.max_norm, float(np.linalg.norm(off)))
        return off
