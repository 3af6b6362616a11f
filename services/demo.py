"""The README's main command (``make demo`` -> ``egosteer demo``).

Brings up the local stack from compose.yaml on a free loopback port (router, simulator,
controller, arbiter, policy server with the trained ``egosteer-tiny-sim`` checkpoint, monitor,
recorder, curation API and worker), waits until every service has announced itself, then runs a
few instructed episodes through it in real time (:class:`~services.evaluation.live.LiveEvaluator`:
reset the seeded scene, send its instruction, let the policy drive, watch the task state), prints
their outcomes and what the monitor saw (services alive, topic rates incl. cameras and chunks,
decode errors), and shuts everything down cleanly. ``--rerun FILE.rrd`` also records the cameras,
chunks and task states for the Rerun viewer.

On a small machine (fewer than 8 CPU cores) the simulator runs below real time (``rtf``, see
:func:`default_rtf`) and the controller and arbiter tick on simulated time (:mod:`shared.simclock`),
so the policy has its 4 action steps of *simulated* time to answer, as on a deployment GPU. How slow
is measured, not guessed: before the first episode the policy server times a few chunks under the
stack's load (its ``benchmark`` RPC) and the simulator is slowed (``set_rtf``) until a chunk takes at
most half of its deadline (:func:`paced_rtf`); a 3 s warm-up episode (not reported) then checks that
pace against the chunks served while an episode runs, and so does every episode after it. Why: one machine ran chunks in 190-520 ms under the stack's load (45 ms alone for an
older model), so a fixed 0.25x met the 533 ms budget on one run and missed it on most chunks of the next.

Exit 0 only if every service came up, the bus carried typed messages from each of them, and every
episode ran to an outcome (success or not: a tiny CPU-trained policy fails some) with chunks from
the policy server.
"""

from __future__ import annotations

import math
import os
import time

from services.launcher import ServiceDied, make_stack
from services.monitor.monitor import BusMonitor, render_text
from shared.bus.config import BusConfig
from shared.bus.node import Node
from shared.layout import CONTROL_HZ


#: (task, seed) of the demo's episodes, held-out seeds: the served checkpoint's two best tasks in the
#: in-process evaluation (h10: lift_box 15/20, close_laptop 11/20; it fails close_laptop seed 10000
#: there and solves 10008 in 4.9 s; through the stack here 10008 in 4.6 s, while 10002, solved in
#: process, timed out at 15 %) and one it does not do yet
DEMO_EPISODES: tuple[tuple[str, int], ...] = (("lift_box", 10_000), ("close_laptop", 10_008), ("pick_up_object", 10_000))


#: the real-time factor of the simulator on machines with fewer than 8 cores (benchmarks/README.md,
#: session 9: on 2 cores 112 of 123 chunks missed their deadline at 1.0, none of 103 at 0.25)
SMALL_MACHINE_RTF = 0.25


def default_rtf(cpus: int | None = None) -> float:
    """1.0 (real time) with 8 or more CPU cores, else :data:`SMALL_MACHINE_RTF`."""
    cpus = cpus if cpus is not None else (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
    return 1.0 if cpus >= 8 else SMALL_MACHINE_RTF


#: the share of the RTC deadline (``delay`` steps of simulated time) a chunk's latency may take
DEADLINE_SHARE = 0.5
#: pacing never slows the simulator below this: its cameras then still come every 0.33 s of wall
#: time, inside the policy server's 0.5 s frame-age limit
MIN_PACED_RTF = 0.1
#: simulated seconds of the demo's unreported warm-up episode (:meth:`Pacer.warm_up`)
WARM_UP_S = 3.0
#: the RTC delay of the stack's arbiter (action steps at 30 Hz)
STACK_DELAY_STEPS = 4


def paced_rtf(latency_ms: float, cap: float, delay: int = STACK_DELAY_STEPS, hz: float = CONTROL_HZ,
              share: float = DEADLINE_SHARE, floor: float = MIN_PACED_RTF) -> float:
    """The fastest simulator pace, at most ``cap``, at which a chunk that takes ``latency_ms`` of wall
    time uses at most ``share`` of its deadline (``delay`` control steps of simulated time); rounded
    down to 0.01 and never below ``floor``."""
    if not latency_ms > 0:
        return cap
    rtf = share * (delay / hz) / (latency_ms / 1e3)
    return max(floor, min(cap, math.floor(rtf * 100 + 1e-9) / 100))


def clock_env(rtf: float) -> dict[str, str]:
    """compose.yaml variables for a simulator at ``rtf`` x real time (sim-clocked control below 1)."""
    if not 0 < rtf <= 1.0:
        raise ValueError(f"rtf must be in (0, 1], got {rtf}")
    return {"EGOSTEER_SIM_RTF": f"{rtf:g}", "EGOSTEER_CLOCK": "sim" if rtf < 1.0 else "wall"}


def run_demo(duration: float = 3.0, port: int | None = None, say=print,
             episodes: tuple[tuple[str, int], ...] = DEMO_EPISODES, max_episode_s: float = 15.0,
             rerun: str | None = None, rtf: float | None = None) -> int:
    """``rtf`` given: the simulator runs at exactly that pace. None: :func:`default_rtf`, and below
    real time paced to the policy's measured latency (:class:`Pacer`)."""
    pace = rtf is None
    rtf = default_rtf() if rtf is None else float(rtf)
    stack = make_stack(port=port, extra_env=clock_env(rtf))
    say(f"[demo] starting {', '.join(stack.services)} on {stack.endpoint}")
    if rtf < 1.0:
        say(f"[demo] simulator at {rtf:g}x real time, controller and arbiter on simulated time "
            f"(fewer than 8 CPU cores here; --rtf 1 for real time)")
    t0 = time.monotonic()
    try:
        stack.start(say)
        node = Node("demo", BusConfig(connect=(stack.endpoint,), robot_id=stack.robot_id))
        try:
            logger = None
            if rerun:
                from services.monitor.monitor import RerunLogger

                logger = RerunLogger(rerun)
            mon = BusMonitor(node, on_message=logger)
            say(f"[demo] stack ready in {time.monotonic() - t0:.1f}s")
            end = time.monotonic() + duration
            while time.monotonic() < end:
                stack.check()
                time.sleep(0.2)
            pacer = Pacer(node, rtf, say) if pace and rtf < 1.0 else None
            if pacer is not None and episodes:
                pacer.calibrate()
                pacer.warm_up(*episodes[0])
            trials = run_episodes(node, stack, episodes, max_episode_s, say, pacer=pacer) if episodes else []
            snap = mon.snapshot()
            if logger is not None:
                logger.rr.disconnect()  # flushes the .rrd
                say(f"[demo] Rerun recording: {rerun} (open with `rerun {rerun}`)")
        finally:
            node.close()
        say(render_text(snap, stack_prefix(stack)))
        broken = [t for t in trials if t.reason == "error" or not t.extra.get("executor", {}).get("chunks")]
        if broken:
            for t in broken:
                say(f"[demo] FAILED episode {t.task} seed {t.seed}: {t.error or 'no chunks from the policy'}")
            return 1
        expected = {s.service_name for s in stack.services.values() if not s.oneshot}
        alive = {s["service"] for s in snap["services"] if s["alive"]}
        statuses = {t["topic"].split("/")[3] for t in snap["topics"] if "/status/" in t["topic"] and t["count"] > 0}
        missing = sorted(expected - alive)
        silent = sorted(expected - statuses)
        if missing or silent:
            say(f"[demo] FAILED: not alive: {missing or 'none'}; no status messages from: {silent or 'none'}")
            return 1
        say(f"[demo] OK: {len(alive)} services alive, {len(snap['topics'])} topics, decode errors: {snap['decode_errors'] or 'none'}")
        return 0
    except ServiceDied as e:
        say(f"[demo] ERROR: {e}")
        return 1
    except RuntimeError as e:
        say(f"[demo] ERROR: {e}")
        return 1
    finally:
        stack.stop(say=say)
        say(f"[demo] stopped; logs in {stack.log_dir}")


class Pacer:
    """Keeps a sim-clocked stack's simulator slow enough for the policy's deadline (see the module
    docstring): :meth:`calibrate` from the server's benchmark, :meth:`check` from its served chunks.
    It only ever slows the simulator down."""

    def __init__(self, node: Node, rtf: float, say=print, bench_chunks: int = 6) -> None:
        from services.policy.client import PolicyClient

        self.node, self.rtf, self.say, self.bench_chunks = node, float(rtf), say, bench_chunks
        self.client = PolicyClient(node, timeout=5.0)

    def _set(self, rtf: float, why: str) -> None:
        reply = self.node.rpc(self.node.topics.rpc("simulator"), "set_rtf", {"rtf": rtf}, timeout=10.0)
        if not reply.ok:
            self.say(f"[demo] WARNING: the simulator refused set_rtf {rtf:g}: {reply.error}")
            return
        self.say(f"[demo] {why}: simulator from {self.rtf:g}x to {rtf:g}x real time")
        self.rtf = rtf

    def _apply(self, latency_ms: float, why: str) -> None:
        target = paced_rtf(latency_ms, cap=self.rtf)
        if latency_ms > 0 and paced_rtf(latency_ms, cap=1.0, floor=0.0) < MIN_PACED_RTF:
            self.say(f"[demo] WARNING: {latency_ms:.0f} ms per chunk: even at {MIN_PACED_RTF:g}x some chunks may be late")
        if target < self.rtf:
            self._set(target, why)

    def calibrate(self) -> None:
        """Time a few chunks on the server now, under the stack's load; slow the simulator to fit."""
        try:
            b = self.client.benchmark(self.bench_chunks, timeout=120.0)
        except (RuntimeError, TimeoutError) as e:  # PolicyRefused is a RuntimeError
            self.say(f"[demo] WARNING: the policy server's benchmark failed ({e}); simulator stays at {self.rtf:g}x")
            return
        deadline_ms = STACK_DELAY_STEPS / CONTROL_HZ * 1e3
        self.say(f"[demo] policy benchmark under the stack's load: median {b['median_ms']:.0f} ms, p90 {b['p90_ms']:.0f} ms "
                 f"per chunk; the deadline is {deadline_ms:.0f} ms of simulated time, {deadline_ms / self.rtf:.0f} ms "
                 f"of wall time at {self.rtf:g}x")
        self._apply(float(b["p90_ms"]), f"p90 {b['p90_ms']:.0f} ms > {DEADLINE_SHARE:.0%} of the deadline")

    def warm_up(self, task: str, seed: int, seconds: float = WARM_UP_S) -> None:
        """A short unreported episode, so that the pace comes from chunks served under the load of a
        running episode (controller tracking, recorder, monitor): here they took 1.6x the
        benchmark's p90 (376 against 235 ms) and twice its mean."""
        from services.evaluation.live import LiveConfig, LiveEvaluator

        ev = LiveEvaluator(self.node, LiveConfig(tasks=[task], trials=1, seed0=seed, max_time_s=seconds))
        tr = ev.trial(task, seed)
        ex = tr.extra.get("executor", {})
        self.say(f"[demo] warm-up ({task}, {seconds:g} s simulated, not reported): {ex.get('chunks', 0)} chunks, "
                 f"{ex.get('late_chunks', 0)} late")
        self.check()

    def check(self, details: dict | None = None) -> None:
        """After an episode: the p90 of the chunks served lately, against the current pace.
        ``details``: the policy server's status details if the caller already has them."""
        if details is None:
            details = policy_details(self.node)
        recent = details.get("recent_total_ms") or {}
        p90 = float(recent.get("p90_ms", 0.0) or 0.0)
        self._apply(p90, f"served chunks' p90 {p90:.0f} ms")


def run_episodes(node, stack, episodes, max_episode_s: float, say=print, pacer: Pacer | None = None) -> list:
    """Instructed episodes through the running stack; prints one line each and a results table."""
    from services.evaluation.live import LiveConfig, LiveEvaluator
    from services.evaluation.report import markdown, summarize

    trials = []
    for task, seed in episodes:
        ev = LiveEvaluator(node, LiveConfig(tasks=[task], trials=1, seed0=seed, max_time_s=max_episode_s))
        stack.check()
        tr = ev.trial(task, seed)
        ex = tr.extra.get("executor", {})
        outcome = f"success in {tr.time_to_success_s:.1f}s" if tr.success else f"{tr.reason} (progress {tr.progress:.0%})"
        say(f"[demo] episode {task} seed {seed}: \"{tr.instruction}\" -> {outcome}; "
            f"{ex.get('chunks', 0)} chunks, {ex.get('idle_ticks', 0)} pauses, {ex.get('late_chunks', 0)} late"
            + (f"; error: {tr.error}" if tr.error else ""))
        details = policy_details(node)
        if details.get("mean_timing_ms"):
            say(f"[demo]   policy inference so far: {timing_line(details)}")
        trials.append(tr)
        if pacer is not None:
            pacer.check(details)
    say(markdown(summarize(trials), title="Instructed episodes (live stack, asynchronous inference)"))
    return trials


def policy_details(node) -> dict:
    """The policy server's status details (one ``status`` RPC); {} if it does not answer."""
    try:
        reply = node.rpc(node.topics.rpc("policy"), "status", {}, timeout=5.0)
    except TimeoutError:
        return {}
    return dict(dict(reply.result).get("details") or {}) if reply.ok else {}


def timing_line(details: dict) -> str:
    """``N chunks, mean preprocess .. ms, backbone .. ms, ...`` from the server's status details."""
    mean = details.get("mean_timing_ms") or {}
    return f"{details.get('chunks', 0)} chunks, mean " + ", ".join(f"{k.removesuffix('_ms')} {v:.0f} ms" for k, v in mean.items())


def stack_prefix(stack) -> str:
    return f"egosteer/{stack.robot_id}/"
