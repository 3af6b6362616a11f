"""Validation of operator signals before they can move the robot (issue 4, "bad input").

Schema validation already drops malformed and non-finite messages at the codec. What a schema
cannot know is physics and devices:

- a tracker pose that moved farther in one sample than a human hand can (``max_speed``; a fast
  human reach peaks at about 2-3 m/s, wrist rotation at about 15-20 rad/s) is a tracking glitch;
  it is rejected and the last good pose is kept. If the jumped-to pose then stays put for
  ``reacquire_samples`` consistent samples (a tracker that re-acquired after occlusion), the guard
  accepts it and flags a *re-anchor*: the arbiter re-engages its relative mapping there, so the
  robot never follows the jump;
- glove angles outside the calibrated range (plus a margin) are rejected, the last good kept;
- pedal events are debounced: a press within ``pedal_debounce_s`` of the last accepted toggle is
  rejected (a storm of presses toggles at most once per debounce interval); releases are ignored.

Everything rejected is counted by cause (these counters go into the arbiter's status).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from services.controller.hand import GloveCalibration
from shared.geometry import rotation_angle


@dataclass
class GuardConfig:
    max_speed: float = 4.0  #: m/s; above any human hand motion
    max_angular_speed: float = 25.0  #: rad/s
    min_dt: float = 0.005  #: samples closer than this are judged as if this far apart
    reacquire_samples: int = 10
    reacquire_tolerance: float = 0.01  #: m: how still a re-acquired tracker must be
    pedal_debounce_s: float = 0.3
    glove: GloveCalibration = GloveCalibration()


class InputGuard:
    def __init__(self, config: GuardConfig | None = None) -> None:
        self.config = config or GuardConfig()
        self.rejects: Counter[str] = Counter()
        self.reanchors: Counter[str] = Counter()
        self._last_pose: dict[str, tuple[np.ndarray, float]] = {}
        self._candidate: dict[str, list[np.ndarray]] = {}
        self._last_glove: dict[str, np.ndarray] = {}
        self._last_toggle: float | None = None

    def reset(self) -> None:
        self._last_pose.clear()
        self._candidate.clear()
        self._last_glove.clear()
        self._last_toggle = None

    def tracker(self, side: str, T: np.ndarray, t: float) -> tuple[np.ndarray | None, bool]:
        """(accepted pose or None, reanchor). None: rejected, keep using the previous pose."""
        cfg = self.config
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            self.rejects["tracker_nonfinite"] += 1
            return None, False
        last = self._last_pose.get(side)
        if last is None:
            self._last_pose[side] = (T, t)
            return T, False
        T0, t0 = last
        dt = max(t - t0, cfg.min_dt)
        dp = float(np.linalg.norm(T[:3, 3] - T0[:3, 3]))
        da = float(rotation_angle(T0[:3, :3].T @ T[:3, :3]))
        if dp <= cfg.max_speed * dt and da <= cfg.max_angular_speed * dt:
            self._candidate.pop(side, None)
            self._last_pose[side] = (T, t)
            return T, False
        self.rejects["tracker_jump"] += 1
        cand = self._candidate.setdefault(side, [])
        if cand and np.linalg.norm(cand[-1][:3, 3] - T[:3, 3]) > cfg.reacquire_tolerance:
            cand.clear()
        cand.append(T)
        if len(cand) >= cfg.reacquire_samples:
            self._candidate.pop(side, None)
            self._last_pose[side] = (T, t)
            self.reanchors[side] += 1
            return T, True
        return None, False

    def glove(self, side: str, angles: np.ndarray) -> np.ndarray | None:
        a = np.asarray(angles, dtype=np.float64)
        if not self.config.glove.valid(a):
            self.rejects["glove_range"] += 1
            return None
        self._last_glove[side] = a
        return a

    def pedal(self, pressed: bool, t: float) -> bool:
        """True if this event toggles the mode (an accepted press)."""
        if not pressed:
            return False
        if self._last_toggle is not None and t - self._last_toggle < self.config.pedal_debounce_s:
            self.rejects["pedal_debounce"] += 1
            return False
        self._last_toggle = t
        return True
