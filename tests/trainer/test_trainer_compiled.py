"""Opt-in compiled paths (slow: they compile on this CPU): torch.compile training, FlexAttention."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.trainer import train
from trainer_helpers import base_config, read_metrics

pytestmark = pytest.mark.slow


def test_compiled_training_matches_eager(shard_sets, tmp_path):
    over = {"optim.steps": 2, "log.peak_flops": 1e11}
    train(base_config(tmp_path / "eager", {"a": shard_sets["a"]}, **over))
    train(base_config(tmp_path / "compiled", {"a": shard_sets["a"]}, **over, **{"parallel.compile": True}))
    e, c = read_metrics(tmp_path / "eager"), read_metrics(tmp_path / "compiled")
    for x, y in zip(e, c):
        assert y["loss"] == pytest.approx(x["loss"], rel=1e-4)
        assert y["grad_norm"] == pytest.approx(x["grad_norm"], rel=1e-3)


def test_flex_attention_matches_sdpa_forward(tiny_cfg):
    """FlexAttention has no CPU backward in this torch (the trainer refuses it on CPU), so the
    joint-attention masks are checked in the forward pass: same loss as SDPA."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "policy"))
    from policy_helpers import randomize_zero_init, raw_sample

    from services.policy.model import DinoTeacher, build_model, default_transform
    from services.trainer.parallel import enable_flex_attention

    model = build_model(tiny_cfg, seed=0).eval()
    randomize_zero_init(model)
    teacher = DinoTeacher.from_config(tiny_cfg.world_model)
    tf = default_transform(tiny_cfg)
    rng = np.random.default_rng(0)
    # different prompt lengths: padding in the key mask matters
    items = [tf(raw_sample(tiny_cfg, rng, instruction=s), train=False)
             for s in ("pick up the cup", "place the cup on the plate with the left hand carefully")]
    batch = tf.collate(items)
    with torch.no_grad():
        ref = model.compute_loss(batch, teacher=teacher, generator=torch.Generator().manual_seed(0))
        assert enable_flex_attention(model) == 4
        got = model.compute_loss(batch, teacher=teacher, generator=torch.Generator().manual_seed(0))
    assert float(got.cfm) == pytest.approx(float(ref.cfm), rel=1e-5)
    assert float(got.wm) == pytest.approx(float(ref.wm), rel=1e-5)
