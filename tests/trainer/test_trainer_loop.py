"""The training loop in process: joint loss, checkpoints the server can load, freeze, recipes, bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from services.trainer import ConfigError, recipe_config, train
from trainer_helpers import base_config, corrupt_copy, read_metrics, write_intervention_shard, write_shard_with_nan_actions


@pytest.fixture(scope="module")
def run(shard_sets, vlm_dir, tmp_path_factory):
    """Three steps with VLM co-training, bad shards in the list, checkpoints at 2 and 3."""
    d = tmp_path_factory.mktemp("run")
    bad = [corrupt_copy(shard_sets["a"][0], str(d / "corrupt.tar")), write_shard_with_nan_actions(str(d / "nan.tar"))]
    cfg = base_config(d / "run", {"a": shard_sets["a"] + bad, "b": shard_sets["b"]},
                      **{"optim.steps": 3, "checkpoint.every": 2, "vlm.path": str(vlm_dir), "vlm.batch_size": 2,
                         "log.peak_flops": 1e11})
    cfg["data"]["datasets"][1]["weight"] = 5.0
    return train(cfg), cfg


def test_joint_loss_and_metrics(run):
    result, cfg = run
    recs = read_metrics(result.run_dir)
    assert [r["step"] for r in recs] == [1, 2, 3]
    r = recs[-1]
    for k in ("loss", "loss/cfm", "loss/wm", "loss/vlm", "lr/backbone", "lr/action_expert", "lr/world_model",
              "samples_per_s", "tokens_per_s", "mfu", "data_wait_s", "grad_norm"):
        assert k in r and r[k] == r[k], k
    assert r["loss"] == pytest.approx(r["loss/cfm"] + r["loss/wm"] + 0.05 * r["loss/vlm"], rel=1e-5)
    assert r["loss/vlm"] > 0 and r["mfu"] > 0 and r["samples_per_s"] > 0
    assert r["data/skipped/corrupt_shard"] == 1


def test_checkpoints_load_in_the_policy_package(run):
    from services.policy.model import load_checkpoint
    from services.trainer.checkpoint import latest_checkpoint

    result, _ = run
    ck = Path(result.run_dir) / "checkpoints"
    assert sorted(p.name for p in ck.glob("step_*")) == ["step_000002", "step_000003"]
    assert latest_checkpoint(result.run_dir).name == "step_000003"
    assert result.checkpoint == ck / "step_000003" / "policy"
    for part in ("train", "data/rank_00000.json", "trainer.json", "COMPLETE"):
        assert (ck / "step_000003" / part).exists(), part
    served = load_checkpoint(result.checkpoint)  # what the policy server does
    assert served.config.flow.train_max_delay == 5  # post-training recipe: d ~ U{0..5}
    full = load_checkpoint(result.checkpoint, with_world_model=True)
    assert full.model.world_model is not None
    meta = json.loads((result.checkpoint / "metadata.json").read_text())
    assert meta["step"] == 3 and {d["dataset"] for d in meta["datasets"]} == {"a", "b"}
    assert (Path(result.run_dir) / "norm_stats.json").is_file()


def test_completed_run_resumes_to_the_same_checkpoint(run):
    result, cfg = run
    again = train(cfg)
    assert again.step == 3 and again.checkpoint == result.checkpoint


def test_backbone_frozen_then_unfrozen(shard_sets, tmp_path):
    """Pre-training freeze: the Qwen weights stay put while the experts (and proprio MLP) learn."""
    from services.policy.model import build_model, get_config, load_checkpoint

    cfg = base_config(tmp_path / "pre", {"a": shard_sets["a"]},
                      **{"recipe": "pretrain", "optim.steps": 2, "optim.freeze_backbone_steps": 2,
                         "checkpoint.every": 1, "checkpoint.keep": 5, "log.peak_flops": 1e11})
    train(cfg)
    cfg["optim"]["steps"] = 3
    train(cfg)  # resumes at 2, unfreezes at step index 2
    init = build_model(get_config("egosteer-tiny"), seed=0).state_dict()
    ck = tmp_path / "pre" / "checkpoints"
    s2 = load_checkpoint(ck / "step_000002" / "policy", with_world_model=True).model.state_dict()
    s3 = load_checkpoint(ck / "step_000003" / "policy", with_world_model=True).model.state_dict()
    qwen = [k for k in init if k.startswith("backbone.qwen.language_model.layers.0.")]
    assert all(torch.equal(init[k], s2[k]) for k in qwen)
    assert not torch.equal(init["backbone.proprio_encoder.fc1.weight"], s2["backbone.proprio_encoder.fc1.weight"])
    assert not torch.equal(init["action_expert.action_out.weight"], s2["action_expert.action_out.weight"])
    assert any(not torch.equal(s2[k], s3[k]) for k in qwen)
    recs = read_metrics(tmp_path / "pre")
    assert [r["backbone_frozen"] for r in recs] == [True, True, False]
    assert recs[-1]["lr/backbone"] > 0 and recs[0]["lr/backbone"] == 0


def test_dagger_recipe_refines_a_checkpoint(run, shard_sets, tmp_path):
    from services.trainer.normstats import load_norm_stats

    result, _ = run
    iv = write_intervention_shard(str(tmp_path / "dagger.tar"))
    cfg = recipe_config("dagger", datasets={"robot": shard_sets["b"], "dagger": [iv]}, run_dir=str(tmp_path / "dg"),
                        checkpoint=str(result.checkpoint), steps=1, batch_size=2, weights={"dagger": 5.0},
                        segments={"dagger": "intervention"},
                        overrides={"data.buffer_size": 4, "data.window": 2, "data.streams": 1, "data.num_workers": 0,
                                   "parallel.precision": "fp32", "log.peak_flops": 1e11, "log.progress": False})
    out = train(cfg)
    a = load_norm_stats(result.checkpoint / "norm_stats.json")
    b = load_norm_stats(out.checkpoint / "norm_stats.json")
    assert (a.action_q99 == b.action_q99).all()  # DAgger keeps the post-trained model's normalisation
    meta = json.loads((out.checkpoint / "metadata.json").read_text())
    assert meta["recipe"] == "dagger" and {d["dataset"]: d["frames"] for d in meta["datasets"]}["dagger"] == 15


def test_missing_paths_refused_before_training(tmp_path, shard_sets):
    cfg = base_config(tmp_path / "r", {"a": shard_sets["a"] + [str(tmp_path / "gone.tar")]})
    with pytest.raises(ConfigError, match="gone.tar does not exist"):
        train(cfg)
    assert not (tmp_path / "r" / "checkpoints").exists()
    cfg = base_config(tmp_path / "r", {"a": shard_sets["a"]}, **{"init.checkpoint": str(tmp_path / "none")})
    with pytest.raises(ConfigError, match="not a checkpoint directory"):
        train(cfg)


def test_non_finite_step_is_skipped_not_fatal(shard_sets, tmp_path):
    """A batch whose loss is NaN costs one skipped update, never the run or the weights."""
    from services.trainer.loop import Trainer, as_config

    cfg = as_config(base_config(tmp_path / "nf", {"a": shard_sets["a"]}, **{"optim.steps": 3, "log.peak_flops": 1e11}))
    t = Trainer(cfg)
    try:
        orig = t.model.compute_loss
        calls = {"n": 0}

        def poisoned(batch, **kw):
            out = orig(batch, **kw)
            calls["n"] += 1
            if calls["n"] == 2:
                out.loss = out.loss * float("nan")
            return out

        t.model.compute_loss = poisoned
        out = t.run()
    finally:
        t.close()
    recs = read_metrics(tmp_path / "nf")
    assert out.step == 3 and recs[-1]["nonfinite_steps"] == 1
    from services.policy.model import load_checkpoint

    sd = load_checkpoint(out.checkpoint, with_world_model=True).model.state_dict()
    assert all(torch.isfinite(v).all() for v in sd.values())


def test_pointer_loss_joins_the_joint_loss_and_its_head_is_saved(run, shard_sets, vlm_dir, tmp_path):
    from services.policy.model import load_checkpoint

    over = {"optim.steps": 2, "vlm.path": str(vlm_dir), "vlm.batch_size": 4, "vlm.point_loss_weight": 0.5,
            "model.overrides": {"backbone": {"point_head_dim": 16}}}
    result = train(base_config(tmp_path / "pt", {"a": shard_sets["a"]}, **over))
    r = read_metrics(result.run_dir)[-1]
    assert r["loss/point"] > 0
    assert r["loss"] == pytest.approx(r["loss/cfm"] + r["loss/wm"] + 0.05 * r["loss/vlm"] + 0.5 * r["loss/point"], rel=1e-5)
    served = load_checkpoint(result.checkpoint)
    assert served.config.backbone.point_head_dim == 16 and served.model.backbone.point_head is not None
    # a policy without the head can start a run that adds one (the head starts fresh)
    assert load_checkpoint(run[0].checkpoint).model.backbone.point_head is None
    again = train(base_config(tmp_path / "pt2", {"a": shard_sets["a"]}, **{**over, "init.checkpoint": str(run[0].checkpoint)}))
    assert read_metrics(again.run_dir)[-1]["loss/point"] > 0
    with pytest.raises(ConfigError, match="needs a pointer head"):
        train(base_config(tmp_path / "pt3", {"a": shard_sets["a"]}, **{**over, "model.overrides": {}}))


def test_a_run_adds_the_act_point_and_the_reach_to_a_policy_without_them(run, shard_sets, tmp_path):
    """The pointer head, the depth head, the reach embedding, gains, prior and locator start fresh from an older
    checkpoint; the depth head learns at the expert's rate (a part new to the backbone)."""
    from services.policy.model import load_checkpoint
    from services.trainer.schedule import module_group

    over = {"optim.steps": 2, "init.checkpoint": str(run[0].checkpoint),
            "model.overrides": {"backbone": {"point_head_dim": 16},
                                "act_point": {"enabled": True, "reach": True, "reach_direction": True,
                                              "reach_fraction": True, "reach_prior": True, "locator": True}}}
    result = train(base_config(tmp_path / "reach", {"a": shard_sets["a"]}, **over))
    served = load_checkpoint(result.checkpoint)
    assert served.config.act_point.reach_direction and served.config.act_point.reach_fraction
    assert served.model.point_depth is not None and served.model.action_expert.reach_gain is not None
    assert served.model.action_expert.reach_fraction is not None
    assert module_group("point_depth.weight") == "action_expert"
    assert served.model.reach_prior is not None and module_group("reach_prior.out.weight") == "action_expert"
    assert "loss/reach_prior" in read_metrics(result.run_dir)[-1]
    assert served.model.locator is not None and module_group("locator.head.weight") == "action_expert"
    assert served.transform.config.act_point.locator, "the served transform writes the locator's head frame"
    assert math.isfinite(read_metrics(result.run_dir)[-1]["loss"])
