"""The simulator's clock as the control services see it on the bus (ROS's ``use_sim_time``).

Why: on a machine that cannot run the whole stack in real time (the simulator's two cameras, the
IK controller, the arbiter and the policy server on 2 CPU cores), the simulator can be slowed
(``rtf`` < 1). Services that pace themselves on the wall clock would then run the action schedule
faster than the physics and give the policy less simulated time to answer than at deployment.
With ``clock=sim`` the arbiter and the controller tick on ``JointState.sim_time`` instead: every
deadline (the RTC delay of 4 action steps, target timeouts) is kept in simulated seconds, however
slow the machine.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

CLOCKS = ("wall", "sim")


def parse_clock(value: object) -> str:
    """``clock`` service option: "wall" (default: real deployments) or "sim"."""
    v = str(value or "wall").strip().lower()
    if v not in CLOCKS:
        raise ValueError(f"clock must be one of {CLOCKS}, not {value!r}")
    return v


class SimClock:
    """Control time from the simulated time seen on ``sim/joint_state``; loops wait on it.

    The time handed out (:meth:`now`) is monotonic: an episode reset sends ``sim_time`` back to 0,
    and the services' cores (arbiter, controller) expect a clock that never goes backwards, as the
    wall clock does. So each reset adds the time lost to an offset; inside an episode the intervals
    are exactly the simulated ones.
    """

    #: control time between the last state before a reset and the first after it
    RESET_GAP_S = 1e-3

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._sim: float | None = None  # the last sim_time seen
        self._offset = 0.0
        self.resets = 0  # times the simulated clock went backwards (episode resets)

    def update(self, sim_time: float) -> None:
        with self._cv:
            sim_time = float(sim_time)
            if self._sim is not None and sim_time + 1e-6 < self._sim:
                self.resets += 1
                self._offset += self._sim - sim_time + self.RESET_GAP_S
            self._sim = sim_time
            self._cv.notify_all()

    def now(self) -> float | None:
        """Monotonic control time in seconds (None before the first state)."""
        with self._cv:
            return None if self._sim is None else self._sim + self._offset

    def wait_until(self, t: float, stop: threading.Event | None = None, timeout: float = 0.5) -> float | None:
        """Block until the control time reaches ``t`` (at most ``timeout`` wall seconds, or until
        ``stop``); returns the control time then (None before the first state)."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while self._sim is None or self._sim + self._offset + 1e-9 < t:
                if stop is not None and stop.is_set():
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cv.wait(min(left, 0.05))
            return None if self._sim is None else self._sim + self._offset


def control_clock(mode: str, sim: "SimClock") -> Callable[[], float]:
    """The ``now()`` a service's core runs on: monotonic wall time, or ``sim``'s control time (0.0
    before the first state)."""
    if parse_clock(mode) == "wall":
        return time.monotonic

    def now() -> float:
        t = sim.now()
        return 0.0 if t is None else t

    return now


class SimTicker:
    """A fixed-period loop on a :class:`SimClock`: ``wait`` returns the control time of the next due
    tick (None on a timeout or a stop). Ticks are not repeated in a burst after a stall."""

    def __init__(self, clock: SimClock, period: float) -> None:
        self.clock, self.period = clock, float(period)
        self._next: float | None = None

    def wait(self, stop: threading.Event | None = None, timeout: float = 0.5) -> float | None:
        t = self.clock.wait_until(self._next if self._next is not None else 0.0, stop, timeout)
        if t is None:
            return None
        if self._next is None:
            self._next = t
        if t + 1e-9 < self._next:
            return None
        self._next = max(self._next + self.period, t + 0.5 * self.period)
        return t
