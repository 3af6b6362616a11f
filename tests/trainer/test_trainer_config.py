"""Configs, recipes, path checks and the learning-rate schedules of the paper's tables."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.trainer.config import ConfigError, TrainConfig, expand_shards, load_config, validate_paths
from services.trainer.schedule import Schedule, module_group, param_groups

RECIPES = Path(__file__).resolve().parents[2] / "services" / "trainer" / "recipes"


def _cfg(**over) -> TrainConfig:
    d = {"data": {"datasets": [{"name": "x", "shards": ["/nonexistent/*.tar"]}]}}
    return load_config(None, recipe=over.pop("recipe", "pretrain"), overrides={**{"data": d["data"]}, **over})


def test_recipes_carry_the_paper_numbers():
    pre = _cfg(recipe="pretrain")
    post = _cfg(recipe="posttrain")
    assert pre.optim.lr == {"backbone": 1e-4, "action_expert": 3e-4, "world_model": 3e-4}
    assert post.optim.lr == {"backbone": 1e-5, "action_expert": 3e-5, "world_model": 3e-5}
    assert (pre.optim.freeze_backbone_steps, pre.optim.warmup_steps, pre.optim.backbone_warmup_steps) == (5000, 2000, 2000)
    assert post.optim.freeze_backbone_steps == 0
    assert pre.model.overrides["flow"]["train_max_delay"] == 0
    assert post.model.overrides["flow"]["train_max_delay"] == 5
    assert pre.data.buffer_size == 16384 and pre.data.keep_prob == 0.2


def test_yaml_file_and_overrides_merge(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("recipe: posttrain\noptim:\n  steps: 7\n  lr: {backbone: 2.0e-5}\ndata:\n  datasets:\n"
                 "    - {name: r, shards: [a.tar], weight: 3}\n")
    c = load_config(p, overrides={"optim.batch_size": 4, "seed": "3"})
    assert c.optim.steps == 7 and c.optim.batch_size == 4 and c.seed == 3
    assert c.optim.lr == {"backbone": 2e-5, "action_expert": 3e-5, "world_model": 3e-5}  # per-group merge
    assert c.data.datasets[0].weight == 3.0
    again = TrainConfig.from_dict(c.to_dict())
    assert again == c


@pytest.mark.parametrize("over, match", [
    ({"optim.stepz": 3}, "unknown key"),
    ({"optim.batch_size": 6, "optim.grad_accum": 4}, "multiple of grad_accum"),
    ({"optim.lr": {"backbon": 1.0}}, "optim.lr"),
    ({"data.keep_prob": 0.0}, "keep_prob"),
    ({"data.streams": 3, "data.num_workers": 2}, "multiple of data.num_workers"),
    ({"optim.steps": "many"}, "cannot read"),
])
def test_bad_values_are_refused_with_a_message(over, match):
    with pytest.raises(ConfigError, match=match):
        _cfg(**over)


def test_dagger_needs_a_checkpoint():
    with pytest.raises(ConfigError, match="init.checkpoint"):
        _cfg(recipe="dagger")


def test_missing_paths_are_refused_before_training(tmp_path, shard_sets):
    c = _cfg()
    with pytest.raises(ConfigError, match="matches no file"):
        validate_paths(c)
    ok = load_config(None, recipe="posttrain", overrides={"data.datasets": [{"name": "a", "shards": shard_sets["a"][:1]}],
                                                          "init.checkpoint": str(tmp_path / "nope")})
    with pytest.raises(ConfigError, match="not a checkpoint directory"):
        validate_paths(ok)
    with pytest.raises(ConfigError, match="does not exist"):
        expand_shards([str(tmp_path / "missing.tar")])
    lst = tmp_path / "list.txt"
    lst.write_text("# shards\n" + "\n".join(shard_sets["a"]) + "\n")
    assert expand_shards([f"@{lst}"]) == shard_sets["a"]
    c2 = load_config(None, overrides={"data.datasets": [{"name": "a", "shards": shard_sets["a"]}], "vlm.path": str(tmp_path)})
    with pytest.raises(ConfigError, match="data.jsonl"):
        validate_paths(c2)


def test_shipped_recipes_parse():
    files = sorted(RECIPES.glob("*.yaml"))
    assert files, "no recipes shipped"
    from services.trainer.loop import resolve_model_config

    for f in files:
        c = load_config(f)
        assert c.recipe in ("pretrain", "posttrain", "dagger")
        if c.init.checkpoint is None:  # the model overrides of a from-scratch recipe give a valid model
            m = resolve_model_config(c, None).validate()
            assert m.inputs.action_dim == 48, f.name


def test_pretrain_schedule_freeze_and_warmups():
    """Backbone frozen 5000 steps, experts warm up over 2000, backbone over 2000 after unfreezing."""
    s = Schedule(_cfg(recipe="pretrain").optim)
    assert s.lr("action_expert", 0) == pytest.approx(3e-4 / 2000)
    assert s.lr("action_expert", 999) == pytest.approx(3e-4 * 1000 / 2000)
    assert s.lr("action_expert", 2000) == pytest.approx(3e-4) and s.lr("world_model", 4000) == pytest.approx(3e-4)
    assert s.backbone_frozen(4999) and not s.backbone_frozen(5000)
    assert s.lr("backbone", 4999) == 0.0
    assert s.lr("backbone", 5000) == pytest.approx(1e-4 / 2000)
    assert s.lr("backbone", 5999) == pytest.approx(1e-4 * 1000 / 2000)
    assert s.lr("backbone", 7000) == pytest.approx(1e-4)


def test_posttrain_schedule_and_cosine_floor():
    c = _cfg(recipe="posttrain", **{"optim.decay": "cosine", "optim.steps": 10000, "optim.min_lr_ratio": 0.1})
    s = Schedule(c.optim)
    assert not s.backbone_frozen(0)
    assert s.lr("backbone", 1999) == pytest.approx(1e-5)
    assert s.lr("backbone", 10000) == pytest.approx(1e-6)
    assert 1e-6 < s.lr("action_expert", 6000) < 3e-5


def test_param_groups_split_modules(tiny_cfg):
    from services.policy.model import build_model

    m = build_model(tiny_cfg, device="meta")
    assert module_group("backbone.qwen.language_model.layers.0.mlp.up_proj.weight") == "backbone"
    assert module_group("backbone.proprio_encoder.fc1.weight") == "action_expert"  # new adapter, never frozen
    assert module_group("world_model.queries") == "world_model"
    groups = param_groups(m, 0.1)
    names = {g["name"] for g in groups}
    assert {"backbone", "backbone/no_decay", "action_expert", "world_model"} <= names
    total = sum(p.numel() for g in groups for p in g["params"])
    assert total == sum(p.numel() for p in m.parameters())
    assert all(g["weight_decay"] == 0.0 for g in groups if g["name"].endswith("no_decay"))
