"""Differential IK for both arms with mink (paper section 4: "inverse kinematics computed via mink").

One QP per 10 ms tick over the 14 arm joints, as in mink's dual-arm examples:

- a :class:`mink.FrameTask` per flange (position and orientation costs),
- a low-cost :class:`mink.PostureTask` toward the home posture (resolves the 7-DoF redundancy the
  same way every time: elbows out, wrists centred),
- :class:`mink.ConfigurationLimit` (joint limits), :class:`mink.VelocityLimit` (per-joint speed,
  so any target, however far, is approached at a bounded rate and never jumped to), and
  :class:`~services.controller.collision.SeparationLimit` (mink's collision-avoidance rows with
  per-tick units and recovery) between the two forearms/hands and between each forearm/hand and
  the table top.

The solver integrates its own configuration (the commanded joints), like mink's teleoperation
examples; :meth:`ArmIK.sync` re-seeds it from measured joints (at reset, after a hold). Unreachable
targets are a least-squares compromise inside the limits: the arm goes as far as it can and stops.
After the QP, every step is checked again (finite, within the per-step cap and the joint limits)
so a solver hiccup can never command a jump; anything clipped or refused is counted.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import mink
import mujoco
import numpy as np

from services.controller.collision import SeparationLimit
from services.controller.robot_model import SIDES, arm_limits, avoid_geoms, build_arm_model
from shared import robot

#: Joint speed caps (rad/s), shoulder to wrist: near the RM75's rated speeds (180-225 deg/s), a bit
#: under them so the position servos can follow.
DEFAULT_MAX_VELOCITY = (2.6, 2.6, 3.0, 3.0, 3.4, 3.4, 3.4)


@dataclass
class IKConfig:
    dt: float = 0.01  #: control period (100 Hz)
    position_cost: float = 1.0  #: per metre
    orientation_cost: float = 0.5  #: per radian
    posture_cost: float = 1e-2  #: keeps the elbows up and out; biases the reached pose by < 1 mm (2e-2: ~3 mm)
    frame_lm_damping: float = 1e-3
    damping: float = 1e-5  #: global Levenberg-Marquardt damping of the QP
    max_velocity: tuple[float, ...] = DEFAULT_MAX_VELOCITY
    arm_min_distance: float = 0.02  #: closest the two forearms/hands may come (m)
    table_min_distance: float = 0.005  #: closest a forearm/palm may come to the table top (m)
    detection_distance: float = 0.08  #: pairs farther apart than this are not constrained
    collision_gain: float = 0.5  #: fraction of the remaining gap (d - d_min) that may close per tick
    collision_avoidance: bool = True
    solver: str = "daqp"
    posture: tuple[float, ...] | None = None  #: 14 arm joints; None = the robot's home


@dataclass
class IKStats:
    steps: int = 0
    solver_failures: int = 0
    velocity_clipped: int = 0
    limit_clipped: int = 0
    nonfinite: int = 0
    refused: Counter[str] = field(default_factory=Counter)


class ArmIK:
    """mink differential IK over the 14 arm joints; targets are flange poses in the robot base."""

    def __init__(self, config: IKConfig | None = None, model: mujoco.MjModel | None = None) -> None:
        self.config = cfg = config or IKConfig()
        self.model = model if model is not None else build_arm_model()
        self.configuration = mink.Configuration(self.model)
        self.lower, self.upper = arm_limits(self.model)
        self.frame_tasks = {
            s: mink.FrameTask(f"{s}_flange", "site", position_cost=cfg.position_cost,
                              orientation_cost=cfg.orientation_cost, lm_damping=cfg.frame_lm_damping)
            for s in SIDES
        }
        self.posture_task = mink.PostureTask(self.model, cost=cfg.posture_cost)
        home = self.home() if cfg.posture is None else np.asarray(cfg.posture, dtype=np.float64)
        self.posture_task.set_target(home)
        self.tasks = [*self.frame_tasks.values(), self.posture_task]
        vmax = np.array(cfg.max_velocity * 2, dtype=np.float64)
        names = robot.ARM_JOINT_NAMES["left"] + robot.ARM_JOINT_NAMES["right"]
        self.max_step = vmax * cfg.dt
        self.limits: list[mink.Limit] = [
            mink.ConfigurationLimit(self.model),
            mink.VelocityLimit(self.model, dict(zip(names, vmax, strict=True))),
        ]
        self.geoms = avoid_geoms(self.model)
        if cfg.collision_avoidance:
            table = self.model.geom("table_top").id
            L, R = self.geoms["left"], self.geoms["right"]
            self.arm_limit = SeparationLimit(self.model, [(a, b) for a in L for b in R], min_distance=cfg.arm_min_distance,
                                             detection_distance=cfg.detection_distance, gain=cfg.collision_gain)
            self.table_limit = SeparationLimit(self.model, [(a, table) for a in L + R],
                                               min_distance=cfg.table_min_distance,
                                               detection_distance=cfg.detection_distance, gain=cfg.collision_gain)
            self.limits += [self.arm_limit, self.table_limit]
        self.stats = IKStats()
        self._site = {s: self.model.site(f"{s}_flange").id for s in SIDES}
        self.sync(home)

    # ------------------------------------------------------------------ state
    @staticmethod
    def home() -> np.ndarray:
        from services.simulator import robot_mjcf as rm

        return np.array(rm.HOME_ARM_Q["left"] + rm.HOME_ARM_Q["right"], dtype=np.float64)

    @property
    def q(self) -> np.ndarray:
        """The commanded arm joints (14, shared.robot order: left then right)."""
        return self.configuration.q.copy()

    def sync(self, q_arms: np.ndarray) -> None:
        """Re-seed the solver's configuration (e.g. from measured joints), clipped into the limits."""
        q = np.clip(np.asarray(q_arms, dtype=np.float64).reshape(14), self.lower, self.upper)
        self.configuration.update(q)
        for s in SIDES:
            self.frame_tasks[s].set_target(self.configuration.get_transform_frame_to_world(f"{s}_flange", "site"))

    def flange_pose(self, side: str, q_arms: np.ndarray | None = None) -> np.ndarray:
        """T_base_flange (4x4) at the solver's configuration, or at ``q_arms`` (scratch FK)."""
        if q_arms is None:
            data = self.configuration.data
        else:
            data = self._scratch_data()
            data.qpos[:] = q_arms
            mujoco.mj_kinematics(self.model, data)
        i = self._site[side]
        T = np.eye(4)
        T[:3, :3] = data.site_xmat[i].reshape(3, 3)
        T[:3, 3] = data.site_xpos[i]
        return T

    def _scratch_data(self) -> mujoco.MjData:
        if not hasattr(self, "_scratch"):
            self._scratch = mujoco.MjData(self.model)
        return self._scratch

    def min_distances(self, q_arms: np.ndarray | None = None, cutoff: float = 0.5) -> dict[str, float]:
        """Signed distances (m): closest left-right pair and closest arm/palm-table pair."""
        data = self.configuration.data if q_arms is None else self._scratch_data()
        if q_arms is not None:
            data.qpos[:] = q_arms
            mujoco.mj_kinematics(self.model, data)
        fromto = np.zeros(6)
        d_arm = min(mujoco.mj_geomDistance(self.model, data, a, b, cutoff, fromto)
                    for a in self.geoms["left"] for b in self.geoms["right"])
        table = self.model.geom("table_top").id
        d_table = min(mujoco.mj_geomDistance(self.model, data, a, table, cutoff, fromto)
                      for a in self.geoms["left"] + self.geoms["right"])
        return {"arms": float(d_arm), "table": float(d_table)}

    # ------------------------------------------------------------------ control
    def set_target(self, side: str, T_base_flange: np.ndarray) -> None:
        self.frame_tasks[side].set_target(mink.SE3.from_matrix(np.asarray(T_base_flange, dtype=np.float64)))

    def step(self) -> np.ndarray:
        """One QP toward the current targets; returns the new commanded arm joints (14)."""
        cfg = self.config
        self.stats.steps += 1
        q0 = self.configuration.q.copy()
        try:
            v = mink.solve_ik(self.configuration, self.tasks, cfg.dt, cfg.solver, damping=cfg.damping,
                              limits=self.limits)
        except mink.NoSolutionFound:
            self.stats.solver_failures += 1
            return q0
        dq = v * cfg.dt
        if not np.all(np.isfinite(dq)):
            self.stats.nonfinite += 1
            return q0
        over = np.abs(dq) > self.max_step + 1e-9
        if over.any():
            self.stats.velocity_clipped += 1
            dq = np.clip(dq, -self.max_step, self.max_step)
        q = q0 + dq
        out = (q < self.lower) | (q > self.upper)
        if out.any():
            self.stats.limit_clipped += 1
            q = np.clip(q, self.lower, self.upper)
        self.configuration.update(q)
        return q.copy()

    def errors(self, side: str, T_target: np.ndarray) -> tuple[float, float]:
        """(position error m, rotation error rad) of the solver's flange against a target."""
        T = self.flange_pose(side)
        dp = float(np.linalg.norm(T[:3, 3] - T_target[:3, 3]))
        R = T[:3, :3].T @ T_target[:3, :3]
        ang = float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))
        return dp, ang
