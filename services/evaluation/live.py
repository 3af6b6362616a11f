"""Trials through the running stack, in real time, with asynchronous inference over the bus.

The in-process :class:`~services.evaluation.evaluate.Evaluator` simulates the inference latency;
this one measures the real thing: the simulator service paces physics at real time, the policy
server answers over Zenoh while the arbiter keeps executing the committed prefix, and the controller
tracks the targets at 100 Hz. A trial is:

1. ``rpc/simulator pause``, ``reset {task, seed}``: the seeded scene and its instruction;
2. the instruction on ``policy/instruction`` (confirmed on the policy server's status);
3. ``rpc/simulator resume``, ``rpc/arbiter start {"mode": "policy"}``; then ``sim/task_state`` is watched until success,
   the task's time limit (or ``max_time_s``), or a stalled simulator;
4. ``rpc/arbiter stop``; the arbiter's executor counts (chunks, pauses, late chunks) and the
   privileged scene before/after (was a look-alike moved?) go into the trial record.

Results use the same :class:`~services.evaluation.report.Trial` records and tables as ``egosteer eval``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from services.evaluation.evaluate import check_tasks, right_object, run_trials
from services.evaluation.report import Trial
from shared import schemas


class LiveError(RuntimeError):
    """The stack is not there or refused a step of the trial protocol."""


@dataclass
class LiveConfig:
    tasks: Sequence[str]
    trials: int = 1
    seed0: int = 10_000
    max_time_s: float | None = None  # cut each trial at this many simulated seconds (default: the task's limit)
    instruction_level: int | None = None
    rpc_timeout_s: float = 10.0


class LiveEvaluator:
    """Drives trials on a stack reached through ``node`` (a :class:`shared.bus.node.Node`)."""

    def __init__(self, node: Any, config: LiveConfig) -> None:
        check_tasks(config.tasks)
        self.node, self.config = node, config
        self._cv = threading.Condition()
        self._task: schemas.TaskState | None = None
        node.subscribe(node.topics.task_state, schemas.TaskState, self._on_task)

    def _on_task(self, msg: schemas.TaskState) -> None:
        with self._cv:
            self._task = msg
            self._cv.notify_all()

    def _rpc(self, service: str, method: str, params: dict[str, Any] | None = None) -> dict[str, Any]:
        try:
            reply = self.node.rpc(self.node.topics.rpc(service), method, params or {}, timeout=self.config.rpc_timeout_s)
        except TimeoutError as e:
            raise LiveError(f"{service} did not answer {method!r} ({e})") from None
        if not reply.ok:
            raise LiveError(f"{service} refused {method!r}: {reply.error}")
        return dict(reply.result)

    def _set_instruction(self, text: str, timeout: float = 5.0) -> None:
        """Publish, then wait until the policy server reports it (so the first request carries it)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.node.put_text(self.node.topics.instruction, text)
            st = self._rpc("policy", "status")
            if st.get("details", {}).get("instruction") == text:
                return
            time.sleep(0.1)
        raise LiveError("the policy server did not take the instruction within "
                        f"{timeout:.0f}s (is `policy` running on this robot id?)")

    def trial(self, task: str, seed: int) -> Trial:
        from services.simulator.tasks import TASKS

        cfg = self.config
        category = TASKS[task].category.value
        t0 = time.perf_counter()
        instr = ""
        try:
            self._rpc("arbiter", "stop")
            self._rpc("simulator", "pause")  # the scene waits while the episode is set up
            reset = self._rpc("simulator", "reset", {"task": task, "seed": seed,
                                                     **({"instruction_level": cfg.instruction_level}
                                                        if cfg.instruction_level else {})})
            instr = str(reset.get("instruction", ""))
            episode = str(reset.get("episode_id", ""))
            priv0 = self._rpc("simulator", "privileged")
            self._set_instruction(instr)
            self._rpc("simulator", "resume")
            self._rpc("arbiter", "start", {"mode": "policy"})
            limit = float(TASKS[task].time_limit)
            if cfg.max_time_s is not None:
                limit = min(limit, cfg.max_time_s)
            last = self._watch(episode, limit)
            arb = self._rpc("arbiter", "status").get("details", {})
            self._rpc("arbiter", "stop")
            priv1 = self._rpc("simulator", "privileged")
            ro, moved = right_object(priv0, priv1)
            ok = bool(last.success)
            reason = "success" if ok else ("timeout" if last.sim_time >= limit - 1e-6 or last.done else "failure")
            ex = arb.get("executor", {}) if isinstance(arb.get("executor"), dict) else {}
            return Trial(task=task, category=category, seed=seed, success=ok, progress=1.0 if ok else float(last.progress),
                         time_to_success_s=float(last.sim_time) if ok else None, reason=reason, instruction=instr,
                         right_object=ro, wrong_objects_moved=moved, wall_s=time.perf_counter() - t0,
                         extra={"executor": ex, "mode": "live", "episode_id": episode})
        except Exception as e:  # noqa: BLE001 - a broken trial is recorded with its reason; the run goes on
            try:
                self._rpc("arbiter", "stop")
                self._rpc("simulator", "resume")
            except Exception:  # noqa: BLE001
                pass
            return Trial(task=task, category=category, seed=seed, success=False, progress=0.0, time_to_success_s=None,
                         reason="error", instruction=instr, error=f"{type(e).__name__}: {e}", wall_s=time.perf_counter() - t0)

    def _watch(self, episode: str, limit_s: float) -> schemas.TaskState:
        """Task states of ``episode`` until success or ``limit_s`` simulated seconds; raises if the sim stalls."""
        stall_s = 5.0
        last_change = time.monotonic()
        last: schemas.TaskState | None = None
        with self._cv:
            while True:
                msg = self._task
                if msg is not None and (not episode or msg.episode_id == episode):
                    if last is None or msg.sim_time > last.sim_time:
                        last_change = time.monotonic()
                    last = msg
                    if msg.success or msg.sim_time >= limit_s or msg.done:
                        return msg
                if time.monotonic() - last_change > stall_s:
                    raise LiveError(f"no task progress from the simulator for {stall_s:.0f}s")
                self._cv.wait(0.2)

    def run(self, progress: Callable[[Trial], None] | None = None) -> tuple[list[Trial], dict[str, Any]]:
        return run_trials(self.trial, self.config.tasks, self.config.trials, self.config.seed0, progress)
