"""Scripted demonstration collection through the whole stack (library; the CLI wraps it).

In process (default): :class:`~services.teleop.stack.RobotStack` runs operator -> arbiter ->
controller -> simulator -> recorder in one loop on simulated time, as fast as the CPU allows.
Over the bus: :func:`services.teleop.bus_collect.collect_bus` drives the same cores as separate
services over Zenoh in real time.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.teleop.perturb import PerturbConfig
from services.teleop.stack import EpisodeResult, RobotStack


@dataclass
class CollectSummary:
    results: list[EpisodeResult] = field(default_factory=list)
    shards: list[str] = field(default_factory=list)
    wall_s: float = 0.0

    def by_task(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for r in self.results:
            d = out.setdefault(r.task, {"episodes": 0, "success": 0, "sim_s": 0.0, "wall_s": 0.0, "reasons": {}})
            d["episodes"] += 1
            d["success"] += int(r.success)
            d["sim_s"] += r.sim_time
            d["wall_s"] += r.wall_time
            d["reasons"][r.reason] = d["reasons"].get(r.reason, 0) + 1
        for d in out.values():
            d["rate"] = d["success"] / max(d["episodes"], 1)
        return out


def collect(
    tasks: Iterable[str],
    episodes: int,
    *,
    seed0: int = 0,
    out_dir: str | Path | None = None,
    record: bool = True,
    image_size: tuple[int, int] | None = (320, 240),
    keep_failures: bool = False,
    episodes_per_shard: int = 32,
    prefix: str = "demos",
    on_episode: Callable[[EpisodeResult], None] | None = None,
    stack: RobotStack | None = None,
    perturb: PerturbConfig | None = None,
    max_time: float | None = None,
    approach: str = "hover",
) -> CollectSummary:
    """``episodes`` scripted attempts per task, seeds ``seed0 .. seed0+episodes-1``.

    With ``record`` (and ``out_dir``) every kept attempt is written to WebDataset shards; failures
    are dropped unless ``keep_failures`` (they carry ``success=False`` in their metadata).
    ``perturb`` disturbs the executed wrists and records the clean command (DART,
    :mod:`services.teleop.perturb`); the episodes' metadata carry its sigma. ``max_time`` cuts every
    attempt at that many simulated seconds (with ``keep_failures``: the opening seconds of many scenes;
    the trainer masks the chunk steps past an episode's end, so their labels stay true). ``approach``
    is the operator's way onto grasps and presses ("hover" or "sweep", see
    :class:`services.teleop.scripted.expert.Style`); it is recorded in every episode's metadata.
    """
    import time

    from services.teleop.recorder import EpisodeRecorder, RobotShardWriter

    t0 = time.perf_counter()
    render = record and out_dir is not None
    st = stack or RobotStack(image_size=image_size if render else None)
    summary = CollectSummary()
    writer = RobotShardWriter(out_dir, prefix, episodes_per_shard) if render else None
    # Seed-major order: every shard holds every task. With one task per shard a trainer's stream
    # reads one task for hundreds of samples, and a small shuffle buffer then feeds it single-task
    # batches for hundreds of steps (what the CPU recipes' 256-sample buffer did to the sim demos).
    order = [(task, seed) for seed in range(seed0, seed0 + episodes) for task in tasks]
    try:
        for task, seed in order:
            rec = EpisodeRecorder(keep_failures=keep_failures) if writer is not None else None
            res = st.run_episode(task, seed, recorder=rec, perturb=perturb, max_time=max_time, approach=approach)
            if writer is not None and res.episode is not None:
                writer.write(res.episode)
            res.episode = None  # do not keep the frames in memory
            summary.results.append(res)
            if on_episode is not None:
                on_episode(res)
        if writer is not None:
            writer.close()
            summary.shards = list(writer.shards)
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    summary.wall_s = time.perf_counter() - t0
    return summary
