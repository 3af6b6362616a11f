"""What the policy-diagnosis benchmarks share: a checkpoint with its transform, and demonstration
episodes per task read through the trainer's own loader (so they see exactly what training saw)."""

from __future__ import annotations

import argparse
import glob
from collections import defaultdict
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch


def demo_parser(doc: str) -> argparse.ArgumentParser:
    """The arguments every diagnosis script takes: ``--checkpoint``, ``--shards`` and ``--tasks``."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--shards", required=True)
    ap.add_argument("--tasks", default="pick_up_object,ball_in_bucket,press_button")
    return ap


def load_policy(checkpoint: str) -> tuple[Any, Any, Any, Any]:
    """(model in eval mode, transform, config, SampleAssembler) of a checkpoint directory."""
    from services.policy.model import load_checkpoint
    from services.trainer.episodes import SampleAssembler

    ck = load_checkpoint(checkpoint, with_world_model=False)
    return ck.model.eval(), ck.transform, ck.config, SampleAssembler(ck.config)


def shard_files(pattern: str | None) -> list[str]:
    """The shard files of one glob, or of several joined by commas, sorted and without repeats."""
    return sorted({f for p in (pattern or "").split(",") if p for f in glob.glob(p)})


def demo_episodes(pattern: str, tasks: list[str] | None, cameras: tuple[str, ...],
                  per_task: int | None = None, index_only: bool = False) -> Iterator[tuple[str, Any]]:
    """(task, LoadedEpisode) for the shards matching ``pattern`` (one glob, or several joined by
    commas), at most ``per_task`` per task; with ``index_only`` (task, index entry), nothing decoded."""
    from services.trainer.episodes import index_shard, load_episode

    seen: dict[str, int] = defaultdict(int)
    for shard in shard_files(pattern):
        for entry in index_shard(shard).episodes:
            if (tasks is not None and entry.task not in tasks) or (per_task is not None and seen[entry.task] >= per_task):
                continue
            seen[entry.task] += 1
            yield entry.task, (entry if index_only else load_episode(shard, entry, cameras))


def instructed_side(text: str) -> str:
    """The hand an instruction names: "left" or "right" (right when it names none, as the tasks do)."""
    return "left" if "left hand" in text.lower() else "right"


def instructed_wrist(le: Any) -> slice:
    """The 48-D slice of the wrist position of the hand the episode's instruction names (right if none)."""
    from shared.layout import HAND_SLICES

    return HAND_SLICES[instructed_side(le.ep.instructions[0])].wrist_pos


def observation(tf: Any, sample: dict[str, Any]) -> dict[str, Any]:
    """The transform's inference item for a training sample (its targets and label dropped)."""
    return tf({k: v for k, v in sample.items() if k not in ("actions", "action_mask", "delay", "act_point")})


def deterministic_chunk(model: Any, tf: Any, item: dict[str, Any], point: torch.Tensor | None = None) -> np.ndarray:
    """The absolute chunk (h, 48) in the current camera frame, sampled from zero initial noise."""
    h = model.config.inputs.chunk_horizon
    with torch.no_grad():
        a = model.sample_actions(tf.collate([item]), noise=torch.zeros(1, h, 48), point=point).actions
    return tf.decode_actions(a[0].numpy(), item["state_t"])


def warmup_cosine(opt: torch.optim.Optimizer, steps: int, warmup: int = 100, floor: float = 0.1
                  ) -> torch.optim.lr_scheduler.LambdaLR:
    """The refit scripts' learning-rate schedule: linear warm-up over ``warmup`` steps, then a cosine
    from the full rate down to ``floor`` of it at ``steps``."""
    return torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warmup) * (floor + (1 - floor) * 0.5 * (1 + np.cos(np.pi * min(s, steps) / max(1, steps)))))
