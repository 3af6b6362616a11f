"""Checkpoint directories: everything a policy server needs to reproduce the trainer's model.

Layout (all plain files, no pickle anywhere; safetensors only)::

    config.json         EgoSteerConfig.to_dict() plus a format version
    model.safetensors   weights (the world model's may be left out of deployment checkpoints)
    tokenizer.json      the tokenizer the prompts were built with
    norm_stats.json     1st/99th percentiles of state and relative action
    metadata.json       free-form: step, data mixture, ... (optional)

Writes go to a temporary sibling directory renamed into place, so a crash never leaves a
half-written checkpoint under the final name. Loading checks every file and every tensor and says
precisely what is missing or mismatched.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from services.policy.model.config import EgoSteerConfig
from services.policy.model.policy import EgoSteerPolicy
from services.policy.model.preprocess import EgoSteerTransform

FORMAT_VERSION = 1
REQUIRED_FILES = ("config.json", "model.safetensors", "tokenizer.json", "norm_stats.json")
WORLD_MODEL_PREFIX = "world_model."


class CheckpointError(RuntimeError):
    """A checkpoint directory that is missing files or does not match its config."""


@dataclass
class LoadedCheckpoint:
    model: EgoSteerPolicy
    transform: EgoSteerTransform
    config: EgoSteerConfig
    metadata: dict[str, Any] = field(default_factory=dict)


def save_checkpoint(
    directory: str | Path,
    model: EgoSteerPolicy,
    transform: EgoSteerTransform,
    *,
    metadata: dict[str, Any] | None = None,
    include_world_model: bool = True,
    overwrite: bool = False,
) -> Path:
    """Write a checkpoint directory atomically; ``include_world_model=False`` for deployment."""
    final = Path(directory)
    if final.exists() and not overwrite:
        raise FileExistsError(f"{final} exists (pass overwrite=True)")
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))
    try:
        state = {
            k: v.detach().contiguous().cpu()
            for k, v in model.state_dict().items()
            if include_world_model or not k.startswith(WORLD_MODEL_PREFIX)
        }
        save_file(state, str(tmp / "model.safetensors"), metadata={"format_version": str(FORMAT_VERSION)})
        cfg = model.config.to_dict()
        (tmp / "config.json").write_text(json.dumps({"format_version": FORMAT_VERSION, "config": cfg}, indent=1))
        transform.save(tmp)
        (tmp / "metadata.json").write_text(json.dumps(metadata or {}, indent=1, default=str))
        if final.exists():
            old = final.with_name(f".{final.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def read_config(directory: str | Path) -> EgoSteerConfig:
    d = Path(directory)
    p = d / "config.json"
    if not p.is_file():
        raise CheckpointError(f"{d}: missing config.json")
    try:
        raw = json.loads(p.read_text())
        if raw.get("format_version") != FORMAT_VERSION:
            raise CheckpointError(f"{p}: format_version {raw.get('format_version')} != {FORMAT_VERSION}")
        return EgoSteerConfig.from_dict(raw["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{p}: invalid config: {e}") from e


def load_checkpoint(
    directory: str | Path,
    *,
    device: str | torch.device = "cpu",
    dtype: torch.dtype | None = None,
    with_world_model: bool = False,
) -> LoadedCheckpoint:
    """Load a checkpoint directory into a model in eval mode.

    ``with_world_model=False`` (serving) builds no world model and ignores its weights; ``True``
    (resuming training) requires them.
    """
    d = Path(directory)
    if not d.is_dir():
        raise CheckpointError(f"checkpoint directory {d} does not exist")
    missing = [f for f in REQUIRED_FILES if not (d / f).is_file()]
    if missing:
        raise CheckpointError(f"{d}: missing {', '.join(missing)}")
    config = read_config(d)
    if not with_world_model:
        config.world_model.enabled = False
    try:
        transform = EgoSteerTransform.load(d, config)
    except (ValueError, OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{d}: tokenizer or norm stats do not fit the config: {e}") from e

    with torch.device("meta"):
        model = EgoSteerPolicy(config)
    expected = model.state_dict()
    state: dict[str, torch.Tensor] = {}
    try:
        with safe_open(str(d / "model.safetensors"), framework="pt", device=str(torch.device(device))) as fh:
            for k in fh.keys():
                if k.startswith(WORLD_MODEL_PREFIX) and not with_world_model:
                    continue
                state[k] = fh.get_tensor(k)
    except Exception as e:  # safetensors raises its own error types for corrupt files
        raise CheckpointError(f"{d}/model.safetensors unreadable: {e}") from e
    lacking = sorted(set(expected) - set(state))
    extra = sorted(set(state) - set(expected))
    if lacking or extra:
        raise CheckpointError(
            f"{d}: weights do not match the config ({len(lacking)} missing, e.g. {lacking[:3]}; "
            f"{len(extra)} unexpected, e.g. {extra[:3]})"
        )
    bad = [
        f"{k}: {tuple(state[k].shape)} vs {tuple(t.shape)}"
        for k, t in expected.items()
        if tuple(state[k].shape) != tuple(t.shape)
    ]
    if bad:
        raise CheckpointError(f"{d}: shape mismatch: {'; '.join(bad[:5])}")
    model.load_state_dict(state, strict=True, assign=True)
    # Non-persistent buffers (rotary inverse frequencies) are not in the file: rebuild them.
    _materialise_buffers(model, torch.device(device))
    if dtype is not None:
        model = model.to(dtype)
    meta = {}
    if (d / "metadata.json").is_file():
        meta = json.loads((d / "metadata.json").read_text())
    return LoadedCheckpoint(model=model.eval(), transform=transform, config=config, metadata=meta)


def _materialise_buffers(model: EgoSteerPolicy, device: torch.device) -> None:
    """Recreate the meta-device non-persistent buffers (RoPE frequencies) on ``device``."""
    from transformers.models.qwen3_vl.modeling_qwen3_vl import (
        Qwen3VLTextRotaryEmbedding,
        Qwen3VLVisionRotaryEmbedding,
    )

    for mod in model.modules():
        if isinstance(mod, (Qwen3VLTextRotaryEmbedding, Qwen3VLVisionRotaryEmbedding)):
            with torch.device(device):
                fresh = type(mod)(mod.config)
            mod.inv_freq = fresh.inv_freq
            mod.original_inv_freq = fresh.original_inv_freq
    left = [n for n, b in model.named_buffers() if b.device.type == "meta"]
    if left:
        raise CheckpointError(f"buffers left on the meta device: {left[:3]}")
