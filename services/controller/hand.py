"""The hand solvers (80 Hz): glove angles -> 6 joints, and fingertip keypoints -> 6 joints.

Two inputs, as in the paper (section 4): during teleoperation the glove's joint angles drive the
hand by a per-joint linear *joint mapping*; during policy inference the predicted fingertips (five
points in the wrist frame, the unified data's hand representation) are retargeted by optimisation.

Retargeting solver, and why not dex-retargeting: this hand's kinematics decouple. Each of the
four fingers is one actuated flexion (the distal joint is coupled) that moves only its own tip, and
the thumb's two joints move only the thumb tip. The least-squares problem

    min_q  sum_f w_f |tip_f(q) - target_f|^2 + lam |q - q_prev|^2,   lo <= q <= hi

is therefore four 1-D problems and one 2-D problem. A precomputed FK table per finger (and a grid
for the thumb) gives the global minimiser to table resolution at the cost of a vectorised argmin
(no local minima, even for far-off human fingertips); a few projected Gauss-Newton steps on the
exact MuJoCo FK then refine it. About 0.1 ms per hand, deterministic, and no extra dependency
(dex-retargeting is not installed here and would need a URDF of this hand).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from services.controller.robot_model import SIDES, build_hand_model
from shared import robot

FINGERS = ("thumb", "index", "middle", "ring", "little")


def hand_limits() -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of the 6 hand joints (thumb_rot, thumb_flex, index, middle, ring, little)."""
    from services.simulator import robot_mjcf as rm

    lo = np.array([rm.THUMB_ROT_RANGE[0], rm.THUMB_FLEX_RANGE[0]] + [rm.FINGER_RANGE[0]] * 4)
    hi = np.array([rm.THUMB_ROT_RANGE[1], rm.THUMB_FLEX_RANGE[1]] + [rm.FINGER_RANGE[1]] * 4)
    return lo, hi


# ============================================================================ glove mapping
@dataclass(frozen=True)
class GloveCalibration:
    """Per-joint glove readings (rad) of the operator's open hand and full closure, RY-H2 order.

    Defaults are typical data-glove readings of an adult hand: thumb opposition about 70 deg,
    thumb flexion 57 deg, finger MCP+PIP flexion reported as one 92 deg angle. ``margin`` is how
    far outside [open, closed] a reading may be before it is rejected as out of range.
    """

    open: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    closed: tuple[float, ...] = (1.2, 1.0, 1.6, 1.6, 1.6, 1.6)
    margin: float = 0.35

    def valid(self, angles: np.ndarray) -> bool:
        a = np.asarray(angles, dtype=np.float64)
        if a.shape != (6,) or not np.all(np.isfinite(a)):
            return False
        lo = np.minimum(self.open, self.closed) - self.margin
        hi = np.maximum(self.open, self.closed) + self.margin
        return bool(np.all((a >= lo) & (a <= hi)))


class GloveMapper:
    """Glove angles -> robot hand joints, linear per joint from the calibration to the joint range."""

    def __init__(self, calibration: GloveCalibration | None = None) -> None:
        self.cal = calibration or GloveCalibration()
        self.lo, self.hi = hand_limits()
        self._open = np.asarray(self.cal.open, dtype=np.float64)
        self._span = np.asarray(self.cal.closed, dtype=np.float64) - self._open
        if np.any(np.abs(self._span) < 1e-3):
            raise ValueError("glove calibration: open and closed readings must differ on every joint")

    def to_joints(self, angles: np.ndarray) -> np.ndarray:
        u = np.clip((np.asarray(angles, dtype=np.float64) - self._open) / self._span, 0.0, 1.0)
        return self.lo + u * (self.hi - self.lo)

    def to_glove(self, joints: np.ndarray) -> np.ndarray:
        """Inverse (for operators and tests): the glove reading that maps to ``joints``."""
        u = (np.clip(np.asarray(joints, dtype=np.float64), self.lo, self.hi) - self.lo) / (self.hi - self.lo)
        return self._open + u * self._span


# ============================================================================ hand FK
class HandFK:
    """Fingertip positions (5, 3) in the shifted wrist frame as a function of the 6 hand joints."""

    def __init__(self, model: mujoco.MjModel | None = None) -> None:
        from services.simulator import robot_mjcf as rm

        self.model = model if model is not None else build_hand_model()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._q = {s: np.array([m.joint(n).qposadr[0] for n in robot.HAND_JOINT_NAMES[s]]) for s in SIDES}
        self._distal = {s: np.array([m.joint(f"{s}_hand_{f}_distal").qposadr[0] for f in FINGERS]) for s in SIDES}
        # distal = coupling * proximal (thumb: thumb_flex; fingers: their own flexion)
        self._coupling = np.array([rm.THUMB_COUPLING] + [rm.FINGER_COUPLING] * 4)
        self._wrist = {s: m.site(robot.WRIST_SITE[s]).id for s in SIDES}
        self._tips = {s: np.array([m.site(n).id for n in robot.FINGERTIP_SITES[s]]) for s in SIDES}

    def tips(self, side: str, q6: np.ndarray) -> np.ndarray:
        q = np.asarray(q6, dtype=np.float64)
        d = self.data
        d.qpos[self._q[side]] = q
        d.qpos[self._distal[side]] = self._coupling * q[[1, 2, 3, 4, 5]]
        mujoco.mj_kinematics(self.model, d)
        w = self._wrist[side]
        R = d.site_xmat[w].reshape(3, 3)
        return (d.site_xpos[self._tips[side]] - d.site_xpos[w]) @ R


# ============================================================================ retargeting
@dataclass
class RetargetConfig:
    finger_step: float = 0.01  #: FK table resolution for the four fingers (rad)
    thumb_step: float = 0.025  #: grid resolution for the thumb's two joints (rad)
    gn_iterations: int = 4
    regularization: float = 1e-7  #: lam (m^2 per rad^2): tie-break toward the previous solution
    weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0)  #: per fingertip, thumb..little
    fd_eps: float = 1e-4


@dataclass
class _Tables:
    finger_q: np.ndarray  # (N,)
    finger_tips: dict[int, np.ndarray] = field(default_factory=dict)  # joint index -> (N, 3)
    thumb_q: np.ndarray | None = None  # (M, 2)
    thumb_tips: np.ndarray | None = None  # (M, 3)


class HandRetargeter:
    """Fingertips in the wrist frame (5, 3) -> 6 hand joints, per side (see the module docstring)."""

    def __init__(self, config: RetargetConfig | None = None, fk: HandFK | None = None) -> None:
        self.config = cfg = config or RetargetConfig()
        self.fk = fk or HandFK()
        self.lo, self.hi = hand_limits()
        self.w = np.asarray(cfg.weights, dtype=np.float64)
        self.tables = {s: self._build(s) for s in SIDES}

    def _build(self, side: str) -> _Tables:
        cfg = self.config
        fq = np.arange(self.lo[2], self.hi[2] + 1e-9, cfg.finger_step)
        t = _Tables(finger_q=fq)
        q = np.zeros(6)
        for j in range(2, 6):
            rows = []
            for v in fq:
                q[:] = 0.0
                q[j] = v
                rows.append(self.fk.tips(side, q)[j - 1])
            t.finger_tips[j] = np.array(rows)
        r = np.arange(self.lo[0], self.hi[0] + 1e-9, cfg.thumb_step)
        f = np.arange(self.lo[1], self.hi[1] + 1e-9, cfg.thumb_step)
        grid = np.array([(a, b) for a in r for b in f])
        tips = []
        for a, b in grid:
            q[:] = 0.0
            q[0], q[1] = a, b
            tips.append(self.fk.tips(side, q)[0])
        t.thumb_q, t.thumb_tips = grid, np.array(tips)
        return t

    def initial_guess(self, side: str, targets: np.ndarray) -> np.ndarray:
        """Global minimiser to table resolution, finger by finger."""
        t = self.tables[side]
        q = np.zeros(6)
        assert t.thumb_tips is not None and t.thumb_q is not None
        q[0:2] = t.thumb_q[int(np.argmin(np.sum((t.thumb_tips - targets[0]) ** 2, axis=1)))]
        for j in range(2, 6):
            q[j] = t.finger_q[int(np.argmin(np.sum((t.finger_tips[j] - targets[j - 1]) ** 2, axis=1)))]
        return q

    def solve(self, side: str, fingertips: np.ndarray, q_prev: np.ndarray | None = None) -> np.ndarray:
        """The 6 joints whose fingertips best match ``fingertips`` (5, 3), within the joint limits."""
        cfg = self.config
        target = np.asarray(fingertips, dtype=np.float64).reshape(5, 3)
        q = self.initial_guess(side, target)
        prev = q.copy() if q_prev is None else np.asarray(q_prev, dtype=np.float64)
        sw = np.sqrt(self.w)[:, None]
        lam = cfg.regularization
        # finger j (joint index) moves tip k: thumb joints 0,1 -> tip 0; joint j>=2 -> tip j-1
        for _ in range(cfg.gn_iterations):
            base = self.fk.tips(side, q)
            r = ((base - target) * sw).ravel()
            J = np.zeros((15, 6))
            for j in range(6):
                dq = q.copy()
                step = cfg.fd_eps if q[j] + cfg.fd_eps <= self.hi[j] else -cfg.fd_eps
                dq[j] += step
                J[:, j] = ((self.fk.tips(side, dq) - base) * sw).ravel() / step
            H = J.T @ J + lam * np.eye(6)
            g = J.T @ r + lam * (q - prev)
            q = np.clip(q - np.linalg.solve(H, g), self.lo, self.hi)
        return q

    def residual(self, side: str, q: np.ndarray, fingertips: np.ndarray) -> np.ndarray:
        """Per-fingertip distance (m) between the FK of ``q`` and the targets."""
        return np.linalg.norm(self.fk.tips(side, q) - np.asarray(fingertips).reshape(5, 3), axis=1)
