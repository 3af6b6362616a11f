"""Fixtures shared by the evaluation tests."""

from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def fixed_checkpoint(tmp_path_factory) -> Path:
    """A fixed (freshly initialised, seeded) tiny policy: the evaluator must count it identically twice."""
    from services.policy.model import build_model, default_transform, get_config, save_checkpoint

    cfg = get_config("egosteer-tiny")
    cfg.flow.train_max_delay = 5
    out = tmp_path_factory.mktemp("ck") / "fixed"
    save_checkpoint(out, build_model(cfg, seed=0), default_transform(cfg), metadata={"step": 0})
    return out
