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
so the policy has its 4 action steps of *simulated* time to answer, as on a deployment GPU.

Exit 0 only if every service came up, the bus carried typed messages from each of them, and every
episode ran to an outcome (success or not: a tiny CPU-trained policy fails some) with chunks from
the policy server.
"""

from __future__ import annotations

import os
import time

from services.launcher import ServiceDied, make_stack
from services.monitor.monitor import BusMonitor, render_text
from shared.bus.config import BusConfig
from shared.bus.node import Node


#: (task, seed) of the demo's episodes, held-out seeds: the committed checkpoint's two best tasks in
#: the in-process evaluation (lift_box 65-75 %, close_laptop 55-60 %) and one it does not do yet
DEMO_EPISODES: tuple[tuple[str, int], ...] = (("lift_box", 10_000), ("close_laptop", 10_000), ("pick_up_object", 10_000))


#: the real-time factor of the simulator on machines with fewer than 8 cores (benchmarks/README.md,
#: session 9: on 2 cores 112 of 123 chunks missed their deadline at 1.0, none of 103 at 0.25)
SMALL_MACHINE_RTF = 0.25


def default_rtf(cpus: int | None = None) -> float:
    """1.0 (real time) with 8 or more CPU cores, else :data:`SMALL_MACHINE_RTF`."""
    cpus = cpus if cpus is not None else (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
    return 1.0 if cpus >= 8 else SMALL_MACHINE_RTF


def clock_env(rtf: float) -> dict[str, str]:
    """compose.yaml variables for a simulator at ``rtf`` x real time (sim-clocked control below 1)."""
    if not 0 < rtf <= 1.0:
        raise ValueError(f"rtf must be in (0, 1], got {rtf}")
    return {"EGOSTEER_SIM_RTF": f"{rtf:g}", "EGOSTEER_CLOCK": "sim" if rtf < 1.0 else "wall"}


def run_demo(duration: float = 3.0, port: int | None = None, say=print,
             episodes: tuple[tuple[str, int], ...] = DEMO_EPISODES, max_episode_s: float = 15.0,
             rerun: str | None = None, rtf: float | None = None) -> int:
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
            trials = run_episodes(node, stack, episodes, max_episode_s, say) if episodes else []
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


def run_episodes(node, stack, episodes, max_episode_s: float, say=print) -> list:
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
        trials.append(tr)
    say(markdown(summarize(trials), title="Instructed episodes (live stack, asynchronous inference)"))
    return trials


def stack_prefix(stack) -> str:
    return f"egosteer/{stack.robot_id}/"
