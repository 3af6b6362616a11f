"""EgoSteer trainer (paper section 5, appendix C): streaming mixtures, the joint objective, HSDP.

In-process API (the learning loop of issue 8 calls these)::

    from services.trainer import train, load_config, recipe_config

    result = train("services/trainer/recipes/posttrain-tiny.yaml", {"optim.steps": 200})
    cfg = recipe_config("dagger", datasets={"robot": robot_shards, "dagger": intervention_shards},
                        checkpoint=str(result.checkpoint), run_dir="runs/dagger1", steps=100,
                        weights={"dagger": 5.0}, segments={"dagger": "intervention"})
    policy_dir = train(cfg).checkpoint       # a save_checkpoint directory, servable as is

Heavy modules (torch, the model) are imported by the functions that need them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from services.trainer.config import ConfigError, TrainConfig, load_config, recipe_defaults

if TYPE_CHECKING:  # pragma: no cover
    from services.trainer.loop import TrainResult


def train(config: Any, overrides: dict[str, Any] | None = None) -> "TrainResult":
    """See :func:`services.trainer.loop.train`."""
    from services.trainer.loop import train as _train

    return _train(config, overrides)


def recipe_config(recipe: str, *, datasets: dict[str, list[str]], run_dir: str, checkpoint: str | None = None,
                  steps: int | None = None, batch_size: int | None = None, model: str = "egosteer-tiny",
                  weights: dict[str, float] | None = None, segments: dict[str, str] | None = None,
                  overrides: dict[str, Any] | None = None) -> TrainConfig:
    """A :class:`TrainConfig` for one stage from shard lists (``{name: [paths or globs]}``)."""
    from services.trainer.loop import as_config

    d: dict[str, Any] = {
        "recipe": recipe, "run_dir": run_dir, "model": {"name": model},
        "init": {"checkpoint": checkpoint},
        "data": {"datasets": [{"name": n, "shards": list(p), "weight": float((weights or {}).get(n, 1.0)),
                               "segments": (segments or {}).get(n, "all")} for n, p in datasets.items()]},
        "optim": {},
    }
    if steps is not None:
        d["optim"]["steps"] = steps
    if batch_size is not None:
        d["optim"]["batch_size"] = batch_size
    return as_config(d, overrides)


__all__ = ["ConfigError", "TrainConfig", "load_config", "recipe_config", "recipe_defaults", "train"]
