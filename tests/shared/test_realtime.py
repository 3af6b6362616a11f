"""RateLoop pacing: absolute deadlines, misses counted, no catch-up burst after a stall, stop honoured."""

from __future__ import annotations

import threading
import time

import pytest

from shared.realtime import RateLoop, raise_priority


def test_slow_tick_is_a_miss_and_the_schedule_keeps_absolute_slots():
    rl = RateLoop(0.01, spin_s=0.002)
    t0 = rl.start()
    for k in range(20):
        if k == 5:
            time.sleep(0.025)  # work overruns its slot by 15 ms: one miss, and not 2.5
        assert rl.wait()
    elapsed = time.monotonic() - t0
    assert rl.ticks == 20 and rl.misses >= 1
    # absolute deadlines: 20 slots end at 0.2 s (a short overrun is absorbed, not added)
    assert 0.195 <= elapsed < 0.24


def test_long_stall_resyncs_instead_of_bursting():
    rl = RateLoop(0.01, spin_s=0.0, resync_s=0.1)
    rl.start()
    time.sleep(0.3)  # e.g. the process was stopped
    rl.wait()
    assert rl.misses == 1
    t = time.monotonic()
    for _ in range(5):
        rl.wait()
    # after the resync every tick waits out its slot again (a burst would return at once)
    assert time.monotonic() - t >= 0.04


def test_stop_ends_the_wait_and_bad_periods_are_refused():
    stop = threading.Event()
    rl = RateLoop(0.5, spin_s=0.0)
    rl.start()
    threading.Timer(0.05, stop.set).start()
    t = time.monotonic()
    assert rl.wait(stop) is False
    assert time.monotonic() - t < 0.3
    with pytest.raises(ValueError):
        RateLoop(0.0)
    with pytest.raises(ValueError):
        RateLoop(0.01, spin_s=0.02)


def test_raise_priority_reports_what_it_got():
    got = []
    th = threading.Thread(target=lambda: got.append(raise_priority()))  # only this thread changes
    th.start()
    th.join()
    assert got[0] in ("fifo", "nice", "normal")
