"""Flow matching with training-time real-time chunking (paper section 5 and appendix C).

Convention (the paper's): eta = 0 is noise, eta = 1 is data, ``a_eta = (1 - eta) eps + eta a`` and
the velocity target is ``a - eps``. The suffix timestep has density ``Beta((s - eta)/s; 1.5, 1)``
with s = 0.999 (pi0's schedule, heavier on noisy times, never exactly clean). With training-time
RTC the first ``d`` actions are the committed prefix: fed clean (eta = 1) and left out of the loss,
so at deployment the model continues a prefix the robot is already executing.
"""

from __future__ import annotations

from typing import Callable

import torch

from services.policy.model.config import FlowConfig
from shared.layout import WRIST_POS_DIMS


def sample_eta(
    shape: tuple[int, ...], cfg: FlowConfig, *, device=None, generator: torch.Generator | None = None
) -> torch.Tensor:
    """eta = s (1 - u), u ~ Beta(alpha, 1): for beta = 1 the inverse CDF is u = U^(1/alpha), exact."""
    if cfg.beta_beta != 1.0:
        u = torch.distributions.Beta(cfg.beta_alpha, cfg.beta_beta).sample(shape).to(device)
    else:
        u = torch.rand(shape, device=device, generator=generator).pow(1.0 / cfg.beta_alpha)
    return cfg.time_s * (1.0 - u)


def sample_delay(
    batch: int, max_delay: int, *, device=None, generator: torch.Generator | None = None
) -> torch.Tensor:
    """d ~ U{0..max_delay} per sample (0 in pre-training)."""
    if max_delay <= 0:
        return torch.zeros(batch, dtype=torch.long, device=device)
    return torch.randint(0, max_delay + 1, (batch,), device=device, generator=generator)


def prefix_mask(delay: torch.Tensor, horizon: int) -> torch.Tensor:
    """(B, h) True on the committed prefix positions i < d."""
    return torch.arange(horizon, device=delay.device)[None, :] < delay[:, None]


def rtc_noisy_inputs(
    actions: torch.Tensor, noise: torch.Tensor, eta: torch.Tensor, delay: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Noisy chunk, per-token time and loss mask for one draw.

    actions, noise: (B, h, A); eta: (B,) suffix time; delay: (B,). Returns x (B, h, A) with the
    prefix exactly clean, eta_tok (B, h) = 1 on the prefix, and the suffix mask (B, h).
    """
    pre = prefix_mask(delay, actions.shape[1])
    eta_tok = torch.where(pre, torch.ones_like(eta)[:, None], eta[:, None].expand(-1, actions.shape[1]))
    e = eta_tok[..., None]
    x = (1.0 - e) * noise + e * actions
    x = torch.where(pre[..., None], actions, x)
    return x, eta_tok, ~pre


def slow_prefix(x: torch.Tensor, prefix: torch.Tensor, hold: torch.Tensor, p: float,
                generator: torch.Generator | None = None) -> torch.Tensor:
    """With probability ``p`` per sample, move the committed prefix steps of ``x`` (B, h, A) toward
    the normalised stay action ``hold`` (B, A): ``hold + alpha (x - hold)``, alpha ~ U(0, 1).
    ``prefix`` (B, h) marks the prefix steps; the rest of ``x`` is returned unchanged."""
    B = x.shape[0]
    pick = torch.rand(B, device=x.device, generator=generator) < p
    alpha = torch.rand(B, device=x.device, generator=generator)
    slowed = hold[:, None, :] + alpha.to(x.dtype)[:, None, None] * (x - hold[:, None, :])
    return torch.where((prefix & pick[:, None])[..., None], slowed, x)


def drift_prefix(x: torch.Tensor, prefix: torch.Tensor, pos_scale: torch.Tensor, p: float, sigma_m: float,
                 generator: torch.Generator | None = None) -> torch.Tensor:
    """With probability ``p`` per sample, move the wrist positions of the committed prefix steps of
    ``x`` (B, h, A) off the demonstration along a ramp: prefix step k of d gets ``(k + 1) / d * delta``,
    delta ~ N(0, sigma_m^2) metres per axis and wrist, converted by ``pos_scale`` (B, 6: normalised
    units per metre of ``WRIST_POS_DIMS``). ``prefix`` (B, h) marks the prefix steps (the first d of
    each row); the rest of ``x`` is returned unchanged."""
    B = x.shape[0]
    pick = (torch.rand(B, device=x.device, generator=generator) < p) & prefix.any(1)
    delta = torch.randn(B, 6, device=x.device, generator=generator) * sigma_m * pos_scale.to(x.device).float()
    d = prefix.sum(1).clamp_min(1).float()  # (B,)
    k = torch.arange(x.shape[1], device=x.device).float()
    ramp = ((k[None] + 1) / d[:, None]) * (prefix & pick[:, None]).float()  # (B, h), 0 outside picked prefixes
    out = x.clone()
    dims = torch.as_tensor(WRIST_POS_DIMS, device=x.device)
    out[..., dims] = x[..., dims] + (ramp[..., None] * delta[:, None, :]).to(x.dtype)
    return out


def cfm_loss(
    velocity: torch.Tensor,
    actions: torch.Tensor,
    noise: torch.Tensor,
    suffix: torch.Tensor,
    action_mask: torch.Tensor | None = None,
    dim_weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """L_CFM: mean squared error of the velocity against ``a - eps`` over suffix (and valid) steps;
    ``dim_weights`` (A,) makes it a weighted mean over the action dimensions (default: all equal)."""
    sq = (velocity.float() - (actions.float() - noise.float())).pow(2)
    if dim_weights is None:
        err = sq.mean(-1)  # (B, h)
    else:
        w_d = dim_weights.to(sq.device, torch.float32)
        err = (sq * w_d).sum(-1) / w_d.sum()
    w = suffix.float()
    if action_mask is not None:
        w = w * action_mask.float()
    return (err * w).sum() / w.sum().clamp_min(1.0)


VelocityFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def euler_sample(
    velocity_fn: VelocityFn,
    noise: torch.Tensor,
    prefix: torch.Tensor | None,
    delay: int,
    num_steps: int,
) -> torch.Tensor:
    """Integrate the flow from eta = 0 (noise) to 1 with ``num_steps`` Euler steps.

    The first ``delay`` actions are the committed prefix (normalised relative actions): held clean at
    eta = 1 at every step, so the returned chunk starts with exactly that prefix.
    """
    if num_steps < 1:
        raise ValueError("num_steps must be >= 1")
    B, h, _ = noise.shape
    if not 0 <= delay < h:
        raise ValueError(f"delay {delay} outside [0, {h})")
    x = noise.clone()
    pre = torch.zeros(B, h, dtype=torch.bool, device=noise.device)
    if delay:
        if prefix is None or prefix.shape[1] < delay:
            raise ValueError(f"delay {delay} needs a prefix of at least {delay} actions")
        pre[:, :delay] = True
        x[:, :delay] = prefix[:, :delay].to(x.dtype)
    dt = 1.0 / num_steps
    for k in range(num_steps):
        eta = torch.full((B, h), k * dt, dtype=x.dtype, device=x.device).masked_fill(pre, 1.0)
        v = velocity_fn(x, eta)
        x = torch.where(pre[..., None], x, x + dt * v.to(x.dtype))
    return x


def soft_mask_weights(horizon: int, delay: int, overlap: int) -> torch.Tensor:
    """(horizon,) guidance weights of inference-time RTC (Black et al. 2025, "Real-Time Execution of
    Action Chunking Flow Policies", eq. 5): 1 on the ``delay`` committed steps, then an exponential
    decay over the rest of the ``overlap`` steps the previous plan still covers, 0 after it.

    Why: the committed steps must match exactly, the steps after them should stay near the earlier
    plan (commitment across chunks), and the tail is left to the current observation."""
    if not 0 <= delay <= overlap <= horizon:
        raise ValueError(f"need 0 <= delay ({delay}) <= overlap ({overlap}) <= horizon ({horizon})")
    w = torch.zeros(horizon)
    w[:delay] = 1.0
    span = overlap - delay
    if span > 0:
        i = torch.arange(delay, overlap, dtype=torch.float32)
        c = (overlap - i) / (span + 1)
        w[delay:overlap] = c * (torch.exp(c) - 1.0) / (torch.e - 1.0)
    return w


def guided_euler_sample(
    velocity_fn: VelocityFn,
    noise: torch.Tensor,
    target: torch.Tensor,
    weights: torch.Tensor,
    num_steps: int,
    max_guidance: float = 5.0,
) -> torch.Tensor:
    """Euler-integrate the *unconditioned* flow (every token at the same time) from eta = 0 to 1,
    guided toward ``target`` (B, h, A) where ``weights`` (h,) or (B, h) are non-zero.

    Inference-time RTC by guided inpainting (Black et al. 2025, algorithm 1): at each step the clean
    chunk is predicted as ``x + (1 - eta) v``; the weighted error to the target is pulled back through
    that prediction (one vector-Jacobian product of the expert) and added to the velocity with the
    gain ``min(beta, (1 - eta) / (eta r^2))``, ``r^2 = (1 - eta)^2 / (eta^2 + (1 - eta)^2)``, and at
    most ``1 / dt`` so that with few steps one step does not overshoot the target; the pulled-back
    error is capped at the error's own norm. The caller pastes
    the committed steps exactly afterwards (guidance only gets them close).
    """
    if num_steps < 1:
        raise ValueError("num_steps must be >= 1")
    B, h, _ = noise.shape
    if target.shape != noise.shape:
        raise ValueError(f"guidance target {tuple(target.shape)} != chunk {tuple(noise.shape)}")
    w = weights.to(noise.device, noise.dtype)
    w = (w[None].expand(B, h) if w.ndim == 1 else w)[..., None]
    x = noise.clone()
    dt = 1.0 / num_steps
    for k in range(num_steps):
        tau = k * dt
        eta = torch.full((B, h), tau, dtype=x.dtype, device=x.device)
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            v = velocity_fn(xg, eta).to(x.dtype)
            clean = xg + (1.0 - tau) * v
            err = w * (target.to(x.dtype) - clean)
            (g,) = torch.autograd.grad(clean, xg, grad_outputs=err)
        # no longer than the error itself (per sample): where the expert's Jacobian is large the raw
        # pull-back overshoots; for a Jacobian near the identity (a trained flow) it is unchanged
        gn, en = g.flatten(1).norm(dim=1), err.flatten(1).norm(dim=1)
        g = g * (en / gn.clamp_min(1e-12)).clamp(max=1.0)[:, None, None]
        gain = min(max_guidance, 1.0 / dt)  # dt * gain <= 1: a step never overshoots the target
        if tau > 0.0:
            r2 = (1.0 - tau) ** 2 / (tau ** 2 + (1.0 - tau) ** 2)
            gain = min(gain, (1.0 - tau) / (tau * r2))
        x = x + dt * (v.detach() + gain * g)
    return x.detach()
