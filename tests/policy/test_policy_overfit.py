"""The tiny model overfits one batch: the flow-matching loss falls by at least 10x.

The loss is measured in eval mode (no proprio dropout) and averaged over the same 8 noise/timestep
draws before and after training, so the ratio is not at the mercy of one noisy draw. Training uses
fresh noise every step (the model has to learn the flow, not one noise sample). ~15 s on one core.
"""

from __future__ import annotations

import numpy as np
import torch

from policy_helpers import raw_sample
from services.policy.model import EgoSteerTransform, build_model, compute_norm_stats, get_config
from services.policy.model.tokenizer import train_tiny_tokenizer
from shared.layout import to_relative


def test_tiny_model_overfits_one_batch():
    cfg = get_config("egosteer-tiny")
    cfg.world_model.enabled = False
    model = build_model(cfg, seed=0)
    rng = np.random.default_rng(0)
    raws = [raw_sample(cfg, rng, cameras=("head",)) for _ in range(2)]
    stats = compute_norm_stats(
        [r["state_history"] for r in raws], [to_relative(r["state_history"][-1], r["actions"]) for r in raws]
    )
    tf = EgoSteerTransform(cfg, train_tiny_tokenizer(), stats)
    batch = tf.collate([tf(r) for r in raws])

    def eval_loss() -> float:
        model.eval()
        with torch.no_grad():
            return float(np.mean([
                model.compute_loss(batch, generator=torch.Generator().manual_seed(s)).cfm.item() for s in range(8)
            ]))

    steps = 250
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=3e-3, total_steps=steps, pct_start=0.1)
    before = eval_loss()
    g = torch.Generator().manual_seed(1)
    model.train()
    for _ in range(steps):
        out = model.compute_loss(batch, generator=g)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        sched.step()
    after = eval_loss()
    assert before / after > 10, (before, after)
