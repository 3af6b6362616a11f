"""The reach prior (act_point.reach_prior): a chunk from the reach and the instruction alone, which the flow adds to."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policy_helpers import act_point_config, randomize_zero_init, raw_sample
from services.policy.model import build_model, load_checkpoint, save_checkpoint
from services.policy.model.preprocess import default_transform


def _model(seed: int = 0):
    cfg = act_point_config(teacher_p=1.0, reach=True)
    model = build_model(cfg, seed=seed).eval()
    randomize_zero_init(model)
    return cfg, default_transform(cfg), model


def _live_prior(model, std: float = 0.3) -> None:
    """Give the prior's zero output layer random weights, so its chunk is not zero."""
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in model.reach_prior.out.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * std)


def test_the_instruction_features_see_the_instruction_not_the_images_or_the_state():
    cfg, tf, model = _model()
    rng = np.random.default_rng(0)
    a, b = raw_sample(cfg, rng, training=False), raw_sample(cfg, rng, training=False)  # other images, other state
    c = raw_sample(cfg, rng, training=False, instruction="press the button with the left hand")
    f = model.instruction_features(tf.collate([tf(a), tf(b), tf(c)]))
    assert torch.allclose(f[0], f[1]), "the same instruction: the same features, whatever the frames"
    assert not torch.allclose(f[0], f[2], atol=1e-4), "another instruction: other features"


def test_a_new_prior_leaves_the_chunk_unchanged_and_a_trained_one_keeps_the_committed_prefix(tmp_path):
    cfg, tf, model = _model()
    rng = np.random.default_rng(1)
    batch = tf.collate([tf(raw_sample(cfg, rng, training=False))])
    noise = torch.randn(1, 32, 48, generator=torch.Generator().manual_seed(0))
    prefix = 0.1 * torch.randn(4, 48, generator=torch.Generator().manual_seed(2))
    before = model.sample_actions(batch, noise=noise, prefix=prefix, delay=4).actions
    model.enable_reach_prior()
    assert model.config.act_point.reach_prior
    after = model.sample_actions(batch, noise=noise, prefix=prefix, delay=4).actions
    assert torch.allclose(before, after, atol=1e-6), "the prior's output starts at zero"
    _live_prior(model)
    live = model.sample_actions(batch, noise=noise, prefix=prefix, delay=4).actions
    assert torch.equal(live[0, :4], prefix), "the committed prefix exactly, not its round trip through the residual"
    assert not torch.allclose(live[0, 4:], before[0, 4:], atol=1e-3), "a live prior moves the suffix"
    # saved and loaded: the config rebuilds the prior and its weights come back
    ck = load_checkpoint(save_checkpoint(tmp_path / "ck", model, tf, include_world_model=False))
    assert ck.model.reach_prior is not None
    again = ck.model.sample_actions(batch, noise=noise, prefix=prefix, delay=4).actions
    assert torch.allclose(again, live, atol=1e-5)


def _training_batch(seed: int):
    """A model with a (zero) reach prior in training mode, and one labelled training batch."""
    cfg, tf, model = _model()
    model.enable_reach_prior()
    model.train()
    rng = np.random.default_rng(seed)
    s = raw_sample(cfg, rng)
    s["act_point"] = np.array([0.05, -0.02, 0.5])
    return model, tf.collate([tf(s, train=True, rng=rng)])


def test_the_flow_learns_the_residual_and_the_prior_its_own_loss():
    model, batch = _training_batch(2)
    kv = model.encode(batch)
    point, reach, _, _ = model._training_point(kv, batch, torch.Generator().manual_seed(0))
    actions = batch["actions"].float()
    delay = torch.zeros(1, dtype=torch.long)

    def cfm(a, prior=None):  # the same noise and times: the loss depends on the flow's target alone
        return model.expert_cfm_loss(kv, a, delay, point, reach, model._pos_scale(batch),
                                     generator=torch.Generator().manual_seed(3), prior=prior)

    assert torch.allclose(cfm(actions, prior=actions), cfm(torch.zeros_like(actions))), \
        "with the prior equal to the chunk the flow's target is zero"
    assert torch.allclose(cfm(actions, prior=0.5 * actions), cfm(0.5 * actions))


def test_the_training_loss_trains_the_prior_on_the_chunk():
    model, batch = _training_batch(3)
    out = model.compute_loss(batch, generator=torch.Generator().manual_seed(0))
    assert "loss/reach_prior" in out.metrics and out.metrics["loss/reach_prior"] > 0
    out.loss.backward()
    assert model.reach_prior.out.weight.grad.abs().sum() > 0


def test_the_prior_needs_the_reach():
    from services.policy.model import get_config

    cfg = get_config("egosteer-tiny")
    cfg.act_point.reach_prior = True
    with pytest.raises(ValueError, match="act_point.reach"):
        cfg.validate()
    model = build_model(act_point_config(reach=False), seed=0)
    with pytest.raises(ValueError, match="no act_point.reach"):
        model.enable_reach_prior()


def test_flow_scale_zero_serves_the_prior_alone_after_the_committed_prefix():
    cfg, tf, model = _model()
    model.enable_reach_prior()
    _live_prior(model)
    rng = np.random.default_rng(4)
    batch = tf.collate([tf(raw_sample(cfg, rng, training=False))])
    noise = torch.randn(1, 32, 48, generator=torch.Generator().manual_seed(0))
    prefix = 0.1 * torch.randn(4, 48, generator=torch.Generator().manual_seed(2))
    whole = model.sample_actions(batch, noise=noise, prefix=prefix, delay=4).actions
    model.config.act_point.reach_prior_flow_scale = 0.0
    alone = model.sample_actions(batch, noise=noise, prefix=prefix, delay=4).actions
    kv = model.encode(batch)
    _, est, log_depth, keys = model._pointer_keys(kv, batch)
    prior = model.prior_of(model.reach_of(est, log_depth, batch, slope=model.depth_slopes(keys)),
                           model.instruction_features(batch))
    assert torch.equal(alone[0, :4], prefix)
    assert torch.allclose(alone[0, 4:], prior[0, 4:], atol=1e-6), "the suffix is the prior's"
    assert not torch.allclose(alone, whole, atol=1e-3), "the flow's residual is left out"
    model.config.act_point.reach_prior_flow_scale = 1.5
    with pytest.raises(ValueError, match="reach_prior_flow_scale"):
        model.config.validate()
