"""Trainer fixtures: small synthetic shards (64x64, tens of frames), a VLM example, the tiny config."""

from __future__ import annotations

import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def shard_sets(tmp_path_factory):
    """Two datasets: A (4 shards x 2 episodes x 40 frames) and B (2 shards x 2 episodes x 60 frames)."""
    from services.trainer.synthetic import write_synthetic_shards

    d = tmp_path_factory.mktemp("shards")
    a = write_synthetic_shards(d / "a", shards=4, episodes_per_shard=2, frames=40, seed=1, prefix="a")
    b = write_synthetic_shards(d / "b", shards=2, episodes_per_shard=2, frames=60, seed=2, prefix="b")
    return {"a": a, "b": b, "dir": d}


@pytest.fixture(scope="session")
def vlm_dir(tmp_path_factory):
    from services.trainer.vlm import write_example

    return write_example(tmp_path_factory.mktemp("vlm"), n=12)


@pytest.fixture(scope="session")
def tiny_cfg():
    from services.policy.model import get_config

    return get_config("egosteer-tiny")


@pytest.fixture(scope="session")
def specs(shard_sets, tmp_path_factory):
    from services.trainer.config import DatasetConfig
    from services.trainer.data import build_datasets

    ds = [DatasetConfig("a", shard_sets["a"], 2.0), DatasetConfig("b", shard_sets["b"], 5.0)]
    return build_datasets(ds, {"a": shard_sets["a"], "b": shard_sets["b"]}, str(tmp_path_factory.mktemp("index")))
