"""The controller as a bus service: wrist/hand targets in, joint commands out at 100 Hz.

Consumes ``control/wrist_target/{side}`` and ``control/hand_target/{side}`` (camera-frame targets,
schema-validated by the codec), and ``sim/joint_state`` (measured joints: the controller syncs to
them on the first state and whenever the robot's clock goes backwards, i.e. an episode reset).
Publishes ``sim/joint_command`` every 10 ms on a monotonic clock; hands are solved at 80 Hz inside
the same loop (:meth:`Controller.tick`). Targets older than ``target_timeout_s`` hold the robot
where it is (the core's staleness rule), so a dead arbiter cannot leave the arms chasing an old pose.

Options (``--set key=value``): ``calibration`` (a JSON file of :class:`HandEyeCalibration`; default
the robot model's factory calibration), ``rate_hz`` (100), ``target_timeout_s`` (0.25), ``realtime``
(true: the loop thread asks for SCHED_FIFO, falling back to a lower nice value; ``spin_s`` 0.002 of each
slot is spun instead of slept, :class:`shared.realtime.RateLoop`). Measured beside the simulator with
both cameras at load ~4 on 2 cores: 0 misses per 10,000 ticks with this pacing against 36 with a plain
sleep (``benchmarks/control.py --pacing both``). ``clock`` ("wall"; "sim": tick every 10 ms of the
simulator's ``sim_time`` instead, for a simulator slowed below real time, :mod:`shared.simclock`).
Status details: loop timing (IK step p50/p99 ms, deadline misses, late starts, scheduling), the core's counters.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from services.controller.calibration import HandEyeCalibration
from services.controller.core import Controller, ControllerConfig
from shared import schemas
from shared.realtime import RateLoop, raise_priority
from shared.service import Service
from shared.simclock import SimClock, SimTicker, control_clock, parse_clock


class ControllerService(Service):
    name = "controller"

    def __init__(self, node: Any, *, calibration: str | None = None, rate_hz: float = 100.0,
                 target_timeout_s: float = 0.25, realtime: bool = True, spin_s: float = 0.002,
                 clock: str = "wall", **options: Any) -> None:
        super().__init__(node, **options)
        self.clock = parse_clock(clock)
        self.sim_clock = SimClock()
        self._now = control_clock(self.clock, self.sim_clock)
        cal = HandEyeCalibration.factory() if not calibration else HandEyeCalibration.from_dict(
            json.loads(open(calibration).read()))
        self.core = Controller(cal, ControllerConfig(target_timeout_s=float(target_timeout_s)))
        self.period = 1.0 / float(rate_hz)
        self.realtime = bool(realtime) if not isinstance(realtime, str) else realtime.lower() in ("1", "true", "yes")
        self.pacer = RateLoop(self.period, spin_s=float(spin_s) if self.realtime else 0.0)
        self.scheduling = "normal"
        self._lock = threading.Lock()
        self._state: schemas.JointState | None = None
        self._synced_time: float | None = None
        self._need_sync = True
        self.step_ms: deque[float] = deque(maxlen=2000)
        self.ticks = 0
        self.seq = 0

    def start(self) -> None:
        t = self.node.topics
        self.pub = self.node.publisher(t.joint_command, schemas.JointCommand, express=True)
        for side in ("left", "right"):
            self.node.subscribe(t.wrist_target(side), schemas.WristTarget, self._on_target)
            self.node.subscribe(t.hand_target(side), schemas.HandTarget, self._on_target)
        self.node.subscribe(t.joint_state, schemas.JointState, self._on_state)

    def _on_state(self, msg: schemas.JointState) -> None:
        with self._lock:
            last = self._state
            self._state = msg
            if last is not None and msg.sim_time + 1e-6 < last.sim_time:  # the robot was reset
                self._need_sync = True
        self.sim_clock.update(msg.sim_time)

    def _on_target(self, msg: schemas.WristTarget | schemas.HandTarget) -> None:
        with self._lock:
            if not self._need_sync:
                self.core.apply(msg, self._now())

    def run(self, stop: threading.Event) -> None:
        if self.clock == "sim":
            return self._run_sim(stop)
        if self.realtime:
            self.scheduling = raise_priority()
            # a woken loop thread waits for the GIL up to the switch interval (5 ms by default)
            sys.setswitchinterval(0.0005)
        self.pacer.start()
        while not stop.is_set():
            now = time.monotonic()
            self.pacer.tick_started(now)
            self._tick(now)
            if not self.pacer.wait(stop):
                break

    def _run_sim(self, stop: threading.Event) -> None:
        """One tick per ``period`` of simulated time (the simulator sets the pace: no wall deadlines)."""
        ticker = SimTicker(self.sim_clock, self.period)
        while not stop.is_set():
            now = ticker.wait(stop)
            if now is not None:
                self._tick(now)

    def _tick(self, now: float) -> None:
        with self._lock:
            if self._state is not None and self._need_sync:
                self.core.reset(self._state.position, now)
                self._need_sync = False
            ready = self._state is not None
            if ready:
                t0 = time.perf_counter()
                q = self.core.tick(now)
                self.step_ms.append((time.perf_counter() - t0) * 1e3)
        if ready:
            self.pub.put(schemas.JointCommand(seq=self.seq, position=q, source="controller"))
            self.seq += 1
            self.ticks += 1

    @property
    def deadline_misses(self) -> int:
        return self.pacer.misses

    def status_details(self) -> dict[str, Any]:
        ms = np.array(self.step_ms) if self.step_ms else np.zeros(1)
        return {"ticks": self.ticks, "deadline_misses": self.deadline_misses, "late_starts": self.pacer.late_starts,
                "scheduling": self.scheduling, "clock": self.clock,
                "step_ms_p50": round(float(np.percentile(ms, 50)), 3), "step_ms_p99": round(float(np.percentile(ms, 99)), 3),
                **self.core.status()}

    def rpc_methods(self) -> dict:
        def calibration(params: dict[str, Any]) -> dict[str, Any]:
            return self.core.calibration.to_dict()

        return {"calibration": calibration}
