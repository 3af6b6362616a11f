"""The controller's library core: wrist and hand targets in, 26 joint targets out. No bus here.

Arms run at 100 Hz (:meth:`Controller.step_arms`), hands at 80 Hz (:meth:`Controller.step_hands`);
:meth:`Controller.tick` runs both on their own schedules from one 100 Hz loop, which is how the
in-process stack and the service call it.

Targets arrive as the unified data speaks them: the shifted wrist frame in the camera frame
(``WristTarget(frame='camera')``), hand joints from a glove, or fingertips in the wrist frame from
the policy. The hand-eye calibration and the forward shift are applied here, once
(:class:`~services.controller.calibration.HandEyeCalibration`).

Safety, in order of what can go wrong:

- a malformed target (non-rigid pose, NaN, wrong shape) is refused and counted, the last one stays;
- a target older than ``target_timeout_s`` is stale: the arm/hand holds the pose it has reached
  (the IK target is frozen there) until a fresh target arrives, counted once per stale spell;
- an unreachable target is approached as far as the joint, velocity and collision limits allow;
- every step is capped per joint (arms by the IK's velocity limits, hands by ``max_hand_velocity``).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from services.controller.calibration import HandEyeCalibration
from services.controller.hand import GloveCalibration, GloveMapper, HandRetargeter, RetargetConfig, hand_limits
from services.controller.ik import ArmIK, IKConfig
from services.controller.robot_model import SIDES
from shared import robot
from shared.geometry import pose_to_transform
from shared.schemas import HandTarget, WristTarget


def _rigid(T: np.ndarray, tol: float = 1e-4) -> bool:
    """Fast rigid-transform check for the 100 Hz path (shared.geometry's is general and slower)."""
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return False
    R = T[:3, :3]
    return (abs(R.T @ R - np.eye(3)).max() < tol and abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() < tol
            and np.linalg.det(R) > 0.0)


@dataclass
class ControllerConfig:
    arm_hz: float = 100.0
    hand_hz: float = 80.0
    target_timeout_s: float = 0.25  #: no fresh target for this long -> hold where the robot is
    max_hand_velocity: float = 8.0  #: rad/s per hand joint (RY-H2 closes in about 0.2 s)
    ik: IKConfig = field(default_factory=IKConfig)
    retarget: RetargetConfig = field(default_factory=RetargetConfig)
    glove: GloveCalibration = field(default_factory=GloveCalibration)


@dataclass
class _Target:
    value: np.ndarray
    stamp: float
    kind: str = "pose"  # pose | joints | fingertips
    stale: bool = False


class Controller:
    """Arm IK + hand solvers behind one small API; see the module docstring."""

    def __init__(self, calibration: HandEyeCalibration | None = None, config: ControllerConfig | None = None,
                 retargeter: HandRetargeter | None = None) -> None:
        self.config = cfg = config or ControllerConfig()
        self.calibration = calibration or HandEyeCalibration.factory()
        self.ik = ArmIK(cfg.ik)
        self.glove = GloveMapper(cfg.glove)
        self.retargeter = retargeter or HandRetargeter(cfg.retarget)
        self.hand_lo, self.hand_hi = hand_limits()
        self.counts: Counter[str] = Counter()
        self.rejects: Counter[str] = Counter()
        self._wrist: dict[str, _Target | None] = {s: None for s in SIDES}
        self._hand: dict[str, _Target | None] = {s: None for s in SIDES}
        self._hand_q = {s: np.zeros(6) for s in SIDES}
        self._hand_goal = {s: np.zeros(6) for s in SIDES}
        self._next_hand = 0.0
        self._last_hand_t: float | None = None
        self.reset(np.concatenate([self.ik.home(), np.zeros(12)]), 0.0)

    # ------------------------------------------------------------------ lifecycle
    def reset(self, q_measured: np.ndarray, now: float) -> None:
        """Start from the robot's measured joints (26, shared.robot order); forget all targets."""
        q = np.asarray(q_measured, dtype=np.float64).reshape(robot.NUM_JOINTS)
        self.ik.sync(np.concatenate([q[robot.LEFT_ARM], q[robot.RIGHT_ARM]]))
        for s in SIDES:
            self._hand_q[s] = np.clip(q[robot.HAND_SLICES[s]], self.hand_lo, self.hand_hi)
            self._hand_goal[s] = self._hand_q[s].copy()
            self._wrist[s] = None
            self._hand[s] = None
        self._next_hand = now
        self._last_hand_t = None
        self.counts["resets"] += 1

    # ------------------------------------------------------------------ targets
    def set_wrist_target(self, side: str, T_cam_wrist: np.ndarray, now: float, frame: str = "camera") -> bool:
        """A desired (shifted) wrist pose, in the camera frame (or ``frame='base'``). False if refused."""
        T = np.asarray(T_cam_wrist, dtype=np.float64)
        if side not in SIDES or not _rigid(T):
            self.rejects["wrist_target"] += 1
            return False
        T_flange = self.calibration.flange_in_base(T) if frame == "camera" else T @ self.calibration.T_wrist_flange
        self._wrist[side] = _Target(T_flange, now)
        self.ik.set_target(side, T_flange)
        self.counts["wrist_targets"] += 1
        return True

    def set_hand_joints(self, side: str, q6: np.ndarray, now: float) -> bool:
        """Six hand joint targets (already in robot joint space, e.g. from the glove mapping)."""
        q = np.asarray(q6, dtype=np.float64)
        if side not in SIDES or q.shape != (6,) or not np.all(np.isfinite(q)):
            self.rejects["hand_target"] += 1
            return False
        self._hand[side] = _Target(np.clip(q, self.hand_lo, self.hand_hi), now, "joints")
        self.counts["hand_targets"] += 1
        return True

    def set_glove(self, side: str, angles: np.ndarray, now: float) -> bool:
        """Glove angles -> joint mapping -> hand target (teleoperation without the arbiter)."""
        a = np.asarray(angles, dtype=np.float64)
        if not self.glove.cal.valid(a):
            self.rejects["glove_range"] += 1
            return False
        return self.set_hand_joints(side, self.glove.to_joints(a), now)

    def set_hand_fingertips(self, side: str, tips: np.ndarray, now: float) -> bool:
        """Fingertips (5, 3) in the shifted wrist frame; retargeted at the next hand step."""
        t = np.asarray(tips, dtype=np.float64)
        if side not in SIDES or t.size != 15 or not np.all(np.isfinite(t)) or np.abs(t).max() > 0.5:
            self.rejects["hand_target"] += 1
            return False
        self._hand[side] = _Target(t.reshape(5, 3), now, "fingertips")
        self.counts["hand_targets"] += 1
        return True

    def apply(self, msg: WristTarget | HandTarget, now: float) -> bool:
        """Apply a bus message (already schema-validated)."""
        if isinstance(msg, WristTarget):
            return self.set_wrist_target(msg.side, pose_to_transform(msg.position, msg.quat_wxyz), now, msg.frame)
        if msg.joints is not None:
            return self.set_hand_joints(msg.side, msg.joints, now)
        assert msg.fingertips is not None
        return self.set_hand_fingertips(msg.side, msg.fingertips, now)

    # ------------------------------------------------------------------ control
    def _check_stale(self, targets: dict[str, _Target | None], now: float, name: str) -> dict[str, bool]:
        fresh = {}
        for s in SIDES:
            t = targets[s]
            ok = t is not None and now - t.stamp <= self.config.target_timeout_s
            if t is not None and not ok and not t.stale:
                t.stale = True
                self.counts[f"stale_{name}"] += 1
                if name == "wrist":  # hold where the arm is now, not where the old target was
                    self.ik.set_target(s, self.ik.flange_pose(s))
            fresh[s] = ok
        return fresh

    def step_arms(self, now: float) -> np.ndarray:
        """One 100 Hz IK step; returns the 14 commanded arm joints."""
        self._check_stale(self._wrist, now, "wrist")
        return self.ik.step()

    def step_hands(self, now: float) -> dict[str, np.ndarray]:
        """One 80 Hz hand step: retarget fingertips, move toward the goal under the velocity cap."""
        fresh = self._check_stale(self._hand, now, "hand")
        dt = 1.0 / self.config.hand_hz
        cap = self.config.max_hand_velocity * dt
        for s in SIDES:
            t = self._hand[s]
            if t is not None and fresh[s]:
                if t.kind == "fingertips":
                    self._hand_goal[s] = self.retargeter.solve(s, t.value, self._hand_q[s])
                else:
                    self._hand_goal[s] = t.value
            elif t is not None and t.stale:
                self._hand_goal[s] = self._hand_q[s].copy()
            step = np.clip(self._hand_goal[s] - self._hand_q[s], -cap, cap)
            self._hand_q[s] = np.clip(self._hand_q[s] + step, self.hand_lo, self.hand_hi)
        return {s: self._hand_q[s].copy() for s in SIDES}

    def tick(self, now: float) -> np.ndarray:
        """Arms every call (100 Hz), hands when their 80 Hz schedule is due; returns the 26 targets."""
        self.step_arms(now)
        if now + 1e-9 >= self._next_hand:
            self.step_hands(now)
            self._next_hand = max(self._next_hand + 1.0 / self.config.hand_hz, now - 1.0 / self.config.hand_hz)
            self.counts["hand_steps"] += 1
        self.counts["arm_steps"] += 1
        return self.command()

    def command(self) -> np.ndarray:
        q = np.zeros(robot.NUM_JOINTS)
        arms = self.ik.q
        q[robot.LEFT_ARM], q[robot.RIGHT_ARM] = arms[:7], arms[7:]
        for s in SIDES:
            q[robot.HAND_SLICES[s]] = self._hand_q[s]
        return q

    # ------------------------------------------------------------------ readback
    def hand_joints(self, side: str) -> np.ndarray:
        return self._hand_q[side].copy()

    def commanded_wrist(self, side: str) -> np.ndarray:
        """The shifted wrist pose of the commanded arm configuration, in the camera frame."""
        return self.calibration.wrist_in_camera(self.ik.flange_pose(side))

    def target_wrist(self, side: str) -> np.ndarray | None:
        """The current wrist target in the camera frame (None before the first)."""
        t = self._wrist[side]
        return None if t is None else self.calibration.wrist_in_camera(t.value)

    def status(self) -> dict:
        st = self.ik.stats
        return {"counts": dict(self.counts), "rejects": dict(self.rejects),
                "ik": {"steps": st.steps, "solver_failures": st.solver_failures, "velocity_clipped": st.velocity_clipped,
                       "limit_clipped": st.limit_clipped, "nonfinite": st.nonfinite}}
