"""Training checkpoints: a servable policy export plus everything needed to resume bit for bit.

Layout (``run_dir/checkpoints``)::

    step_000100/
        policy/            save_checkpoint layout (config, safetensors, tokenizer, norm stats):
                           the policy server and the next stage load it as is; with
                           ``optim.ema_decay`` these are the averaged weights
        policy_raw/        with ``optim.ema_decay`` only: the live (not averaged) weights
        train/             torch.distributed.checkpoint of model + optimizer (sharded writes; loads
                           into another world size, DCP reshards)
        data/rank_00000.json   the consumed state of each data stream of that rank
        trainer.json       step, samples seen, schedule, RNG, counters, the run's config
        COMPLETE
    latest                 name of the newest complete checkpoint

Writes go to ``.step_000100.tmp`` and are renamed after every rank has finished (a killed run
leaves no half checkpoint under a final name). DCP's metadata file is pickled by PyTorch; it is a
private resume artefact of the run, while the exported policy (what is shared) stays pickle-free.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import warnings
from pathlib import Path
from typing import Any

import torch

from services.trainer.parallel import DistInfo, barrier, broadcast_object

log = logging.getLogger("egosteer.trainer")
STEP_RE = re.compile(r"^step_(\d{6,})$")


def step_name(step: int) -> str:
    return f"step_{step:06d}"


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    root = Path(run_dir) / "checkpoints"
    p = root / "latest"
    if p.is_file():
        d = root / p.read_text().strip()
        if (d / "COMPLETE").is_file():
            return d
    done = sorted((d for d in root.glob("step_*") if STEP_RE.match(d.name) and (d / "COMPLETE").is_file()),
                  key=lambda d: int(d.name.split("_")[1]))
    return done[-1] if done else None


class _ExportView:
    """What ``save_checkpoint`` reads from a model: its config and a (gathered) state dict."""

    def __init__(self, config: Any, state: dict[str, torch.Tensor]) -> None:
        self.config = config
        self._state = state

    def state_dict(self) -> dict[str, torch.Tensor]:
        return self._state


def full_model_state(model: torch.nn.Module, info: DistInfo) -> dict[str, torch.Tensor]:
    """Unsharded CPU state dict on rank 0 (collective when sharded; others get an empty dict)."""
    if info.distributed:
        from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

        sd = get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
        return sd if info.is_main else {}
    return {k: v.detach().cpu() for k, v in model.state_dict().items()}


def export_policy(directory: Path, model: torch.nn.Module, transform: Any, info: DistInfo,
                  metadata: dict[str, Any]) -> None:
    from services.policy.model import save_checkpoint

    state = full_model_state(model, info)
    if info.is_main:
        save_checkpoint(directory, _ExportView(model.config, state), transform, metadata=metadata, overwrite=True)


def save_training_checkpoint(run_dir: str | Path, step: int, *, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                             transform: Any, info: DistInfo, data_state: dict[str, Any], trainer_state: dict[str, Any],
                             metadata: dict[str, Any], keep: int, ema: Any = None) -> Path:
    """Write a complete checkpoint (all ranks call this); returns its final directory."""
    import torch.distributed.checkpoint as dcp
    from torch.distributed.checkpoint.state_dict import get_state_dict

    root = Path(run_dir) / "checkpoints"
    final = root / step_name(step)
    tmp = root / f".{step_name(step)}.tmp"
    if info.is_main:
        shutil.rmtree(tmp, ignore_errors=True)
        (tmp / "data").mkdir(parents=True)
    barrier(info)
    msd, osd = get_state_dict(model, optimizer)
    state: dict[str, Any] = {"model": msd, "optim": osd}
    if ema is not None:
        state["ema"] = ema.state_dict()
    with warnings.catch_warnings():  # "assuming the intent is to save in a single process": it is
        warnings.filterwarnings("ignore", message="torch.distributed is disabled")
        dcp.save(state, checkpoint_id=str(tmp / "train"), no_dist=not info.distributed)
    (tmp / "data" / f"rank_{info.rank:05d}.json").write_text(json.dumps(data_state))
    if ema is None:
        export_policy(tmp / "policy", model, transform, info, metadata)
    else:
        export_policy(tmp / "policy_raw", model, transform, info, {**metadata, "weights": "live"})
        with ema.swapped_in(model):
            export_policy(tmp / "policy", model, transform, info,
                          {**metadata, "weights": f"ema (decay {ema.decay}, {ema.updates} updates)"})
    barrier(info)
    if info.is_main:
        (tmp / "trainer.json").write_text(json.dumps(trainer_state, indent=1, default=str))
        (tmp / "COMPLETE").write_text(str(step))
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        lt = root / ".latest.tmp"
        lt.write_text(final.name)
        os.replace(lt, root / "latest")
        _prune(root, keep)
    barrier(info)
    return final


def _prune(root: Path, keep: int) -> None:
    done = sorted((d for d in root.glob("step_*") if STEP_RE.match(d.name)), key=lambda d: int(d.name.split("_")[1]))
    for d in done[:-keep]:
        shutil.rmtree(d, ignore_errors=True)


def load_training_checkpoint(directory: Path, *, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                             info: DistInfo, ema: Any = None) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Restore model, optimizer (and the EMA, when given and saved) in place; returns (trainer state,
    this rank's data state or None). A checkpoint written without an EMA starts it from the restored
    weights."""
    import torch.distributed.checkpoint as dcp
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_state_dict, set_state_dict

    msd, osd = get_state_dict(model, optimizer)
    # A fresh optimizer has state for every trainable parameter; the saved one only for those that
    # ever received a gradient (e.g. the last backbone layer's query projection feeds nothing when
    # the experts read only its keys and values). Those few start from zero state, as they would
    # have; a missing *model* key is an error.
    saved = set(dcp.FileSystemReader(str(directory / "train")).read_metadata().state_dict_metadata)
    missing_model = [k for k in msd if f"model.{k}" not in saved]
    if missing_model:
        raise RuntimeError(f"{directory} lacks model weights {missing_model[:5]} (of {len(missing_model)}): "
                           "not a checkpoint of this model")
    state = osd.get("state", {})
    for fqn in [f for f, st in state.items() if any(f"optim.state.{f}.{k}" not in saved for k in st)]:
        del state[fqn]
    sd: dict[str, Any] = {"model": msd, "optim": osd}
    saved_ema = ema is not None and all(f"ema.{n}" in saved for n in ema.names)
    if saved_ema:
        sd["ema"] = ema.state_dict()  # loaded in place into the shadow tensors
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="torch.distributed is disabled")
        dcp.load(sd, checkpoint_id=str(directory / "train"), no_dist=not info.distributed)
    set_state_dict(model, optimizer, model_state_dict=sd["model"], optim_state_dict=sd["optim"],
                   options=StateDictOptions(strict=False))  # model keys were checked above
    trainer_state = json.loads((directory / "trainer.json").read_text())
    if ema is not None:
        if saved_ema:
            ema.updates = int(trainer_state.get("ema_updates", 0))
        else:
            log.warning("%s has no EMA weights: the average starts from the resumed weights", directory)
            ema.load_state_dict(dict(model.named_parameters()), 0)
    dp = directory / "data" / f"rank_{info.rank:05d}.json"
    data_state = json.loads(dp.read_text()) if dp.is_file() else None
    return trainer_state, data_state


def find_resume(run_dir: str | Path, info: DistInfo) -> Path | None:
    """The checkpoint rank 0 sees as latest, agreed on by every rank."""
    p = latest_checkpoint(run_dir) if info.is_main else None
    p = broadcast_object(str(p) if p is not None else None, info)
    return Path(p) if p else None
