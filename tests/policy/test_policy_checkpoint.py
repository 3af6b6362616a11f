"""Checkpoint directories: identical outputs after a round trip, clear errors, local weights only."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from services.policy.model import CheckpointError, DinoTeacher, build_model, load_checkpoint, save_checkpoint
from services.policy.model.backbone import load_qwen_weights


@pytest.fixture()
def saved(tmp_path, tiny_model, transform):
    return save_checkpoint(tmp_path / "ckpt", tiny_model, transform, metadata={"step": 12})


def _chunk(model, batch):
    noise = torch.randn(batch["input_ids"].shape[0], 32, 48, generator=torch.Generator().manual_seed(3))
    prefix = batch["actions"][:, :4]
    return model.sample_actions(batch, prefix=prefix, delay=4, noise=noise, num_steps=5).actions


def test_round_trip_gives_identical_outputs(saved, tiny_model, batch_two_cams):
    assert sorted(p.name for p in saved.iterdir()) == [
        "config.json", "metadata.json", "model.safetensors", "norm_stats.json", "tokenizer.json",
    ]
    ck = load_checkpoint(saved)
    assert ck.metadata == {"step": 12} and ck.model.world_model is None and not ck.model.training
    assert torch.equal(_chunk(ck.model, batch_two_cams), _chunk(tiny_model, batch_two_cams))
    assert ck.transform.tokenizer.to_str() is not None
    # resuming training: the world model comes back too and the full loss is identical
    full = load_checkpoint(saved, with_world_model=True)
    target = torch.randn(2, 2, 64, 32)
    b = dict(batch_two_cams, wm_target=target)
    g = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    with torch.no_grad():
        assert torch.equal(full.model.compute_loss(b, generator=g()).loss, tiny_model.compute_loss(b, generator=g()).loss)


def test_deployment_checkpoint_without_world_model(tmp_path, tiny_model, transform, batch_one_cam):
    d = save_checkpoint(tmp_path / "deploy", tiny_model, transform, include_world_model=False)
    ck = load_checkpoint(d)
    assert torch.equal(_chunk(ck.model, batch_one_cam), _chunk(tiny_model, batch_one_cam))
    with pytest.raises(CheckpointError, match="missing"):
        load_checkpoint(d, with_world_model=True)


def test_save_refuses_to_clobber_and_is_atomic(saved, tiny_model, transform):
    with pytest.raises(FileExistsError):
        save_checkpoint(saved, tiny_model, transform)
    save_checkpoint(saved, tiny_model, transform, overwrite=True)
    assert not [p for p in saved.parent.iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize("name", ["config.json", "model.safetensors", "tokenizer.json", "norm_stats.json"])
def test_missing_file_is_named(saved, name):
    (saved / name).unlink()
    with pytest.raises(CheckpointError, match=re.escape(name)):
        load_checkpoint(saved)


def test_mismatched_or_corrupt_files(saved, tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nowhere")

    raw = json.loads((saved / "config.json").read_text())
    raw["config"]["action_expert"]["intermediate_size"] = 96
    (saved / "config.json").write_text(json.dumps(raw))
    with pytest.raises(CheckpointError, match="shape mismatch"):
        load_checkpoint(saved)

    raw["config"]["action_expert"]["num_layers"] = 1
    raw["config"]["action_expert"]["intermediate_size"] = 128
    (saved / "config.json").write_text(json.dumps(raw))
    with pytest.raises(CheckpointError, match="unexpected"):
        load_checkpoint(saved)

    raw["config"]["action_expert"]["bogus"] = 1
    (saved / "config.json").write_text(json.dumps(raw))
    with pytest.raises(CheckpointError, match="bogus"):
        load_checkpoint(saved)

    raw["format_version"] = 99
    (saved / "config.json").write_text(json.dumps(raw))
    with pytest.raises(CheckpointError, match="format_version"):
        load_checkpoint(saved)


def test_corrupt_weights_and_stats(saved):
    (saved / "norm_stats.json").write_text(json.dumps({"state_q01": [0.0] * 3}))
    with pytest.raises(CheckpointError, match="norm stats"):
        load_checkpoint(saved)


def test_corrupt_safetensors(saved):
    (saved / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(saved)


def test_no_pickle_loading_in_the_policy_code():
    root = Path(__file__).resolve().parents[2] / "services" / "policy"
    for f in root.rglob("*.py"):
        text = f.read_text()
        assert "torch.load(" not in text and "import pickle" not in text, f


def test_qwen_weights_load_from_a_local_dir(tmp_path, rtc_cfg, batch_two_cams):
    """A released-style Qwen3-VL directory (``model.``-prefixed names, config.json) loads by name."""
    src = build_model(rtc_cfg, seed=1)
    state = {f"model.{k}": v.contiguous() for k, v in src.backbone.qwen.state_dict().items()}
    state["lm_head.weight"] = torch.zeros(3, 3)
    d = tmp_path / "qwen"
    d.mkdir()
    save_file(state, str(d / "model.safetensors"))
    (d / "config.json").write_text(json.dumps({"text_config": {"hidden_size": rtc_cfg.backbone.hidden_size}}))

    dst = build_model(rtc_cfg, seed=2, backbone_weights=str(d))
    # the proprio encoder is ours, not Qwen's: share it so the caches are comparable
    dst.backbone.proprio_encoder.load_state_dict(src.backbone.proprio_encoder.state_dict())
    dst.backbone.proprio_mask_token.data.copy_(src.backbone.proprio_mask_token.data)
    a, b = src.eval().encode(batch_two_cams), dst.eval().encode(batch_two_cams)
    for ka, kb in zip(a.keys, b.keys):
        assert torch.equal(ka, kb)

    meta = build_model(rtc_cfg, device="meta")
    ignored = load_qwen_weights(meta.backbone, d)
    assert ignored == ["lm_head.weight"]
    assert meta.backbone.qwen.language_model.embed_tokens.weight.device.type == "cpu"

    with pytest.raises(FileNotFoundError, match="local"):
        build_model(rtc_cfg, backbone_weights=str(tmp_path / "absent"))
    (d / "config.json").write_text(json.dumps({"text_config": {"hidden_size": 999}}))
    with pytest.raises(ValueError, match="hidden_size"):
        build_model(rtc_cfg, backbone_weights=str(d))


def test_dino_teacher_from_a_local_dir(tmp_path, tiny_cfg):
    t = DinoTeacher.from_config(tiny_cfg.world_model)
    d = tmp_path / "dino"
    d.mkdir()
    # released DINOv3 files name blocks ``layer.N`` (transformers 5 nests them under ``model.``)
    released = {k.removeprefix("model."): v.contiguous() for k, v in t.vit.state_dict().items()}
    save_file(released, str(d / "model.safetensors"))
    (d / "config.json").write_text(json.dumps(t.vit.config.to_dict()))
    t2 = DinoTeacher.from_local_dir(d, tiny_cfg.world_model)
    x = torch.randn(2, 3, 64, 64)
    feats = t(x)
    assert feats.shape == (2, 64, 32)  # 8x8 patches, CLS and 4 registers dropped
    assert torch.equal(feats, t2(x))
    assert not any(p.requires_grad for p in t2.parameters())
    with pytest.raises(FileNotFoundError):
        DinoTeacher.from_local_dir(tmp_path / "none")


def test_bfloat16_load_keeps_the_prefix_exact(saved, tiny_model, batch_two_cams):
    """The serving path on a GPU loads in bf16; the committed prefix must survive it bit-exactly."""
    ck = load_checkpoint(saved, dtype=torch.bfloat16)
    assert ck.model.action_expert.action_in.weight.dtype == torch.bfloat16
    out = _chunk(ck.model, batch_two_cams)
    assert out.dtype == torch.float32
    assert torch.equal(out[:, :4], batch_two_cams["actions"][:, :4])
    assert (out - _chunk(tiny_model, batch_two_cams)).abs().max() < 0.05


def test_cli_init_and_info(tmp_path):
    from typer.testing import CliRunner

    from services.policy.cli import app

    runner = CliRunner()
    r = runner.invoke(app, ["init", "--out", str(tmp_path / "c"), "--max-delay", "3"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["info", str(tmp_path / "c")])
    assert r.exit_code == 0 and json.loads(r.output)["max_delay"] == 3
    assert load_checkpoint(tmp_path / "c").model.config.flow.train_max_delay == 3
    r = runner.invoke(app, ["info", str(tmp_path / "missing")])
    assert r.exit_code == 2
