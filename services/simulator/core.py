"""The simulator's library core: reset a seeded task, step joint targets, observe, check success.

Usable in one process with no bus (data generation and evaluation run faster than real time
through it); the Zenoh service in ``service.py`` is a thin wrapper that paces it in real time.

One control step is ``control_dt`` (10 ms, the arm controller's 100 Hz) made of
``control_dt / PHYSICS_DT`` physics steps (5 at 500 Hz). Joint targets are the 26 numbers of
``shared.robot.JOINT_NAMES`` (position actuators); they persist until the next command.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from services.simulator import robot_mjcf as rm
from services.simulator.cameras import CameraFrame, CameraRenderer, extrinsics, intrinsics
from services.simulator.groundtruth import HandGroundTruth
from services.simulator.scene import PHYSICS_DT, SceneBuilder
from services.simulator.tasks import TASKS, InvalidSeed, Task, UnknownTask, World, make_task
from shared import robot

DEFAULT_CONTROL_DT = 0.01
SETTLE_TIME = 0.1  #: physics time run at reset so that objects rest before t = 0
TIME_EPS = 1e-6  #: simulated time accumulates rounding error: 2500 x 0.002 s is 4.9999999 s
HOME_NOISE = 0.02  #: rad, per arm joint, seeded: episodes do not all start from the same pose


class SimulatorError(Exception):
    """Base class of the simulator's own errors."""


class InvalidCommand(SimulatorError, ValueError):
    """A joint command that cannot be applied (wrong length or type, NaN/inf); nothing was changed."""

    def __init__(self, cause: str, message: str) -> None:
        super().__init__(message)
        self.cause = cause


class NotReset(SimulatorError, RuntimeError):
    """step/observe before the first reset."""


@dataclass
class SimStats:
    """Counters for the status message (DESIGN.md: every reject is counted by cause)."""

    resets: int = 0
    control_steps: int = 0
    commands: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    clamped_commands: int = 0
    clamped_joints: int = 0
    physics_warnings: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {"resets": self.resets, "control_steps": self.control_steps, "commands": self.commands,
                "rejected": dict(self.rejected), "clamped_commands": self.clamped_commands,
                "clamped_joints": self.clamped_joints, "physics_warnings": self.physics_warnings}


@dataclass(frozen=True)
class TaskState:
    name: str
    seed: int
    category: str
    instruction: str
    hand: str
    elapsed: float
    time_limit: float
    progress: float
    success: bool
    failure: bool

    @property
    def timed_out(self) -> bool:
        return self.elapsed >= self.time_limit - TIME_EPS

    @property
    def done(self) -> bool:
        return self.success or self.failure or self.timed_out


@dataclass
class JointState:
    """Commanded joints in shared.robot order: position, velocity, current target, actuator effort."""

    position: np.ndarray
    velocity: np.ndarray
    target: np.ndarray
    effort: np.ndarray
    names: tuple[str, ...] = robot.JOINT_NAMES


@dataclass
class Observation:
    time_ns: int  #: simulated time since the episode started
    step: int  #: control steps since reset
    joints: JointState
    state: np.ndarray  #: 48-D hand state, world frame (shared.layout)
    frames: dict[str, CameraFrame]
    task: TaskState


@dataclass(frozen=True)
class StepResult:
    time: float
    success: bool
    failure: bool
    done: bool


class Simulator:
    """The bimanual tabletop robot in MuJoCo, one seeded task per episode."""

    def __init__(
        self,
        *,
        image_size: tuple[int, int] | None = (320, 240),
        cameras: Sequence[str] = robot.CAMERAS,
        depth: bool = True,
        control_dt: float = DEFAULT_CONTROL_DT,
    ) -> None:
        """``image_size`` is (width, height) of rendered frames, or None for no rendering at all."""
        substeps = control_dt / PHYSICS_DT
        if substeps < 1 or abs(substeps - round(substeps)) > 1e-9:
            raise ValueError(f"control_dt must be a multiple of the physics step {PHYSICS_DT}")
        unknown = [c for c in cameras if c not in robot.CAMERAS]
        if unknown:
            raise ValueError(f"unknown cameras {unknown}; available: {list(robot.CAMERAS)}")
        if image_size is not None:
            w, h = image_size
            if not (0 < w <= rm.DEFAULT_IMAGE_SIZE[0] and 0 < h <= rm.DEFAULT_IMAGE_SIZE[1]):
                raise ValueError(f"image_size must be at most {rm.DEFAULT_IMAGE_SIZE}, got {image_size}")
        self.image_size = image_size
        self.cameras = tuple(cameras)
        self.depth = depth
        self.control_dt = control_dt
        self.substeps = int(round(substeps))
        self.stats = SimStats()
        self._renderer: CameraRenderer | None = None
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self.task: Task | None = None
        self.world: World | None = None
        self._step = 0
        self.instruction = ""
        self.lower, self.upper = rm.joint_limits()

    # ------------------------------------------------------------------ episodes
    @staticmethod
    def task_names() -> list[str]:
        return sorted(TASKS)

    def reset(self, task: str, seed: int, *, instruction_level: int | None = None) -> Observation:
        """Build and settle the scene of ``task`` for ``seed``; the same pair always gives the same state.

        Raises :class:`UnknownTask` (listing the valid names) or :class:`InvalidSeed`.
        """
        t = make_task(task, seed)
        scene = SceneBuilder(**t.scene_kwargs())
        t.build(scene)
        model = scene.compile()
        data = mujoco.MjData(model)
        rng = np.random.default_rng([int(seed), 0x5EED])  # robot start and instruction choice
        self._qadr = np.array([model.joint(n).qposadr[0] for n in robot.JOINT_NAMES])
        self._dadr = np.array([model.joint(n).dofadr[0] for n in robot.JOINT_NAMES])
        home = self.home_targets()
        home[robot.LEFT_ARM] += rng.uniform(-HOME_NOISE, HOME_NOISE, robot.ARM_DOF)
        home[robot.RIGHT_ARM] += rng.uniform(-HOME_NOISE, HOME_NOISE, robot.ARM_DOF)
        data.qpos[self._qadr] = home
        data.ctrl[:] = home
        for name, value in t.initial_joints().items():
            data.qpos[model.joint(name).qposadr[0]] = value
        mujoco.mj_forward(model, data)
        for _ in range(int(round(SETTLE_TIME / PHYSICS_DT))):
            mujoco.mj_step(model, data)
        data.time = 0.0
        mujoco.mj_forward(model, data)
        self.model, self.data, self.task = model, data, t
        self.world = World(model, data)
        self.gt = HandGroundTruth(model)
        self._cam_ids = {c: model.camera(c).id for c in self.cameras}
        self._warnings = int(data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
        t.bind(self.world)
        level = instruction_level if instruction_level is not None else int(rng.integers(1, 4))
        options = t.instructions().level(level)
        self.instruction = options[int(rng.integers(len(options)))]
        self._step = 0
        self.stats.resets += 1
        if self._renderer is not None:
            self._renderer.bind(model)
        return self.observe()

    def home_targets(self) -> np.ndarray:
        """The nominal home joint vector (26) in shared.robot order."""
        q = np.zeros(robot.NUM_JOINTS)
        for side in ("left", "right"):
            q[robot.ARM_SLICES[side]] = rm.HOME_ARM_Q[side]
            q[robot.HAND_SLICES[side]] = rm.HAND_HOME
        return q

    # ------------------------------------------------------------------ control
    def _require(self) -> tuple[mujoco.MjModel, mujoco.MjData, Task, World]:
        if self.model is None or self.data is None or self.task is None or self.world is None:
            raise NotReset("call reset(task, seed) first")
        return self.model, self.data, self.task, self.world

    def set_targets(self, joint_targets: Sequence[float] | np.ndarray) -> int:
        """Validate and apply a 26-vector of joint targets; returns how many joints were clamped.

        Wrong length or type and non-finite values raise :class:`InvalidCommand` (counted by cause,
        nothing applied); values outside the joint limits are clamped to them (counted).
        """
        _, data, _, _ = self._require()
        self.stats.commands += 1
        try:
            q = np.asarray(joint_targets, dtype=np.float64)
        except (TypeError, ValueError):
            self.stats.rejected["type"] += 1
            raise InvalidCommand("type", f"joint targets must be {robot.NUM_JOINTS} numbers") from None
        if q.shape != (robot.NUM_JOINTS,):
            self.stats.rejected["shape"] += 1
            raise InvalidCommand("shape", f"joint targets must have shape ({robot.NUM_JOINTS},), got {q.shape}")
        if not np.all(np.isfinite(q)):
            self.stats.rejected["non_finite"] += 1
            bad = [robot.JOINT_NAMES[i] for i in np.nonzero(~np.isfinite(q))[0]]
            raise InvalidCommand("non_finite", f"non-finite joint targets for {bad}")
        clipped = np.clip(q, self.lower, self.upper)
        n = int(np.count_nonzero(clipped != q))
        if n:
            self.stats.clamped_commands += 1
            self.stats.clamped_joints += n
        data.ctrl[:] = clipped
        return n

    def step(self, joint_targets: Sequence[float] | np.ndarray | None = None, n: int = 1) -> StepResult:
        """Advance ``n`` control steps, optionally after applying new targets (else hold the current ones)."""
        model, data, task, world = self._require()
        if joint_targets is not None:
            self.set_targets(joint_targets)
        for _ in range(n):
            mujoco.mj_step(model, data, nstep=self.substeps)
            task.update(world)
            self._step += 1
        self.stats.control_steps += n
        w = int(data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
        if w != self._warnings:  # MuJoCo reset the state after a divergence: count it, keep going
            self.stats.physics_warnings += w - self._warnings
            self._warnings = w
        ok, bad = task.success(world), task.failure(world)
        return StepResult(data.time, ok, bad, ok or bad or data.time >= task.time_limit - TIME_EPS)

    # ------------------------------------------------------------------ observation
    @property
    def time(self) -> float:
        """Simulated seconds since the episode started."""
        return float(self._require()[1].time)

    @property
    def steps(self) -> int:
        """Control steps since the episode started."""
        return self._step

    def joint_state(self) -> JointState:
        _, data, _, _ = self._require()
        return JointState(data.qpos[self._qadr].copy(), data.qvel[self._dadr].copy(), data.ctrl.copy(),
                          data.actuator_force.copy())

    def hand_state(self) -> np.ndarray:
        """The 48-D world-frame state from the wrist and fingertip sites."""
        self._require()
        return self.gt.state(self.data)

    def render(self, cameras: Sequence[str] | None = None) -> dict[str, CameraFrame]:
        model, data, _, _ = self._require()
        if self.image_size is None:
            raise SimulatorError("rendering is disabled (image_size=None)")
        if self._renderer is None:
            self._renderer = CameraRenderer(*rm.DEFAULT_IMAGE_SIZE)
        w, h = self.image_size
        t_ns = int(round(data.time * 1e9))
        frames = {}
        for cam in cameras or self.cameras:
            rgb, depth = self._renderer.render(model, data, cam, w, h, depth=self.depth)
            frames[cam] = CameraFrame(cam, rgb, depth, intrinsics(model, cam, w, h).K, extrinsics(data, self._cam_ids[cam]),
                                      t_ns)
        return frames

    def camera_calibration(self, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """(K, T_c_w) of a camera at the configured image size, without rendering."""
        model, data, _, _ = self._require()
        w, h = self.image_size or rm.DEFAULT_IMAGE_SIZE
        return intrinsics(model, camera, w, h).K, extrinsics(data, model.camera(camera).id)

    def observe(self, render: bool | None = None) -> Observation:
        """Joint state, ground truth and (if rendering is on, or ``render=True``) both cameras' frames."""
        _, data, _, _ = self._require()
        do_render = (self.image_size is not None) if render is None else render
        frames = self.render() if do_render else {}
        return Observation(int(round(data.time * 1e9)), self._step, self.joint_state(), self.hand_state(), frames,
                           self.task_state())

    def success(self) -> bool:
        _, _, task, world = self._require()
        return bool(task.success(world))

    def task_state(self) -> TaskState:
        _, data, task, world = self._require()
        return TaskState(
            name=task.name, seed=task.seed, category=task.category.value, instruction=self.instruction, hand=task.hand,
            elapsed=float(data.time), time_limit=task.time_limit, progress=float(task.progress(world)),
            success=bool(task.success(world)), failure=bool(task.failure(world)),
        )

    def privileged(self) -> dict[str, Any]:
        """Privileged task information for scripted experts (issue 4): targets, goal, hand, objects.

        Poses are world-frame; ``sites`` names the frames an expert controls (``flange`` is the
        hand's mounting frame, ``wrist`` the shifted wrist of the 48-D state).
        """
        _, _, task, world = self._require()
        info = task.privileged(world)
        info.update({
            "instruction": self.instruction, "instructions": task.instructions().all(), "time_limit": task.time_limit,
            "category": task.category.value,
            "sites": {s: {"flange": f"{s}_flange", "wrist": robot.WRIST_SITE[s], "palm": f"{s}_palm_center"}
                      for s in ("left", "right")},
            "wrist_forward_shift": rm.WRIST_FORWARD_SHIFT,
        })
        return info

    def act_point(self) -> np.ndarray | None:
        """World point where the instructed hand should act now (see :func:`grounding.act_point`)."""
        from services.simulator.grounding import act_point

        _, _, task, world = self._require()
        return act_point(task, world)

    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(position, quaternion wxyz) of a body in the world."""
        _, _, _, world = self._require()
        return world.pos(name), world.quat(name)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> Simulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = [
    "InvalidCommand", "InvalidSeed", "JointState", "NotReset", "Observation", "SimStats", "Simulator", "SimulatorError",
    "StepResult", "TaskState", "UnknownTask",
]
