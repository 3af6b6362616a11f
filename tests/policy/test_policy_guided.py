"""Inference-time RTC by guided inpainting: the weights, the sampler, and the runtime's "guided" mode."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.policy.model.flow import euler_sample, guided_euler_sample, soft_mask_weights


def test_soft_mask_weights_hold_the_prefix_decay_over_the_overlap_and_free_the_tail():
    w = soft_mask_weights(32, 4, 24)
    assert torch.equal(w[:4], torch.ones(4))
    mid = w[4:24]
    assert bool((mid > 0).all()) and bool((mid < 1).all())
    assert bool((mid[1:] < mid[:-1]).all())  # strictly decreasing: later steps are freer
    assert torch.equal(w[24:], torch.zeros(8))
    assert torch.equal(soft_mask_weights(32, 4, 4), torch.cat([torch.ones(4), torch.zeros(28)]))
    for bad in ((32, 5, 4), (32, -1, 4), (32, 4, 33)):
        with pytest.raises(ValueError):
            soft_mask_weights(*bad)


def _per_token_velocity(seed: int = 0):
    """A small random velocity field that acts on each chunk step alone (no coupling across steps)."""
    g = torch.Generator().manual_seed(seed)
    W1, W2 = torch.randn(6, 16, generator=g) * 0.5, torch.randn(16, 6, generator=g) * 0.5
    target = torch.randn(6, generator=g)

    def v(x: torch.Tensor, eta: torch.Tensor) -> torch.Tensor:
        return target - x + torch.tanh(x @ W1) @ W2 * (1 - eta[..., None])

    return v


def test_guidance_pulls_the_weighted_steps_to_the_target_and_leaves_unweighted_steps_alone():
    v = _per_token_velocity()
    noise = torch.randn(2, 8, 6, generator=torch.Generator().manual_seed(1))
    free = euler_sample(v, noise, None, 0, 10)
    np.testing.assert_allclose(guided_euler_sample(v, noise, torch.zeros_like(noise), torch.zeros(8), 10), free,
                               atol=1e-6)  # weight 0 everywhere: the unguided chunk
    y = free + 1.0  # an earlier plan 1 unit away on every dimension
    w = soft_mask_weights(8, 2, 5)
    got = guided_euler_sample(v, noise, y, w, 10)
    err_free, err_got = (free - y).abs().mean(-1), (got - y).abs().mean(-1)  # (B, h)
    assert bool((err_got[:, :2] < 0.5 * err_free[:, :2]).all())  # the committed steps come close
    assert bool((err_got[:, :5] < err_free[:, :5]).all())
    np.testing.assert_allclose(got[:, 5:], free[:, 5:], atol=1e-6)  # the free tail, step by step unchanged
    with pytest.raises(ValueError, match="target"):
        guided_euler_sample(v, noise, y[:, :4], w, 10)
