"""Fixed-rate loops for the real-time services (controller at 100 Hz): pacing and scheduling priority.

Why not ``sleep(period - work)``: on a loaded Linux box the wake-up of a plain sleep comes late by
up to a few milliseconds, which at 100 Hz is a missed deadline. :class:`RateLoop` keeps absolute
deadlines on the monotonic clock, sleeps until shortly before the slot and spins the rest (the
usual trick of real-time loops in ros2_control and friends), and counts what it could not keep.
:func:`raise_priority` asks the kernel for ``SCHED_FIFO`` (needs ``CAP_SYS_NICE``: root, or
``cap_add: [SYS_NICE]`` in compose) and falls back to a lower nice value, then to nothing.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

log = logging.getLogger("egosteer.realtime")


@dataclass
class RateLoop:
    """Absolute-deadline pacing: call :meth:`wait` once per tick, after the tick's work.

    ``spin_s`` is how much of the slot is spun instead of slept (0 disables spinning). A tick whose
    work ends after its slot is a *miss*; when the loop falls more than ``resync_s`` behind it
    restarts its schedule from now instead of bursting to catch up.
    """

    period_s: float
    spin_s: float = 0.002
    resync_s: float = 0.1
    clock: Callable[[], float] = time.monotonic
    misses: int = 0
    late_starts: int = 0
    ticks: int = 0
    _slot: float = field(default=-1.0, repr=False)

    def __post_init__(self) -> None:
        if self.period_s <= 0:
            raise ValueError(f"period must be positive, got {self.period_s}")
        if not 0 <= self.spin_s < self.period_s:
            raise ValueError(f"spin_s must be in [0, period), got {self.spin_s}")

    def start(self) -> float:
        """Begin the schedule now; returns the first slot's start."""
        self._slot = self.clock()
        return self._slot

    def tick_started(self, now: float) -> None:
        """Record whether this tick began after its slot had already ended (a late wake-up)."""
        if self._slot < 0:
            self._slot = now
        if now > self._slot + self.period_s:
            self.late_starts += 1

    def wait(self, stop: threading.Event | None = None) -> bool:
        """End the current tick: count a miss if its slot is over, then wait for the next slot.

        Returns False when ``stop`` was set while waiting."""
        if self._slot < 0:
            self.start()
        self.ticks += 1
        end = self._slot + self.period_s
        now = self.clock()
        if now > end:
            self.misses += 1
            if now - end > self.resync_s:
                # restart the schedule, and give the CPU away for a moment: under SCHED_FIFO a
                # loop that is always behind would otherwise never let its core go
                self._slot = now + self.period_s / 2
                time.sleep(self.period_s / 2)
                return not (stop is not None and stop.is_set())
        self._slot = end
        coarse = end - self.spin_s - now
        if coarse > 0:
            if stop is not None:
                if stop.wait(coarse):
                    return False
            else:
                time.sleep(coarse)
        while self.clock() < end:
            if stop is not None and stop.is_set():
                return False
        return True

    def stats(self) -> dict[str, float]:
        return {"ticks": self.ticks, "deadline_misses": self.misses, "late_starts": self.late_starts,
                "misses_per_10k": 1e4 * self.misses / max(self.ticks, 1)}


def raise_priority(fifo_priority: int = 50, nice: int = -10) -> str:
    """Best scheduling this process may have: 'fifo', 'nice', or 'normal' (returned and logged).

    SCHED_FIFO applies to the calling thread on Linux; call it from the loop's own thread."""
    if hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
            log.info("real-time scheduling: SCHED_FIFO priority %d", fifo_priority)
            return "fifo"
        except (PermissionError, OSError) as e:
            log.info("SCHED_FIFO not permitted (%s); trying nice %d", e, nice)
    try:
        cur = os.nice(0)
        if cur > nice:
            os.nice(nice - cur)
        log.info("real-time scheduling: nice %d", os.nice(0))
        return "nice"
    except (PermissionError, OSError) as e:
        log.info("could not raise priority (%s); normal scheduling", e)
        return "normal"
