"""The analytic FLOPs model against PyTorch's FLOP counter, and the paper-size numbers from meta."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from services.trainer.flops import FlopsModel, flops_table, measure_matmul_peak

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "policy"))


def test_linear_flops_match_the_flop_counter(tiny_cfg):
    """FlopCounterMode skips CPU SDPA, so compare with attention left out: within 5 %."""
    from policy_helpers import randomize_zero_init, raw_sample
    from torch.utils.flop_counter import FlopCounterMode

    from services.policy.model import DinoTeacher, build_model, default_transform

    model = build_model(tiny_cfg, seed=0).train()
    randomize_zero_init(model)
    teacher = DinoTeacher.from_config(tiny_cfg.world_model)
    tf = default_transform(tiny_cfg)
    rng = np.random.default_rng(0)
    batch = tf.collate([tf(raw_sample(tiny_cfg, rng), train=False) for _ in range(2)])
    fc = FlopCounterMode(display=False)
    with fc:
        out = model.compute_loss(batch, teacher=teacher)
        out.loss.backward()
    fm = FlopsModel.from_model(model, teacher.vit)
    fm.attention = 0.0
    _, total = fm.batch_flops(batch)
    assert abs(total / fc.get_total_flops() - 1) < 0.05


def test_paper_config_flops_from_the_meta_device():
    t = flops_table("egosteer-2b")
    f = t["flops"]
    assert 300 < t["prompt_tokens"] < 800  # 6 frames of 384x384 head camera -> 432 video tokens + text
    assert 2.0e9 < t["params"]["backbone"] < 2.3e9 and 2.5e8 < t["params"]["action_expert"] < 3.2e8
    # the backbone dominates; the action expert (x4 noise draws) and world model are small
    assert f["vision"] + f["text"] > 0.9 * f["model"]
    assert 4e12 < f["model"] < 2e13
    two = flops_table("egosteer-2b", n_cams=2)["flops"]["model"]
    assert two > 1.5 * f["model"]


def test_matmul_peak_is_positive():
    assert measure_matmul_peak(torch.device("cpu"), seconds=0.2, n=256) > 1e8
