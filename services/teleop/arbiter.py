"""The intervention arbiter's library core: who drives the robot, tick by tick. No bus here.

Modes (paper section 4):

- ``teleop``: the operator drives. The relative motion mapping is engaged when teleoperation
  starts (a clutch: the robot stays where it is and follows the operator's motion from there), so
  the tracker's own frame never matters.
- ``policy``: the policy drives. Chunks are executed on the real-time-chunking schedule by a
  :class:`~services.teleop.rtc.ChunkExecutor` (keep 12 of 32, committed prefix 4, 8 new per cycle);
  its absolute camera-frame 48-D targets become wrist targets and fingertip targets.
- ``intervention``: a pedal press during ``policy`` records, per hand, the robot's commanded wrist
  pose ``T_R(t)``, the operator's tracker pose ``T_H(t)``, the robot's commanded hand joints
  ``q_R(t)`` and the glove state ``q_H(t)``; from then on ``T_R(t') = T_R(t) inv(T_H(t)) T_H(t')``
  and ``q_R(t') = q_R(t) + q_H(t') - q_H(t)`` (:class:`~services.teleop.handover.RelativeMotionMapper`).
  A second press hands control back: the executor restarts from the robot's commanded state, so
  the policy's first chunk continues from where the operator left it.

Anchoring on *commanded* (not measured) poses keeps the command continuous at the press: the
command at t equals the command just before it, whatever the servo lag. Glove states are compared
after the glove-to-joint mapping, so ``q_H`` differences are in robot joint units.

Every tick the arbiter returns an :class:`ArbiterOutput`: the targets, the mode, and whether this
tick belongs to an intervention segment (the recorder marks frames with it).
"""

from __future__ import annotations

import enum
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from services.controller.hand import GloveCalibration, GloveMapper, hand_limits
from services.teleop.guard import GuardConfig, InputGuard
from services.teleop.handover import RelativeMotionMapper
from services.teleop.rtc import ChunkExecutor, ChunkRequest, RtcSchedule
from shared.geometry import pose_to_transform
from shared.layout import CONTROL_HZ, STATE_DIM, hand_pose
from shared.schemas import ActionChunk, GloveState, PedalEvent, TrackerPose

SIDES = ("left", "right")


class Mode(str, enum.Enum):
    IDLE = "idle"
    TELEOP = "teleop"
    POLICY = "policy"
    INTERVENTION = "intervention"


class RobotView:
    """What the arbiter needs of the robot at a tick, all in the camera frame.

    ``wrists`` are the commanded wrist poses, ``hand_q`` the commanded hand joints (6 per side);
    ``command_state`` is the 48-D state of the commanded configuration (commanded wrists and the
    fingertips of the commanded hand joints) and ``measured_state`` the measured one (what the
    policy is sent). The two 48-D states are computed only when asked for (at a request or a
    handover), through the callables given, since most ticks do not need them.
    """

    def __init__(self, wrists: dict[str, np.ndarray], hand_q: dict[str, np.ndarray],
                 command_state: np.ndarray | Callable[[], np.ndarray],
                 measured_state: np.ndarray | Callable[[], np.ndarray] | None = None) -> None:
        self.wrists = wrists
        self.hand_q = hand_q
        self._cmd = command_state
        self._meas = measured_state if measured_state is not None else command_state

    @property
    def command_state(self) -> np.ndarray:
        if callable(self._cmd):
            self._cmd = np.asarray(self._cmd(), dtype=np.float64)
        return self._cmd

    @property
    def measured_state(self) -> np.ndarray:
        if callable(self._meas):
            self._meas = np.asarray(self._meas(), dtype=np.float64)
        return self._meas

    def wrist(self, side: str) -> np.ndarray:
        return self.wrists[side]

    @classmethod
    def from_state(cls, command_state: np.ndarray, hand_q: dict[str, np.ndarray],
                   measured_state: np.ndarray | None = None) -> "RobotView":
        """A view from a commanded 48-D state (tests, replays)."""
        s = np.asarray(command_state, dtype=np.float64)
        return cls({side: hand_pose(s, side)[0] for side in SIDES}, hand_q, s, measured_state)


@dataclass
class HandCommand:
    joints: np.ndarray | None = None
    fingertips: np.ndarray | None = None


@dataclass
class ArbiterOutput:
    mode: Mode
    wrist: dict[str, np.ndarray]  #: camera-frame wrist targets (4x4), only sides with a target
    hand: dict[str, HandCommand]
    intervention: bool
    events: list[tuple[str, int]] = field(default_factory=list)  #: ("start"|"end", action step)
    mode_changed: bool = False
    action_step: int = 0


class PolicyDriver(Protocol):
    """How the arbiter asks for chunks: in process (a model or a fake) or over the bus."""

    def request(self, req: ChunkRequest, state: np.ndarray, t: float) -> None: ...

    def poll(self, t: float) -> list[ActionChunk | tuple[int, np.ndarray]]: ...

    def reset(self) -> None: ...


@dataclass
class ArbiterConfig:
    schedule: RtcSchedule = field(default_factory=RtcSchedule)
    action_hz: float = CONTROL_HZ  #: the policy's action rate (30 Hz)
    max_chunk_latency_steps: int = 24  #: a chunk answering a request older than this is stale
    max_observation_age_s: float = 1.0  #: a chunk computed from camera frames older than this is stale
    guard: GuardConfig = field(default_factory=GuardConfig)
    glove: GloveCalibration = field(default_factory=GloveCalibration)


class Arbiter:
    def __init__(self, config: ArbiterConfig | None = None, policy: PolicyDriver | None = None) -> None:
        self.config = cfg = config or ArbiterConfig()
        self.policy = policy
        self.guard = InputGuard(cfg.guard)
        self.glove_map = GloveMapper(cfg.glove)
        lo, hi = hand_limits()
        self.mapper = RelativeMotionMapper(lo, hi)
        self.executor = ChunkExecutor(cfg.schedule)
        self.mode = Mode.IDLE
        self.counts: Counter[str] = Counter()
        self.rejects: Counter[str] = Counter()
        self._tracker: dict[str, np.ndarray] = {}
        self._glove_q: dict[str, np.ndarray] = {}
        self._pending_toggle = False
        self._reanchor: set[str] = set()
        self._t0 = 0.0
        self._step0 = 0
        self._action_step = -1
        self._target: np.ndarray | None = None
        self._requests: dict[int, float] = {}
        self._events: list[tuple[str, int]] = []
        self._mode_changed = False
        self.on_engage: Callable[[dict[str, np.ndarray], dict[str, np.ndarray]], None] | None = None
        #: the clock chunks' observation stamps are compared with (wall time on the bus; the stack sets
        #: simulated time); None disables the age check
        self.clock_ns: Callable[[], int] | None = None
        self.intervention_steps: list[tuple[int, int]] = []

    # ------------------------------------------------------------------ operator input
    def on_tracker(self, side: str, T: np.ndarray, t: float) -> bool:
        pose, reanchor = self.guard.tracker(side, T, t)
        if pose is None:
            return False
        self._tracker[side] = pose
        if reanchor:
            self._reanchor.add(side)
        return True

    def on_glove(self, side: str, angles: np.ndarray, t: float) -> bool:
        a = self.guard.glove(side, angles)
        if a is None:
            return False
        self._glove_q[side] = self.glove_map.to_joints(a)
        return True

    def on_pedal(self, pressed: bool, t: float) -> bool:
        if self.guard.pedal(pressed, t):
            self._pending_toggle = True
            return True
        return False

    def on_message(self, msg: TrackerPose | GloveState | PedalEvent, t: float) -> bool:
        if isinstance(msg, TrackerPose):
            if not msg.valid:
                self.rejects["tracker_invalid"] += 1
                return False
            return self.on_tracker(msg.side, pose_to_transform(msg.position, msg.quat_wxyz), t)
        if isinstance(msg, GloveState):
            return self.on_glove(msg.side, msg.angles, t)
        return self.on_pedal(msg.pressed, t)

    # ------------------------------------------------------------------ policy input
    def on_chunk(self, chunk: ActionChunk | tuple[int, np.ndarray], t: float, now_ns: int | None = None) -> bool:
        """Merge a chunk (validated message, or (start_step, absolute (h, 48)) from in-process).

        ``now_ns`` (the clock the frames are stamped with) enables the observation-age check: a
        chunk whose ``obs_stamp_ns`` is older than ``max_observation_age_s`` is refused."""
        if isinstance(chunk, ActionChunk):
            if now_ns is not None and chunk.obs_stamp_ns and \
                    now_ns - chunk.obs_stamp_ns > self.config.max_observation_age_s * 1e9:
                self.rejects["chunk_stale_timestamp"] += 1
                return False
            start = chunk.start_step
            try:
                from services.policy.client import chunk_to_absolute

                absolute = chunk_to_absolute(chunk)
            except Exception:  # noqa: BLE001 - a degenerate rotation in the chunk
                self.rejects["chunk_bad"] += 1
                return False
        else:
            start, absolute = int(chunk[0]), np.asarray(chunk[1], dtype=np.float64)
        if self.mode != Mode.POLICY:
            self.rejects["chunk_not_driving"] += 1
            return False
        asked = self._requests.pop(start, None)
        if asked is None or self._action_step - start > self.config.max_chunk_latency_steps:
            self.rejects["chunk_stale"] += 1
            return False
        if absolute.ndim != 2 or absolute.shape[1] != STATE_DIM or not np.all(np.isfinite(absolute)):
            self.rejects["chunk_shape"] += 1
            return False
        ok = self.executor.on_chunk(start, absolute)
        if not ok:
            self.rejects["chunk_rejected"] += 1
        return ok

    # ------------------------------------------------------------------ lifecycle
    def start(self, mode: Mode | str, t: float, robot: RobotView, step: int = 0) -> None:
        """Begin an episode with the operator (``teleop``) or the policy (``policy``) driving."""
        mode = Mode(mode)
        self.guard.reset()
        self._tracker.clear()
        self._glove_q.clear()
        self._pending_toggle = False
        self._reanchor.clear()
        self._t0, self._step0 = t, step
        self._action_step = step - 1
        self._requests.clear()
        self.intervention_steps = []
        self.mapper.release()
        self.executor = ChunkExecutor(self.config.schedule)
        if self.policy is not None:
            self.policy.reset()
        self._target = np.asarray(robot.command_state, dtype=np.float64).copy()
        self._set_mode(mode)
        if mode == Mode.POLICY:
            self._start_policy(step, robot)

    def stop(self) -> None:
        self.executor.stop()
        self.mapper.release()
        self._set_mode(Mode.IDLE)

    def _set_mode(self, mode: Mode) -> None:
        if mode != self.mode:
            self._mode_changed = True
            self.counts[f"mode_{mode.value}"] += 1
        self.mode = mode

    def _start_policy(self, step: int, robot: RobotView) -> None:
        req = self.executor.start(step, robot.command_state)
        self._send(req, robot, self._t0)

    def _send(self, req: ChunkRequest, robot: RobotView, t: float) -> None:
        self._requests[req.step] = t
        for s in [s for s in self._requests if s < req.step - self.config.max_chunk_latency_steps]:
            del self._requests[s]
        if self.policy is not None:
            self.policy.request(req, robot.measured_state, t)
            self.counts["requests"] += 1

    def _engage(self, robot: RobotView) -> bool:
        if any(s not in self._tracker for s in SIDES):
            return False
        T_R = {s: robot.wrist(s) for s in SIDES}
        q_H = {s: self._glove_q.get(s, np.zeros(6)) for s in SIDES}
        self.mapper.engage(T_R, dict(self._tracker), {s: np.asarray(robot.hand_q[s], dtype=np.float64) for s in SIDES}, q_H)
        self.counts["engagements"] += 1
        if self.on_engage is not None:
            self.on_engage(T_R, dict(self._tracker))
        return True

    # ------------------------------------------------------------------ the tick
    def action_step_at(self, t: float) -> int:
        return self._step0 + int(np.floor((t - self._t0) * self.config.action_hz + 1e-6))

    def tick(self, t: float, robot: RobotView) -> ArbiterOutput:
        """Advance to time ``t`` (seconds, the 100 Hz control clock) and produce this tick's targets."""
        events: list[tuple[str, int]] = []
        step = self.action_step_at(t)
        if self._pending_toggle:
            self._pending_toggle = False
            self._toggle(step, robot, events, t)
        if self.mode in (Mode.TELEOP, Mode.INTERVENTION):
            if not self.mapper.engaged:
                self._engage(robot)
            elif self._reanchor:
                self._reengage(robot)
        out = ArbiterOutput(self.mode, {}, {}, self.mode == Mode.INTERVENTION, events, False, step)
        if self.mode in (Mode.TELEOP, Mode.INTERVENTION) and self.mapper.engaged:
            for s in SIDES:
                out.wrist[s] = self.mapper.wrist(s, self._tracker[s])
                if s in self._glove_q:
                    out.hand[s] = HandCommand(joints=self.mapper.hand(s, self._glove_q[s]))
        elif self.mode == Mode.POLICY:
            for chunk in self.policy.poll(t) if self.policy is not None else []:
                self.on_chunk(chunk, t, self.clock_ns() if self.clock_ns is not None else None)
            if step > self._action_step:
                for k in range(self._action_step + 1, step + 1):  # normally exactly one new step
                    target, req = self.executor.tick(k)
                    if req is not None:
                        self._send(req, robot, t)
                    if target is not None:
                        self._target = target
                self._action_step = step
            if self._target is not None:
                for s in SIDES:
                    T, tips = hand_pose(self._target, s)
                    out.wrist[s] = T
                    out.hand[s] = HandCommand(fingertips=tips)
        if self.mode != Mode.POLICY:
            self._action_step = max(self._action_step, step)
        out.events = events + self._events
        self._events = []
        out.mode_changed, self._mode_changed = self._mode_changed, False
        self.counts["ticks"] += 1
        if out.intervention:
            self.counts["intervention_ticks"] += 1
        return out

    def _reengage(self, robot: RobotView) -> None:
        """A tracker re-acquired after a rejected jump: clutch there (the robot does not follow the jump)."""
        self._reanchor.clear()  # anchor on the commanded pose: the command stays continuous
        self.mapper.release()
        self._engage(robot)
        self.counts["reanchors"] += 1

    def _toggle(self, step: int, robot: RobotView, events: list[tuple[str, int]], t: float) -> None:
        if self.mode == Mode.POLICY:
            if not self._engage(robot):
                self.rejects["intervene_without_tracker"] += 1
                return
            self.executor.stop()
            self._set_mode(Mode.INTERVENTION)
            events.append(("start", step))
            self.intervention_steps.append((step, -1))
        elif self.mode == Mode.INTERVENTION:
            self.mapper.release()
            self._set_mode(Mode.POLICY)
            self._action_step = step - 1
            self._target = np.asarray(robot.command_state, dtype=np.float64).copy()
            req = self.executor.start(step, robot.command_state)
            self._send(req, robot, t)
            events.append(("end", step))
            if self.intervention_steps:
                self.intervention_steps[-1] = (self.intervention_steps[-1][0], step)
        else:
            self.rejects["pedal_ignored"] += 1

    def status(self) -> dict:
        ex = self.executor.stats
        return {"mode": self.mode.value, "counts": dict(self.counts),
                "rejects": {**dict(self.rejects), **dict(self.guard.rejects)},
                "executor": {"ticks": ex.ticks, "executed": ex.executed, "idle_ticks": ex.idle_ticks,
                             "chunks": ex.chunks, "late_chunks": ex.late_chunks, "stale_chunks": ex.stale_chunks,
                             "bad_chunks": ex.bad_chunks, "fallback_steps": ex.fallback_steps,
                             "startup_ticks": ex.startup_ticks}}
