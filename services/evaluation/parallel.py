"""Evaluation trials spread over worker processes, with the same results as one process.

Why: an evaluation is many independent, seeded trials (trial ``i`` of a task uses ``seed0 + i``, and
the policy's noise is reset from that seed), and one trial keeps one core busy (simulator, renderer,
a one-thread policy). Sessions ran two ``egosteer eval`` processes by hand and merged them with
``egosteer eval-merge``; ``--workers N`` does that in one command.

How: the parent hands one trial at a time to each worker over its own pipe, so it always knows which
trial a worker is running. A worker that dies (a segfault in the simulator or the renderer, the
kernel's OOM killer) costs only that trial, recorded as an error with the exit code, and a fresh
worker takes its place. The results come back in the canonical order (task by task, seed by seed),
so ``trials.jsonl`` aside (written as trials finish), the output does not depend on ``workers``.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

from services.evaluation.evaluate import EvalConfig, EvalError, Evaluator, check_checkpoint, check_tasks, trial_items
from services.evaluation.report import Trial, summarize


def evaluate(checkpoint: Path | str, config: EvalConfig, workers: int = 1,
             progress: Callable[[Trial], None] | None = None) -> tuple[list[Trial], dict[str, Any]]:
    """Run ``config``'s trials of ``checkpoint`` in this process (``workers`` <= 1) or in ``workers``
    processes; ``progress`` is called in this process for every trial as it finishes."""
    if workers <= 1:
        return Evaluator(checkpoint, config).run(progress=progress)
    check_tasks(config.tasks)  # the cheap refusals before any process starts
    check_checkpoint(checkpoint, config.latency_steps, config.prefix_mode)
    items = trial_items(config.tasks, config.trials, config.seed0)
    pool = _Pool(Path(checkpoint), config, min(workers, len(items)))
    try:
        done = pool.run(items, progress)
    finally:
        pool.close()
    order = {key: k for k, key in enumerate(items)}
    trials = sorted(done, key=lambda t: order[(t.task, t.seed)])
    return trials, summarize(trials)


def default_workers() -> int:
    """One worker per core this process may use (each trial keeps one core busy)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def resolve_workers(n: int) -> int:
    """A ``--workers`` value: ``n`` processes, 0 for one per core; refused below 0."""
    if n < 0:
        raise ValueError(f"--workers must be >= 0 (0: one per core), not {n}")
    return n or default_workers()


def _serve(conn: Connection, checkpoint: Path, config: EvalConfig) -> None:
    """A worker: build one evaluator, then run the trials it is handed until it gets ``None``."""
    try:
        ev = Evaluator(checkpoint, config)
    except Exception as e:  # noqa: BLE001 - reported to the parent, which refuses the evaluation
        conn.send(("fatal", f"{type(e).__name__}: {e}" if not isinstance(e, EvalError) else str(e)))
        return
    conn.send(("ready", None))
    while True:
        try:
            msg = conn.recv()
        except EOFError:  # the parent went away
            return
        if msg is None:
            return
        task, seed = msg
        conn.send(("done", asdict(ev.trial(task, seed))))


class _Worker:
    def __init__(self, ctx: Any, checkpoint: Path, config: EvalConfig) -> None:
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(child, checkpoint, config), daemon=True)
        self.proc.start()
        child.close()
        self.item: tuple[str, int] | None = None  # the trial it is running
        self.started = time.monotonic()  # when it was handed that trial


class _Pool:
    def __init__(self, checkpoint: Path, config: EvalConfig, n: int) -> None:
        self.ctx = mp.get_context("spawn")  # no forked torch or EGL state in the workers
        self.checkpoint, self.config = checkpoint, config
        self.workers = [_Worker(self.ctx, checkpoint, config) for _ in range(n)]

    def run(self, items: list[tuple[str, int]], progress: Callable[[Trial], None] | None) -> list[Trial]:
        from services.simulator.tasks import TASKS

        pending = deque(items)
        done: list[Trial] = []

        def finish(tr: Trial) -> None:
            done.append(tr)
            if progress is not None:
                progress(tr)

        def hand_out(w: _Worker) -> None:
            w.item = pending.popleft() if pending else None
            w.started = time.monotonic()
            try:
                w.conn.send(w.item)
            except (BrokenPipeError, ConnectionError, OSError):  # it died between two trials: the trial waits
                if w.item is not None:
                    pending.appendleft(w.item)
                w.item = None

        while len(done) < len(items):
            live = [w for w in self.workers if w.proc.is_alive() or w.conn.poll()]
            if not live:
                raise EvalError("every evaluation worker exited")
            for conn in wait([w.conn for w in live], timeout=5.0):
                w = next(x for x in live if x.conn is conn)
                try:
                    kind, payload = w.conn.recv()
                except (EOFError, ConnectionError):
                    w.proc.join(timeout=5.0)
                    self.workers.remove(w)
                    if w.item is not None:  # it died running this trial: a failed trial with its reason
                        task, seed = w.item
                        finish(Trial(task=task, category=TASKS[task].category.value, seed=seed, success=False,
                                     progress=0.0, time_to_success_s=None, reason="error",
                                     error=f"evaluation worker died running this trial (exit code {w.proc.exitcode})"))
                    if pending:
                        self.workers.append(_Worker(self.ctx, self.checkpoint, self.config))
                    continue
                if kind == "fatal":
                    raise EvalError(payload)
                if kind == "done":
                    finish(Trial(**payload))
                hand_out(w)
        return done

    def close(self) -> None:
        for w in self.workers:
            try:
                if w.proc.is_alive():
                    w.conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        for w in self.workers:
            w.proc.join(timeout=10.0)
            if w.proc.is_alive():
                w.proc.terminate()
                w.proc.join(timeout=5.0)
            w.conn.close()
