"""The intervention arbiter as a bus service (a thin loop around :class:`~services.teleop.arbiter.Arbiter`).

Consumes operator signals (``teleop/tracker``, ``teleop/glove``, ``teleop/pedal``), the robot's
``sim/joint_state`` and the controller's ``sim/joint_command`` (the *commanded* configuration: its
forward kinematics are the anchors of the relative mapping), and, while the policy drives, chunks
from the policy server through :class:`~services.policy.client.PolicyClient`. Publishes
``control/wrist_target/{side}`` and ``control/hand_target/{side}`` at 100 Hz, ``arbiter/mode`` on
every change (and at 2 Hz), ``arbiter/intervention`` at every start and end.

RPC: ``start {"mode": "teleop"|"policy"}`` (begin an episode), ``stop``, ``status``.

Options: ``mode``, ``rate_hz`` (100), ``policy`` (true), ``blend_steps`` (0), ``clock`` ("wall";
"sim" ticks on ``sim/joint_state``'s simulated time, for a simulator slowed below real time: see
:mod:`shared.simclock`).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import numpy as np

from services.controller.calibration import HandEyeCalibration
from services.controller.hand import HandFK
from services.controller.ik import ArmIK, IKConfig
from services.controller.robot_model import RobotFK
from services.teleop.arbiter import Arbiter, ArbiterConfig, Mode, RobotView
from services.teleop.rtc import ChunkRequest, RtcSchedule
from shared import robot, schemas
from shared.geometry import transform_to_pose
from shared.layout import change_frame, state_vector
from shared.service import Service
from shared.simclock import SimClock, SimTicker, control_clock, parse_clock

SIDES = ("left", "right")


class BusPolicy:
    """The arbiter's policy driver over the bus: requests via RPC, chunks from ``policy/chunk``."""

    def __init__(self, node: Any, timeout: float = 1.0) -> None:
        from services.policy.client import PolicyClient

        self._chunks: deque[schemas.ActionChunk] = deque(maxlen=8)
        self.client = PolicyClient(node, timeout=timeout, on_chunk=self._chunks.append)
        self.refused = 0

    def request(self, req: ChunkRequest, state: np.ndarray, t: float) -> None:
        from services.policy.client import PolicyRefused

        try:
            self.client.request(step=req.step, state=state, delay=req.delay, prefix=req.prefix)
        except (PolicyRefused, TimeoutError, RuntimeError):
            self.refused += 1

    def poll(self, t: float) -> list[schemas.ActionChunk]:
        out = []
        while self._chunks:
            out.append(self._chunks.popleft())
        return out

    def reset(self) -> None:
        self._chunks.clear()


class ArbiterService(Service):
    name = "arbiter"

    def __init__(self, node: Any, *, mode: str = "teleop", rate_hz: float = 100.0, policy: bool = True,
                 blend_steps: int = 0, clock: str = "wall", **options: Any) -> None:
        super().__init__(node, **options)
        self.clock = parse_clock(clock)
        self.sim_clock = SimClock()
        self._now = control_clock(self.clock, self.sim_clock)
        self.cal = HandEyeCalibration.factory()
        # blend_steps: chunk-seam cross-fade of the RTC executor (services/teleop/rtc.py)
        self.core = Arbiter(ArbiterConfig(schedule=RtcSchedule(blend=int(blend_steps))), policy=None)
        self.core.clock_ns = time.time_ns  # frames and chunks are stamped with the wall clock on the bus
        self.want_policy = bool(policy)
        self.period = 1.0 / float(rate_hz)
        self.ik = ArmIK(IKConfig(collision_avoidance=False))  # forward kinematics only
        self.hand_fk = HandFK()
        self.fk = RobotFK()
        self._lock = threading.Lock()
        self._state: schemas.JointState | None = None
        self._command: schemas.JointCommand | None = None
        self._start_mode: str | None = mode
        self.ticks = 0
        self.seq = 0

    def start(self) -> None:
        t = self.node.topics
        self.pub_wrist = {s: self.node.publisher(t.wrist_target(s), schemas.WristTarget, express=True) for s in SIDES}
        self.pub_hand = {s: self.node.publisher(t.hand_target(s), schemas.HandTarget, express=True) for s in SIDES}
        self.pub_mode = self.node.publisher(t.control_mode, schemas.ControlMode)
        self.pub_event = self.node.publisher(t.intervention, schemas.InterventionEvent)
        for s in SIDES:
            self.node.subscribe(t.tracker(s), schemas.TrackerPose, self._on_operator)
            self.node.subscribe(t.glove(s), schemas.GloveState, self._on_operator)
        self.node.subscribe(t.pedal, schemas.PedalEvent, self._on_operator)
        self.node.subscribe(t.joint_state, schemas.JointState, self._on_state)
        self.node.subscribe(t.joint_command, schemas.JointCommand, self._on_command)
        if self.want_policy:
            self.core.policy = BusPolicy(self.node)

    def _on_operator(self, msg: Any) -> None:
        with self._lock:
            self.core.on_message(msg, self._now())

    def _on_state(self, msg: schemas.JointState) -> None:
        with self._lock:
            if self._state is not None and msg.sim_time + 1e-6 < self._state.sim_time:
                self._command = None  # an episode reset: the old command is not the robot's any more
            self._state = msg
        self.sim_clock.update(msg.sim_time)

    def _on_command(self, msg: schemas.JointCommand) -> None:
        with self._lock:
            self._command = msg

    def view(self) -> RobotView | None:
        """The commanded configuration (falling back to the measured one) seen in the camera frame."""
        if self._state is None:
            return None
        q = self._command.position if self._command is not None else self._state.position
        arms = np.concatenate([q[robot.LEFT_ARM], q[robot.RIGHT_ARM]])
        wrists = {s: self.cal.wrist_in_camera(self.ik.flange_pose(s, arms)) for s in SIDES}
        hand_q = {s: np.asarray(q[robot.HAND_SLICES[s]], dtype=np.float64) for s in SIDES}
        measured = self._state.position

        def command_state() -> np.ndarray:
            tips = {s: self.hand_fk.tips(s, hand_q[s]) for s in SIDES}
            return state_vector(wrists["left"], tips["left"], wrists["right"], tips["right"])

        return RobotView(wrists, hand_q, command_state, lambda: change_frame(self.fk.state(measured), self.cal.T_cam_base))

    def run(self, stop: threading.Event) -> None:
        ticker = SimTicker(self.sim_clock, self.period) if self.clock == "sim" else None
        nxt = time.monotonic()
        last_mode_pub = -1e9
        while not stop.is_set():
            if ticker is not None:
                now = ticker.wait(stop)
                if now is None:
                    continue
            else:
                now = time.monotonic()
            with self._lock:
                view = self.view()
                out = None
                if view is not None:
                    if self._start_mode is not None:
                        self.core.start(self._start_mode, now, view)
                        self._start_mode = None
                    out = self.core.tick(now, view)
            if out is not None:
                self._publish(out, now)
                if out.mode_changed or now - last_mode_pub > 0.5:
                    self.pub_mode.put(schemas.ControlMode(mode=out.mode.value, step=out.action_step))
                    last_mode_pub = now
                for kind, step in out.events:
                    self.pub_event.put(schemas.InterventionEvent(kind=kind, step=step))
            self.ticks += 1
            if ticker is None:
                nxt += self.period
                stop.wait(max(0.0, nxt - time.monotonic()))

    def _publish(self, out: Any, now: float) -> None:
        for s, T in out.wrist.items():
            p, q = transform_to_pose(T)
            self.pub_wrist[s].put(schemas.WristTarget(seq=self.seq, side=s, frame="camera", position=p, quat_wxyz=q))
        for s, h in out.hand.items():
            if h.joints is not None:
                self.pub_hand[s].put(schemas.HandTarget(seq=self.seq, side=s, joints=h.joints))
            elif h.fingertips is not None:
                self.pub_hand[s].put(schemas.HandTarget(seq=self.seq, side=s, fingertips=h.fingertips))
        self.seq += 1

    def rpc_methods(self) -> dict:
        def start(params: dict[str, Any]) -> dict[str, Any]:
            mode = str(params.get("mode", "teleop"))
            Mode(mode)  # validates
            with self._lock:
                self._start_mode = mode
            return {"mode": mode}

        def stop(params: dict[str, Any]) -> dict[str, Any]:
            with self._lock:
                self.core.stop()
            return {"mode": "idle"}

        return {"start": start, "stop": stop}

    def status_details(self) -> dict[str, Any]:
        return {"ticks": self.ticks, "clock": self.clock, **self.core.status()}
