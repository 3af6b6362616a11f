"""Parameter groups, learning-rate schedules and the backbone freeze (paper table tab:training-config).

Three modules, three learning rates: the Qwen3-VL backbone (``backbone.qwen``), the action expert,
the world model. The proprio encoder and its mask token live in the backbone module but are new,
randomly initialised input adapters: they train with the action expert's rate and are never frozen
(a frozen random proprio MLP would feed the experts fixed random features for 5000 steps).

Pre-training freezes the backbone for the first ``freeze_backbone_steps``: its parameters get
``requires_grad=False`` (no weight gradients, no optimizer state) and a zero learning rate; the
experts warm up linearly over ``warmup_steps``. When the backbone is unfrozen it warms up over
``backbone_warmup_steps`` from zero. Norms, biases and embeddings get no weight decay.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from services.trainer.config import GROUPS, OptimConfig

#: parts new to the pretrained backbone: they learn at the expert's rate from the first step
NEW_BACKBONE_PARTS = ("backbone.proprio_encoder.", "backbone.proprio_mask_token", "point_depth.",
                      "point_offset.", "point_depth_slope.", "reach_prior.", "locator.")


def module_group(name: str) -> str:
    """Which learning-rate group a parameter (by its full name) belongs to."""
    if name.startswith(NEW_BACKBONE_PARTS) or name.startswith("action_expert."):
        return "action_expert"
    if name.startswith("world_model."):
        return "world_model"
    if name.startswith("backbone."):
        return "backbone"
    raise KeyError(f"parameter {name} belongs to no group")


def _no_decay(name: str, p: torch.Tensor) -> bool:
    return p.ndim < 2 or "embed" in name or "norm" in name or name.endswith("queries")


def param_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """Optimizer groups ``<module>`` and ``<module>/no_decay``, each tagged with its module."""
    buckets: dict[tuple[str, bool], list[nn.Parameter]] = {}
    for name, p in model.named_parameters():
        key = (module_group(name), _no_decay(name, p))
        buckets.setdefault(key, []).append(p)
    groups = []
    for g in GROUPS:
        for nd in (False, True):
            ps = buckets.get((g, nd), [])
            if ps:
                groups.append({"params": ps, "module": g, "name": g + ("/no_decay" if nd else ""),
                               "weight_decay": 0.0 if nd else weight_decay, "lr": 0.0})
    return groups


def backbone_params(model: nn.Module) -> list[nn.Parameter]:
    return [p for n, p in model.named_parameters() if module_group(n) == "backbone"]


@dataclass
class Schedule:
    """Learning rate of each module at each step (warm-up, optional cosine decay, backbone freeze)."""

    cfg: OptimConfig

    def backbone_frozen(self, step: int) -> bool:
        return step < self.cfg.freeze_backbone_steps

    def _decay(self, step: int, start: int) -> float:
        c = self.cfg
        if c.decay == "constant" or step <= start:
            return 1.0
        span = max(c.steps - start, 1)
        prog = min((step - start) / span, 1.0)
        return c.min_lr_ratio + (1 - c.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * prog))

    def lr(self, module: str, step: int) -> float:
        c = self.cfg
        peak = c.lr[module]
        if module == "backbone":
            if self.backbone_frozen(step):
                return 0.0
            start = c.freeze_backbone_steps
            warm = c.backbone_warmup_steps if c.freeze_backbone_steps > 0 else c.warmup_steps
        else:
            start, warm = 0, c.warmup_steps
        k = step - start
        if warm > 0 and k < warm:
            return peak * (k + 1) / warm
        return peak * self._decay(step, start + warm)

    def apply(self, optimizer: torch.optim.Optimizer, step: int) -> dict[str, float]:
        out = {}
        for g in optimizer.param_groups:
            g["lr"] = self.lr(g["module"], step)
            out[g["module"]] = g["lr"]
        return out


class BackboneFreeze:
    """Toggles ``requires_grad`` of the backbone parameters when the schedule crosses the boundary.

    Works on plain modules and on FSDP2-sharded ones (the sharded parameters are the module's
    parameters; FSDP2 reduce-scatters only parameters that received a gradient).
    """

    def __init__(self, model: nn.Module) -> None:
        self.params = backbone_params(model)
        self.frozen: bool | None = None

    def apply(self, frozen: bool) -> bool:
        """Returns True when the state changed."""
        if frozen == self.frozen:
            return False
        for p in self.params:
            p.requires_grad_(not frozen)
            if frozen:
                p.grad = None
        self.frozen = frozen
        return True
