"""The RTC chunk executor keeps the deployment schedule (keep 12 of 32, 4-step prefix, 8 new)."""

import numpy as np
import pytest

from services.teleop.rtc import ChunkBoundaryJerk, ChunkExecutor, RtcSchedule


def step_action(t: int) -> np.ndarray:
    """The 'right' action for global step t: every dimension encodes t."""
    return np.full(48, float(t))


def chunk_for(req_step: int, prefix: np.ndarray, h: int = 32) -> np.ndarray:
    """A policy that honours the committed prefix and plans step_action for the rest."""
    out = np.stack([step_action(req_step + i) for i in range(h)])
    out[: len(prefix)] = prefix
    return out


def run(latency_steps: int, n_steps: int = 200, schedule: RtcSchedule | None = None):
    ex = ChunkExecutor(schedule)
    start_state = step_action(0)
    in_flight = [(ex.start(0, start_state), latency_steps)]
    executed = []
    for t in range(n_steps):
        # deliver chunks whose inference finished before this tick
        due = [r for r, arrive in in_flight if arrive <= t]
        in_flight = [(r, a) for r, a in in_flight if a > t]
        for r in due:
            assert ex.on_chunk(r.step, chunk_for(r.step, r.prefix))
        action, req = ex.tick(t)
        executed.append(int(action[0]) if ex.last_fresh else None)
        if req is not None:
            in_flight.append((req, t + latency_steps))
    return ex, executed


def test_schedule_numbers():
    s = RtcSchedule()
    assert (s.horizon, s.keep, s.delay, s.execute) == (32, 12, 4, 8)
    with pytest.raises(ValueError):
        RtcSchedule(keep=4, delay=4)


def test_inference_delay_of_4_steps_keeps_the_schedule():
    ex, executed = run(latency_steps=4)
    # startup: the first 4 steps hold the start state (step_action(0)); then every step once, in order
    assert executed[:4] == [None] * 4  # startup: hold the start state while the first chunk computes
    assert executed[4:] == list(range(4, 200)), "no repeated or skipped action steps"
    assert ex.stats.startup_ticks == 4 and ex.stats.executed == 196
    assert ex.stats.idle_ticks == 0 and ex.stats.late_chunks == 0 and ex.stats.fallback_steps == 0
    assert ex.stats.stale_chunks == 0 and ex.stats.bad_chunks == 0
    assert ex.stats.chunks == 1 + (200 - 1) // 8  # one request every 8 steps


def test_faster_inference_is_the_same_schedule():
    _, fast = run(latency_steps=1)
    _, on_time = run(latency_steps=4)
    assert fast == on_time


def test_late_chunk_falls_back_without_pause_or_repeat():
    ex, executed = run(latency_steps=6)
    assert ex.stats.idle_ticks == 0
    assert ex.stats.late_chunks > 0 and ex.stats.fallback_steps > 0
    assert executed[:6] == [None] * 6  # the first chunk is 2 steps late: hold the start state
    assert executed[6:] == list(range(6, 200))  # later chunks are late too; their fallback tail covers


def test_far_too_slow_inference_pauses_and_counts_it():
    ex, executed = run(latency_steps=40, n_steps=200)
    assert ex.stats.idle_ticks > 0 and ex.stats.chunks >= 2, "a dry plan re-seeds with a hold prefix"
    fresh = [e for e in executed if e is not None]
    assert len(fresh) == len(set(fresh)) and fresh == sorted(fresh), "even when pausing, no step runs twice"


def test_bad_and_stale_chunks_are_dropped():
    ex = ChunkExecutor()
    req = ex.start(0, step_action(0))
    assert not ex.on_chunk(999, chunk_for(999, np.zeros((4, 48))))  # nobody asked
    wrong_prefix = chunk_for(0, req.prefix)
    wrong_prefix[:4] += 1.0
    assert not ex.on_chunk(0, wrong_prefix)
    assert ex.stats.bad_chunks == 1 and ex.stats.stale_chunks == 1
    req2 = ex.start(0, step_action(0))
    nan = chunk_for(0, req2.prefix)
    nan[10, 3] = np.nan
    assert not ex.on_chunk(0, nan)
    req3 = ex.start(0, step_action(0))
    assert not ex.on_chunk(0, chunk_for(0, req3.prefix)[:8])  # shorter than keep
    assert ex.stats.bad_chunks == 3


def test_jerk_summary_separates_boundaries():
    j = ChunkBoundaryJerk()
    for t in range(64):
        x = np.full(3, 0.01 * t) + (0.05 if (t // 8) % 2 else 0.0)  # a step every 8 actions
        j.add(x, is_first_of_chunk=t % 8 == 0)
    s = j.summary()
    assert s["boundary"] > 10 * max(s["inside"], 1e-9)


def _seam_run(blend: int, jump: float, n_steps: int = 120) -> tuple[ChunkExecutor, np.ndarray, list[bool]]:
    """A smooth ramp where every chunk's new steps sit ``jump`` off where the last chunk was heading."""
    ex = ChunkExecutor(RtcSchedule(blend=blend))
    in_flight = [(ex.start(0, step_action(0)), 4)]
    xs, seams, last_id = [], [], None
    for t in range(n_steps):
        for r in [r for r, a in in_flight if a <= t]:
            k = ex.stats.chunks + 1
            c = np.stack([step_action(r.step + i) + k * jump for i in range(32)])
            c[: len(r.prefix)] = r.prefix
            assert ex.on_chunk(r.step, c)
        in_flight = [(r, a) for r, a in in_flight if a > t]
        action, req = ex.tick(t)
        if ex.last_fresh:
            xs.append(action[0])
            seams.append(last_id is not None and ex.last_chunk_id != last_id)
            last_id = ex.last_chunk_id
        if req is not None:
            in_flight.append((req, t + 4))
    return ex, np.array(xs), seams


def test_seam_blending_spreads_a_chunk_jump_over_the_blend_steps():
    ex0, x0, _ = _seam_run(blend=0, jump=5.0)
    ex8, x8, _ = _seam_run(blend=8, jump=5.0)
    assert ex0.stats.blended_steps == 0 and ex8.stats.blended_steps > 0
    assert ex8.stats.idle_ticks == 0 and ex8.stats.chunks == ex0.stats.chunks
    # without blending each seam is one 6-unit step (1 of motion + the 5 jump); with it no step exceeds ~2
    assert np.max(np.diff(x0)) == pytest.approx(6.0)
    assert np.max(np.diff(x8)) < 2.0
    # and it still ends up where the chunks go: the same position once a chunk is fully faded in
    j0 = ChunkBoundaryJerk()
    j8 = ChunkBoundaryJerk()
    _, _, s0 = _seam_run(0, 5.0)
    _, _, s8 = _seam_run(8, 5.0)
    for x, s in zip(x0, s0):
        j0.add(np.array([x]), s)
    for x, s in zip(x8, s8):
        j8.add(np.array([x]), s)
    assert j0.summary()["ratio"] > 10 * j8.summary()["ratio"]
    assert j8.summary()["boundary"] < 0.1 * j0.summary()["boundary"]


def test_seam_blending_keeps_a_consistent_chunk_exact():
    """A policy whose chunks agree with each other is executed exactly, blended or not."""
    _, x0, _ = _seam_run(blend=0, jump=0.0)
    _, x8, _ = _seam_run(blend=8, jump=0.0)
    assert np.allclose(x0, x8)
    with pytest.raises(ValueError):
        RtcSchedule(blend=29)
