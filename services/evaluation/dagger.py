"""One DAgger round in simulation (paper section 4): the policy drives, the scripted operator
watches, presses the pedal when the attempt is failing, corrects through the relative motion
mapping and hands back. Only the intervention segments become training data.

Each intervention segment of a recorded attempt is cropped into an episode of its own in the
unified format (same fields as any robot or human episode), so ``egosteer train dagger`` trains on
them like on any other shard, with no special loss masking.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shared.episode import Episode, make_key


def segments(flags: np.ndarray, min_len: int = 8) -> list[tuple[int, int]]:
    """[start, end) runs of True in ``flags`` at least ``min_len`` frames long."""
    f = np.asarray(flags, bool)
    out, start = [], None
    for i, v in enumerate(np.append(f, False)):
        if v and start is None:
            start = i
        elif not v and start is not None:
            if i - start >= min_len:
                out.append((start, i))
            start = None
    return out


def crop(ep: Episode, start: int, end: int, suffix: str) -> Episode:
    """Frames [start, end) of an episode, as an episode of its own."""
    sl = slice(start, end)
    K = ep.K if ep.K.ndim == 2 else ep.K[sl]
    return dataclasses.replace(
        ep, key=make_key(ep.key, suffix), K=K, T_c_w=ep.T_c_w[sl], state=ep.state[sl], action=ep.action[sl],
        hand_valid=ep.hand_valid[sl], timestamps_ns=ep.timestamps_ns[sl] - ep.timestamps_ns[start],
        rgb=None if ep.rgb is None else ep.rgb[sl], rgb_mp4=None, depth=None if ep.depth is None else ep.depth[sl],
        source={**ep.source, "dagger_segment": [int(start), int(end)]},
    )


def crop_robot(rep: Any, start: int, end: int, suffix: str) -> Any:
    """Frames [start, end) of a recorded robot attempt with every robot-only array (the chest camera
    above all: a policy that sees both cameras must be refined on segments that have both)."""
    sl = slice(start, end)

    def cut(a: Any) -> Any:
        return None if a is None else np.asarray(a)[sl]

    chest_T = rep.chest_T_c_w if rep.chest_T_c_w is None or np.ndim(rep.chest_T_c_w) == 2 else cut(rep.chest_T_c_w)
    return dataclasses.replace(
        rep, episode=crop(rep.episode, start, end, suffix), chest_rgb=cut(rep.chest_rgb), chest_depth=cut(rep.chest_depth),
        chest_T_c_w=chest_T, joint_position=cut(rep.joint_position), joint_velocity=cut(rep.joint_velocity),
        joint_target=cut(rep.joint_target), command=cut(rep.command), intervention=cut(rep.intervention), mode=cut(rep.mode),
        act_point=cut(rep.act_point),
        robot={**rep.robot, "dagger_segment": [int(start), int(end)]},
    )


@dataclass
class DaggerSummary:
    attempts: int = 0
    successes: int = 0
    interventions: int = 0
    handovers_ok: int = 0  # interventions after which the attempt went on to succeed
    segments: int = 0
    segment_frames: int = 0
    failed_segments: int = 0  # corrections that ran to the end of an attempt that still failed: not written
    policy_frames: int = 0  # recorded frames the policy drove: never written
    shards: list[str] = field(default_factory=list)
    per_task: dict[str, dict[str, int]] = field(default_factory=dict)

    @property
    def handover_success_rate(self) -> float:
        return self.handovers_ok / self.interventions if self.interventions else float("nan")


def dagger_round(checkpoint: Path | str, tasks: list[str], episodes: int, out_dir: Path | str, *, seed0: int = 20_000,
                 plan: Any | None = None, latency_steps: int = 4, image_size: tuple[int, int] = (160, 120),
                 min_segment: int = 8, on_attempt: Any | None = None,
                 noise_scale: float | None = None, cameras: tuple[str, ...] | None = None,
                 approach: str = "hover", keep_failed: bool = False, workers: int = 1,
                 shard_prefix: str = "dagger") -> DaggerSummary:
    """Run ``episodes`` policy attempts per task with a watching operator; write intervention segments.

    ``workers`` > 1 splits every task's seeds into that many contiguous ranges, one worker process
    each (:func:`dagger_round_parallel`): the same attempts, the same segments.

    ``approach``: how the operator comes onto grasps and presses when correcting ("hover" or
    "sweep", :class:`services.teleop.scripted.expert.Style`); match the demonstrations'.
    A segment the operator drove to the end of an attempt that still failed is a correction that
    did not work (the box it could not lift from where the policy left it): it is counted in
    ``failed_segments`` and not written unless ``keep_failed``. Segments handed back to the policy
    are always written (what came after them is the policy's)."""
    if workers > 1 and episodes > 1:
        return dagger_round_parallel(checkpoint, tasks, episodes, out_dir, workers, seed0=seed0, plan=plan,
                                     latency_steps=latency_steps, image_size=image_size, min_segment=min_segment,
                                     on_attempt=on_attempt, noise_scale=noise_scale, cameras=cameras,
                                     approach=approach, keep_failed=keep_failed)
    import torch

    from services.evaluation.evaluate import check_checkpoint, check_tasks
    from services.policy.runtime import PolicyRuntime
    from services.teleop.policy_drivers import RuntimePolicy
    from services.teleop.recorder import EpisodeRecorder, RobotShardWriter
    from services.teleop.scripted.expert import check_approach
    from services.teleop.scripted.operator import InterventionPlan
    from services.teleop.stack import RobotStack

    check_tasks(tasks)
    check_checkpoint(checkpoint, latency_steps)
    check_approach(approach)
    torch.set_num_threads(1)
    plan = plan or InterventionPlan(on_stall=True, stall_s=2.0, handback_after=None, max_interventions=1)
    runtime = PolicyRuntime(checkpoint, device="cpu", max_frame_age_s=1.0, noise_scale=noise_scale)
    cameras = tuple(cameras or runtime.cameras)  # record what the policy sees
    driver = RuntimePolicy(runtime, latency_steps=latency_steps)
    stack = RobotStack(image_size=image_size, policy=driver)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = DaggerSummary()
    writer = RobotShardWriter(out, prefix=shard_prefix, episodes_per_shard=64)
    try:
        for task in tasks:
            pt = summary.per_task.setdefault(task, {"attempts": 0, "successes": 0, "interventions": 0, "segments": 0,
                                                     "failed_segments": 0})
            for seed in range(seed0, seed0 + episodes):
                rec = EpisodeRecorder(cameras=cameras, depth=False, keep_failures=True)
                driver.reset(seed=seed)
                res = stack.run_episode(task, seed, driver="policy", plan=plan, recorder=rec, approach=approach)
                summary.attempts += 1
                pt["attempts"] += 1
                summary.successes += res.success
                pt["successes"] += res.success
                n_int = len(res.interventions)
                summary.interventions += n_int
                pt["interventions"] += n_int
                if n_int and res.success:
                    summary.handovers_ok += n_int
                rep = res.episode
                if rep is None:
                    continue
                flags = np.asarray(rep.intervention, bool)
                summary.policy_frames += int((~flags).sum())
                for k, (a, b) in enumerate(segments(flags, min_segment)):
                    if not (res.success or keep_failed) and b >= len(flags):
                        summary.failed_segments += 1
                        pt["failed_segments"] += 1
                        continue
                    writer.write(crop_robot(rep, a, b, f"i{k}"))
                    summary.segments += 1
                    pt["segments"] += 1
                    summary.segment_frames += b - a
                res.episode = None
                if on_attempt is not None:
                    on_attempt(res)
    except BaseException:
        writer.abort()
        raise
    writer.close()
    summary.shards = list(writer.shards)
    return summary


@dataclass
class AttemptNote:
    """What a worker reports of each attempt as it ends (the episode itself stays in the worker)."""

    task: str
    seed: int
    reason: str
    success: bool
    interventions: list[Any]


def _round_worker(queue: Any, k: int, args: tuple, kwargs: dict[str, Any]) -> None:
    def note(res: Any) -> None:
        queue.put(("attempt", k, AttemptNote(res.task, res.seed, res.reason, bool(res.success),
                                             [None] * len(res.interventions))))

    try:
        s = dagger_round(*args, **kwargs, on_attempt=note, shard_prefix=f"dagger-w{k}")
        queue.put(("done", k, s))
    except BaseException as e:  # noqa: BLE001 - the parent re-raises it
        queue.put(("error", k, f"{type(e).__name__}: {e}"))


def merge_summaries(parts: list[DaggerSummary]) -> DaggerSummary:
    """One round's summary from the summaries of its seed ranges."""
    out = DaggerSummary()
    for p in parts:
        for f in ("attempts", "successes", "interventions", "handovers_ok", "segments", "segment_frames",
                  "failed_segments", "policy_frames"):
            setattr(out, f, getattr(out, f) + getattr(p, f))
        out.shards += p.shards
        for task, counts in p.per_task.items():
            mine = out.per_task.setdefault(task, dict.fromkeys(counts, 0))
            for key, v in counts.items():
                mine[key] = mine.get(key, 0) + v
    out.shards.sort()
    return out


def dagger_round_parallel(checkpoint: Path | str, tasks: list[str], episodes: int, out_dir: Path | str, workers: int, *,
                          seed0: int = 20_000, on_attempt: Any | None = None, **kwargs: Any) -> DaggerSummary:
    """:func:`dagger_round` in ``workers`` processes, each on a contiguous range of every task's seeds and
    writing its own shards (``dagger-w{k}-*.tar``) into ``out_dir``; ``on_attempt`` gets an
    :class:`AttemptNote` per attempt in this process. A worker that fails fails the round, with its reason."""
    import multiprocessing as mp
    import queue as queues

    from services.evaluation.evaluate import check_checkpoint, check_tasks
    from services.teleop.scripted.expert import check_approach

    check_tasks(tasks)  # refuse before any process starts
    check_checkpoint(checkpoint, kwargs.get("latency_steps", 4))
    check_approach(kwargs.get("approach", "hover"))
    n = min(workers, episodes)
    bounds = [round(i * episodes / n) for i in range(n + 1)]
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    procs = []
    for k in range(n):
        args = (checkpoint, tasks, bounds[k + 1] - bounds[k], out_dir)
        kw = {**kwargs, "seed0": seed0 + bounds[k], "workers": 1}
        p = ctx.Process(target=_round_worker, args=(queue, k, args, kw), daemon=True)
        p.start()
        procs.append(p)
    parts: dict[int, DaggerSummary] = {}
    ok = False
    try:
        while len(parts) < n:
            try:
                kind, k, payload = queue.get(timeout=5.0)
            except queues.Empty:  # check that every worker is still there
                dead = [i for i, p in enumerate(procs) if not p.is_alive() and i not in parts]
                if dead and queue.empty():
                    raise RuntimeError(f"DAgger worker(s) {dead} died (exit codes "
                                       f"{[procs[i].exitcode for i in dead]})") from None
                continue
            if kind == "attempt" and on_attempt is not None:
                on_attempt(payload)
            elif kind == "done":
                parts[k] = payload
            elif kind == "error":
                raise RuntimeError(f"DAgger worker {k} (seeds {seed0 + bounds[k]}..{seed0 + bounds[k + 1] - 1}): {payload}")
        ok = True
    finally:
        for p in procs:  # done: they are exiting; failed: the round is void, stop the others now
            p.join(timeout=10.0 if ok else 0.1)
            if p.is_alive():
                p.terminate()
                p.join(timeout=5.0)
    return merge_summaries([parts[k] for k in range(n)])
