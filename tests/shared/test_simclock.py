"""The simulated clock the control services tick on when the simulator runs below real time."""

import threading
import time

import pytest

from shared.simclock import SimClock, SimTicker, parse_clock


def _feed(clock: SimClock, times: list[float], gap_s: float) -> threading.Thread:
    def run() -> None:
        for t in times:
            clock.update(t)
            time.sleep(gap_s)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def test_ticker_ticks_once_per_period_of_simulated_time():
    clock = SimClock()
    ticker = SimTicker(clock, 0.01)
    states = [round(0.005 * i, 4) for i in range(41)]  # 0..0.2 s simulated in 5 ms steps, at ~1/4 real time
    th = _feed(clock, states, 0.02)
    ticks = []
    while th.is_alive() or (ticks and ticks[-1] < 0.2 - 1e-9):
        t = ticker.wait(timeout=0.2)
        if t is None and not th.is_alive():
            break
        if t is not None:
            ticks.append(t)
    assert len(ticks) == 21, ticks  # 0, 0.01, ..., 0.2: one tick per 10 ms simulated, whatever the wall time
    assert all(b > a for a, b in zip(ticks, ticks[1:]))


def test_ticker_does_not_burst_after_a_jump_and_the_clock_survives_a_reset():
    clock = SimClock()
    ticker = SimTicker(clock, 0.01)
    clock.update(0.0)
    assert ticker.wait(timeout=0.05) == 0.0
    assert ticker.wait(timeout=0.05) is None  # simulated time stands still: no tick, however long we wait
    clock.update(0.5)  # a stall: 50 periods at once
    assert ticker.wait(timeout=0.05) == 0.5
    assert ticker.wait(timeout=0.05) is None  # not 49 catch-up ticks
    clock.update(0.0)  # an episode reset: sim_time back to 0, the control time goes on
    assert clock.resets == 1
    t_reset = clock.now()
    assert t_reset == pytest.approx(0.5 + SimClock.RESET_GAP_S)
    clock.update(0.01)
    assert clock.now() == pytest.approx(t_reset + 0.01)  # intervals are the simulated ones
    assert ticker.wait(timeout=0.05) == pytest.approx(t_reset + 0.01)


def test_wait_until_stops_and_times_out():
    clock = SimClock()
    stop = threading.Event()
    t0 = time.monotonic()
    assert clock.wait_until(1.0, stop, timeout=0.1) is None
    assert 0.08 < time.monotonic() - t0 < 1.0
    stop.set()
    clock.update(0.2)
    assert clock.wait_until(1.0, stop, timeout=5.0) == 0.2  # returns at once when stopped


def test_clock_option():
    assert parse_clock(None) == "wall" and parse_clock("SIM") == "sim"
    with pytest.raises(ValueError, match="clock must be one of"):
        parse_clock("gps")


def test_control_clock_is_the_wall_or_the_simulator():
    from shared.simclock import control_clock

    sim = SimClock()
    assert control_clock("wall", sim) is time.monotonic
    now = control_clock("sim", sim)
    assert now() == 0.0  # before the first state
    sim.update(1.25)
    assert now() == 1.25
