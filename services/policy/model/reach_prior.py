"""The reach prior: a deterministic chunk from the reach and the instruction alone, which the flow adds to.

Why: with the exact 3-D act point, an MLP that maps only the reach features, the instructed hand and
the task to the chunk picks 13-14 of 20 new scenes, while the same MLP given the state history as
well picks 0 of 20: with the absolute state it copies the demonstrations (the copycat problem of
behaviour cloning with history), and the action expert, which reads the state token and the images,
picks 2-4 of 8 (session 37, ``benchmarks/lowdim_ceiling.py``). The prior gives the policy that
pathway: it sees the reach (where the point is from each hand) and a bag of the instruction's token
embeddings (which object, which hand; no image, no state), and the flow expert models only what is
left, ``a - prior``. Its output layer starts at zero, so an expert that gains it is unchanged.
"""

from __future__ import annotations

import torch
from torch import nn

from services.policy.model.reach import REACH_FEATURES


def instruction_bag(embeds: torch.Tensor, input_ids: torch.Tensor, attention_mask: torch.Tensor,
                    proprio_token_id: int) -> torch.Tensor:
    """(B, D) mean of the token embeddings ``embeds`` (B, L, D) after the last proprio placeholder:
    the instruction (and the fixed chat tail), never an image or the state. Rows without a proprio
    placeholder average every valid token."""
    valid = attention_mask.bool()
    pos = torch.arange(input_ids.shape[1], device=input_ids.device).expand_as(input_ids)
    last = torch.where(input_ids == proprio_token_id, pos, torch.full_like(pos, -1)).amax(1, keepdim=True)
    keep = (valid & (pos > last)).float()[..., None]
    return (embeds.float() * keep).sum(1) / keep.sum(1).clamp_min(1.0)


def mlp_body(in_dim: int, hidden: int, layers: int, dropout: float) -> nn.Sequential:
    """``layers`` x (Linear, LayerNorm, SiLU, Dropout): the body of the prior and of
    ``benchmarks/lowdim_ceiling.py``'s MLP, so the two measure the same network."""
    mods: list[nn.Module] = []
    for i in range(layers):
        mods += [nn.Linear(in_dim if i == 0 else hidden, hidden), nn.LayerNorm(hidden), nn.SiLU(), nn.Dropout(dropout)]
    return nn.Sequential(*mods)


class ReachPrior(nn.Module):
    """(B, 14) reach features and (B, D) instruction bag -> (B, h, A) normalised chunk."""

    def __init__(self, text_dim: int, horizon: int, action_dim: int, hidden: int, layers: int,
                 dropout: float, text_features: int = 64) -> None:
        super().__init__()
        self.horizon, self.action_dim = horizon, action_dim
        self.text = nn.Sequential(nn.Linear(text_dim, text_features), nn.LayerNorm(text_features))
        self.body = mlp_body(REACH_FEATURES + text_features, hidden, layers, dropout)
        self.out = nn.Linear(hidden, horizon * action_dim)
        self.reset_output()

    def reset_output(self) -> None:
        """Zero the output layer: the prior adds nothing until it is trained."""
        if self.out.weight.device.type != "meta":
            nn.init.zeros_(self.out.weight)
            nn.init.zeros_(self.out.bias)

    def forward(self, reach: torch.Tensor, instruction: torch.Tensor) -> torch.Tensor:
        dtype = self.out.weight.dtype
        f = torch.cat([reach.to(dtype), self.text(instruction.to(dtype))], dim=-1)
        return self.out(self.body(f)).view(-1, self.horizon, self.action_dim)


def prior_loss(prior: torch.Tensor, actions: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Masked mean squared error of the prior against the normalised chunk (every step, prefix included)."""
    sq = (prior.float() - actions.float()).pow(2).mean(-1)  # (B, h)
    if mask is None:
        return sq.mean()
    w = mask.float()
    return (sq * w).sum() / w.sum().clamp_min(1.0)
