"""Helpers for the trainer tests (a uniquely named module: ``conftest`` is ambiguous across test dirs)."""

from __future__ import annotations

import io
import json
import os
import socket
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def base_config(run_dir: str | Path, shards: dict[str, list[str]], **over) -> dict:
    """A tiny, fast training config in the YAML layout (in-process, no workers)."""
    cfg = {
        "recipe": "posttrain",
        "run_dir": str(run_dir),
        "seed": 0,
        "model": {"name": "egosteer-tiny"},
        "data": {
            "datasets": [{"name": n, "shards": p, "weight": 1.0} for n, p in shards.items()],
            "buffer_size": 8, "window": 4, "streams": 1, "num_workers": 0, "norm_stats_samples": 256,
        },
        "optim": {"steps": 2, "batch_size": 2, "warmup_steps": 1, "backbone_warmup_steps": 1},
        "parallel": {"precision": "fp32", "gc_interval": 1},
        "checkpoint": {"every": 100, "keep": 2},
        "log": {"every": 1, "progress": False},
    }
    for k, v in over.items():
        cur = cfg
        parts = k.split(".")
        for p in parts[:-1]:
            cur = cur.setdefault(p, {})
        cur[parts[-1]] = v
    return cfg


def corrupt_copy(src: str, dst: str, mode: str = "garbage") -> str:
    """A corrupt shard: random bytes, or a valid shard cut in the middle of a member."""
    data = Path(src).read_bytes()
    if mode == "garbage":
        Path(dst).write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    else:
        Path(dst).write_bytes(data[: len(data) // 2 + 100])
    return dst


def write_shard_with_nan_actions(path: str, frames: int = 40, nan_frames: tuple[int, ...] = (10,)) -> str:
    """One episode whose action.npy holds NaN at ``nan_frames`` (the writer refuses such episodes,
    so the member is replaced after encoding: exactly what a buggy exporter could produce)."""
    from services.curation.episode_format import ShardWriter, episode_to_sample
    from services.trainer.synthetic import synthetic_episode

    ep = synthetic_episode("nanep", frames, seed=5)
    members = episode_to_sample(ep)
    a = np.array(ep.action, dtype=np.float32)
    for t in nan_frames:
        a[t] = np.nan
    b = io.BytesIO()
    np.save(b, a, allow_pickle=False)
    members["action.npy"] = b.getvalue()
    with ShardWriter(path) as w:
        w.write_sample("nanep", members)
    return path


def write_intervention_shard(path: str, frames: int = 40, segment: tuple[int, int] = (10, 25)) -> str:
    """One episode with ``intervention.npy`` marking frames [a, b) as a DAgger correction."""
    from services.curation.episode_format import ShardWriter, episode_to_sample
    from services.trainer.synthetic import synthetic_episode

    ep = synthetic_episode("dagger_ep", frames, seed=9)
    members = episode_to_sample(ep)
    iv = np.zeros(frames, bool)
    iv[segment[0] : segment[1]] = True
    b = io.BytesIO()
    np.save(b, iv, allow_pickle=False)
    members["intervention.npy"] = b.getvalue()
    with ShardWriter(path) as w:
        w.write_sample("dagger_ep", members)
    return path


def read_metrics(run_dir: str | Path) -> list[dict]:
    p = Path(run_dir) / "metrics.jsonl"
    return [json.loads(x) for x in p.read_text().splitlines() if x.strip()] if p.is_file() else []


def subprocess_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    env["OMP_NUM_THREADS"] = "1"
    env.pop("WORLD_SIZE", None)
    env.pop("RANK", None)
    return env


def write_task_shard(path, tasks_and_frames: list[tuple[str, int]], seed: int) -> str:
    """One shard whose episodes name their task in meta source.task, as the sim recorder writes it."""
    from services.curation.episode_format import make_key, write_shard
    from services.trainer.synthetic import synthetic_episode

    eps = []
    for i, (task, n) in enumerate(tasks_and_frames):
        ep = synthetic_episode(make_key(f"{task}-{seed}", 0, i), n, (64, 64), seed=seed * 1000 + i)
        ep.source = {"dataset": "egosteer-sim", "task": task, "seed": i}
        eps.append(ep)
    write_shard(str(path), eps)
    return str(path)
