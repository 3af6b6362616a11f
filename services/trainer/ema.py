"""An exponential moving average of the weights, the policy a run exports and serves.

Flow-matching and diffusion policies are sampled in closed loop, where a checkpoint's last few
hundred updates decide much of its behaviour: two checkpoints of one run, 500 steps apart, can differ
by a third of their trials (benchmarks/README.md, session 20). Averaging the weights over the last
~1/(1 - decay) updates (openpi's ``ema_decay``, LeRobot's diffusion policy) is the usual remedy, at
the cost of one extra copy of the floating-point parameters. On the tiny simulation policy it did not
help (21/120 averaged against 25/120 live, session 21), so it is off by default.

The shadow copy has the parameters' own layout (DTensor shards under FSDP), so the update is a local
``lerp`` on every rank with no communication. The effective decay warms up as
``min(decay, (1 + t) / (10 + t))`` over the run's first updates, so a run started from a checkpoint
does not stay pinned to its starting weights. The shadow is part of the resumable training state.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

import torch
from torch import nn


def effective_decay(decay: float, updates: int) -> float:
    """The decay applied at the ``updates``-th update (0-based) of a run."""
    return min(decay, (1.0 + updates) / (10.0 + updates))


class WeightEMA:
    """Shadow weights ``s <- d * s + (1 - d) * p`` after every optimizer step."""

    def __init__(self, model: nn.Module, decay: float) -> None:
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"EMA decay must be in [0, 1), not {decay}")
        self.decay = decay
        self.updates = 0
        self.names = [n for n, p in model.named_parameters() if p.is_floating_point()]
        params = dict(model.named_parameters())
        self.shadow = {n: params[n].detach().clone() for n in self.names}

    def _params(self, model: nn.Module) -> list[torch.Tensor]:
        params = dict(model.named_parameters())
        return [params[n].detach() for n in self.names]

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = effective_decay(self.decay, self.updates)
        torch._foreach_lerp_([self.shadow[n] for n in self.names], self._params(model), 1.0 - d)
        self.updates += 1

    @contextlib.contextmanager
    def swapped_in(self, model: nn.Module) -> Iterator[None]:
        """The model holds the averaged weights inside the block, its own weights again after it."""
        live = self._params(model)
        with torch.no_grad():
            backup = [p.clone() for p in live]
            torch._foreach_copy_(live, [self.shadow[n] for n in self.names])
        try:
            yield
        finally:
            with torch.no_grad():
                torch._foreach_copy_(live, backup)

    # ------------------------------------------------------------------ resumable state
    def state_dict(self) -> dict[str, torch.Tensor]:
        """Tensors for torch.distributed.checkpoint (the update count lives in trainer.json)."""
        return dict(self.shadow)

    def load_state_dict(self, state: dict[str, torch.Tensor], updates: int) -> None:
        missing = [n for n in self.names if n not in state]
        if missing:
            raise RuntimeError(f"EMA state lacks {missing[:5]} (of {len(missing)})")
        with torch.no_grad():
            for n in self.names:
                self.shadow[n].copy_(state[n])
        self.updates = int(updates)
