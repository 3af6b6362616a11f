"""The weight EMA a run exports as its policy: the average it claims, kept across a resume."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn

from services.trainer import ConfigError, train
from services.trainer.ema import WeightEMA, effective_decay
from trainer_helpers import base_config


def test_update_is_the_warmed_up_running_average_and_swap_restores_the_live_weights():
    torch.manual_seed(0)
    m = nn.Linear(3, 2)
    ema = WeightEMA(m, decay=0.9)
    expect = {n: p.detach().clone() for n, p in m.named_parameters()}
    for u in range(4):
        with torch.no_grad():
            for p in m.parameters():
                p.add_(torch.randn_like(p))
        ema.update(m)
        d = effective_decay(0.9, u)
        for n, p in m.named_parameters():
            expect[n] = d * expect[n] + (1 - d) * p.detach()
    assert [effective_decay(0.9, u) for u in (0, 1, 100)] == [0.1, 2 / 11, 0.9]
    live = {n: p.detach().clone() for n, p in m.named_parameters()}
    with ema.swapped_in(m):
        for n, p in m.named_parameters():
            torch.testing.assert_close(p.detach(), expect[n])
    for n, p in m.named_parameters():
        assert torch.equal(p.detach(), live[n])
    with pytest.raises(ValueError):
        WeightEMA(m, decay=1.0)


def test_bad_decay_is_refused_by_the_config(tmp_path, shard_sets):
    cfg = base_config(tmp_path / "r", {"a": shard_sets["a"]}, **{"optim.ema_decay": 1.5})
    with pytest.raises(ConfigError, match="ema_decay"):
        train(cfg)


def _policy_state(d):
    from services.policy.model import load_checkpoint

    return load_checkpoint(d, with_world_model=True).model.state_dict()


def test_exported_policy_is_the_average_of_the_runs_weights_and_survives_a_resume(tmp_path, shard_sets):
    from services.policy.model import build_model, get_config

    over = {"optim.steps": 3, "optim.ema_decay": 0.5, "checkpoint.every": 1, "checkpoint.keep": 5,
            "log.peak_flops": 1e11}
    train(base_config(tmp_path / "a", {"a": shard_sets["a"]}, **over))
    ck = tmp_path / "a" / "checkpoints"
    s = {k: v.clone() for k, v in build_model(get_config("egosteer-tiny"), seed=0).state_dict().items()}
    names = set(dict(build_model(get_config("egosteer-tiny"), seed=0).named_parameters()))
    for u, step in enumerate((1, 2, 3)):
        raw = _policy_state(ck / f"step_{step:06d}" / "policy_raw")
        d = effective_decay(0.5, u)
        for k in names:
            s[k] = d * s[k] + (1 - d) * raw[k]
    got = _policy_state(ck / "step_000003" / "policy")
    moved = 0
    for k in names:
        torch.testing.assert_close(got[k], s[k], rtol=0, atol=1e-6)
        moved += not torch.equal(got[k], raw[k])
    assert moved > len(names) // 2  # the average is not the live weights
    meta = json.loads((ck / "step_000003" / "policy" / "metadata.json").read_text())
    assert "ema" in json.dumps(meta) and (ck / "step_000003" / "trainer.json").is_file()
    assert json.loads((ck / "step_000003" / "trainer.json").read_text())["ema_updates"] == 3

    # two steps, then resumed to three: the same average as the run straight through
    cfg = base_config(tmp_path / "b", {"a": shard_sets["a"]}, **{**over, "optim.steps": 2})
    train(cfg)
    cfg["optim"]["steps"] = 3
    train(cfg)
    resumed = _policy_state(tmp_path / "b" / "checkpoints" / "step_000003" / "policy")
    assert all(torch.equal(resumed[k], got[k]) for k in names)
