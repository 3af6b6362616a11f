"""The reach (config ``act_point.reach``): the act point back-projected and seen from each wrist."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policy_helpers import act_point_config, randomize_zero_init, raw_sample, record_expert_conditioning
from services.policy.model import build_model, get_config
from services.policy.model.flow import euler_sample
from services.policy.model.preprocess import NormStats, act_point_uv, default_transform
from services.policy.model.reach import (
    backproject,
    normalised_intrinsics,
    reach_features,
    reach_vectors,
    rot6d_to_matrix_torch,
)
from shared.geometry import matrix_to_rot6d, rot6d_to_matrix
from shared.layout import HAND_SLICES, to_absolute, to_relative


def _cfg(teacher_p: float = 0.5):
    return act_point_config(teacher_p=teacher_p, reach=True)


def _random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def test_reach_vector_is_the_relative_action_that_puts_the_wrist_on_the_point():
    rng = np.random.default_rng(0)
    for _ in range(10):
        state = rng.normal(size=48) * 0.2
        for hs in HAND_SLICES.values():
            state[hs.wrist_rot6d] = matrix_to_rot6d(_random_rotation(rng))
        p = rng.uniform(-0.5, 0.5, 3)
        r = reach_vectors(torch.tensor(p)[None], torch.tensor(state)[None])[0].numpy()
        for i, hs in enumerate(HAND_SLICES.values()):
            future = state.copy()
            future[hs.wrist_pos] = p
            want = to_relative(state, future[None])[0, hs.wrist_pos]
            np.testing.assert_allclose(r[i], want, atol=1e-5)
    d6 = rng.normal(size=(4, 6))
    np.testing.assert_allclose(rot6d_to_matrix_torch(torch.tensor(d6)).numpy(), rot6d_to_matrix(d6), atol=1e-6)


def test_fingertip_reach_is_the_relative_action_that_puts_the_fingertips_centroid_on_the_point():
    """``reach_site="fingertips"``: executing the reach as a relative translation (rotation and fingers
    unchanged) brings the centroid of that hand's five fingertips, not its wrist, onto the point."""
    rng = np.random.default_rng(8)
    for _ in range(10):
        state = rng.normal(size=48) * 0.2
        for hs in HAND_SLICES.values():
            state[hs.wrist_rot6d] = matrix_to_rot6d(_random_rotation(rng))
            state[hs.fingertips] = rng.normal(0.0, 0.05, 15) + np.tile([0.0, 0.0, 0.12], 5)
        p = rng.uniform(-0.5, 0.5, 3)
        r = reach_vectors(torch.tensor(p)[None], torch.tensor(state)[None], "fingertips")[0].numpy()
        for i, hs in enumerate(HAND_SLICES.values()):
            rel = to_relative(state, state[None])[0]
            rel[hs.wrist_pos] = r[i]
            moved = to_absolute(state, rel[None])[0]
            R = rot6d_to_matrix(moved[hs.wrist_rot6d])
            centroid = moved[hs.wrist_pos] + R @ moved[hs.fingertips].reshape(5, 3).mean(0)
            np.testing.assert_allclose(centroid, p, atol=1e-5)
    with pytest.raises(ValueError, match="reach site"):
        reach_vectors(torch.zeros(1, 3), torch.zeros(1, 48), "palm")
    cfg = _cfg()
    cfg.act_point.reach_site = "palm"
    with pytest.raises(ValueError, match="reach_site"):
        cfg.validate()


def test_backprojection_inverts_the_pointer_label():
    rng = np.random.default_rng(1)
    K = np.array([[150.0, 0, 70.2], [0, 140.0, 41.3], [0, 0, 1]])
    hw = (96, 128)
    hk = torch.tensor(normalised_intrinsics(K, hw))[None]
    for _ in range(20):
        p = rng.uniform([-0.2, -0.1, 0.4], [0.2, 0.1, 1.2])
        uv, ok = act_point_uv(p, np.eye(4), K, hw)
        assert ok
        back = backproject(torch.tensor(uv)[None], torch.tensor([p[2]]), hk)[0].numpy()
        np.testing.assert_allclose(back, p, atol=1e-5)


def test_transform_writes_the_intrinsics_and_the_3d_label():
    cfg = _cfg()
    tf = default_transform(cfg)
    rng = np.random.default_rng(2)
    s = raw_sample(cfg, rng)
    T = np.eye(4)
    T[:3, 3] = [0.01, 0.02, 0.03]
    s["T_cam_ref"] = T
    s["act_point"] = np.array([0.05, -0.02, 0.5])
    out = tf(s, train=True, rng=rng)
    # raw_sample: f = 100, principal point at the centre of a 128 x 96 frame
    np.testing.assert_allclose(out["head_k"], [100 / 128, 100 / 96, 64.5 / 128, 48.5 / 96], atol=1e-6)
    np.testing.assert_allclose(out["point_xyz"], [0.06, 0.0, 0.53], atol=1e-6)
    chest_only = tf(raw_sample(cfg, rng, cameras=("chest",), training=False))
    assert np.all(chest_only["head_k"] == 0), "no head camera: no intrinsics"
    assert "point_xyz" not in chest_only


def test_training_conditions_on_the_labelled_point_and_teaches_the_depth():
    cfg = _cfg(teacher_p=1.0)
    tf = default_transform(cfg)
    model = build_model(cfg, seed=0).train()
    randomize_zero_init(model)
    rng = np.random.default_rng(3)
    s = raw_sample(cfg, rng)
    s["act_point"] = np.array([0.05, -0.02, 0.5])
    batch = tf.collate([tf(s, train=True, rng=rng),
                        tf(raw_sample(cfg, rng, cameras=("chest",)), train=True, rng=rng)])
    got = record_expert_conditioning(model)
    out = model.compute_loss(batch, generator=torch.Generator().manual_seed(0))
    n = cfg.flow.num_noise_samples
    want = reach_features(torch.tensor([[0.05, -0.02, 0.5]]), batch["state_t"][:1], cfg.act_point.reach_scale_m)
    assert torch.allclose(got["reach"][:n], want.expand(n, -1), atol=1e-5), "teacher-forced on the 3-D label"
    assert torch.all(got["reach"][n:] == 0), "no head camera: zero reach features"
    assert "loss/act_depth" in out.metrics and np.isfinite(float(out.loss.detach()))
    out.loss.backward()
    assert model.point_depth.weight.grad.abs().sum() > 0
    assert model.action_expert.reach_embed.mlp[0].weight.grad is not None


def test_the_depth_head_learns_the_labelled_depth():
    cfg = _cfg(teacher_p=1.0)
    tf = default_transform(cfg)
    torch.manual_seed(0)
    model = build_model(cfg, seed=0).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    rng = np.random.default_rng(4)
    losses = []
    for step in range(60):
        items = []
        for _ in range(4):
            s = raw_sample(cfg, rng, cameras=("head",))
            s["act_point"] = np.array([0.0, 0.0, 0.7])  # the same depth every time: a bias to learn
            items.append(tf(s, train=True, rng=rng))
        out = model.compute_loss(tf.collate(items), generator=torch.Generator().manual_seed(step))
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        losses.append(out.metrics["loss/act_depth"])
    assert np.mean(losses[-10:]) < 0.3 * np.mean(losses[:5]), f"depth L1 {losses[:5]} -> {losses[-10:]}"


def test_the_reach_steers_the_chunk_where_the_image_point_alone_does_not():
    cfg = _cfg()
    tf = default_transform(cfg)
    model = build_model(cfg, seed=0).eval()
    randomize_zero_init(model)
    with torch.no_grad():
        model.action_expert.reach_embed.mlp[-1].weight.normal_(0, 0.5)
    rng = np.random.default_rng(5)
    batch = tf.collate([tf(raw_sample(cfg, rng, training=False))])
    noise = torch.randn(1, 32, 48, generator=torch.Generator().manual_seed(0))
    a = model.sample_actions(batch, noise=noise, point=torch.tensor([0.2, 0.3])).actions
    b = model.sample_actions(batch, noise=noise, point=torch.tensor([0.8, 0.7])).actions
    assert not torch.allclose(a, b, atol=1e-4), "a different point, a different reach, a different chunk"
    with torch.no_grad():
        model.action_expert.reach_embed.mlp[-1].weight.zero_()
    a0 = model.sample_actions(batch, noise=noise, point=torch.tensor([0.2, 0.3])).actions
    b0 = model.sample_actions(batch, noise=noise, point=torch.tensor([0.8, 0.7])).actions
    assert torch.allclose(a0, b0, atol=1e-6), "a zero reach embedding (and point embedding) ignores the point"


def test_reach_needs_the_act_point():
    cfg = get_config("egosteer-tiny")
    cfg.act_point.reach = True
    with pytest.raises(ValueError, match="act_point.enabled"):
        cfg.validate()


def test_reach_direction_moves_each_wrist_along_its_reach_and_nothing_else():
    """With only the gain head live (the reach embedding still zero), the velocity is zero except on
    the wrist positions, where it is the same per-dimension gains times each wrist's unit reach vector
    whatever the point: the direction comes from the geometry, the network only scales it."""
    cfg = _cfg()
    cfg.act_point.reach_direction = True
    cfg.validate()
    tf = default_transform(cfg)
    model = build_model(cfg, seed=0).eval()
    with torch.no_grad():
        model.action_expert.reach_gain.weight.normal_(0, 0.5)
        model.action_expert.reach_gain.bias.normal_(0, 0.5)
    rng = np.random.default_rng(6)
    batch = tf.collate([tf(raw_sample(cfg, rng, training=False))])
    with torch.no_grad():
        kv = model.encode(batch)
    gains = []
    for p in (torch.tensor([[0.1, 0.05, 0.6]]), torch.tensor([[-0.2, 0.1, 0.4]])):
        reach = reach_features(p, batch["state_t"], cfg.act_point.reach_scale_m)
        with torch.no_grad():
            v = model.action_expert(torch.zeros(1, 32, 48), torch.zeros(1, 32), kv, torch.tensor([[0.5, 0.5]]), reach)[0]
        r = reach_vectors(p, batch["state_t"])[0]
        others = torch.ones(48, dtype=torch.bool)
        g = []
        for i, hs in enumerate(HAND_SLICES.values()):
            others[hs.wrist_pos] = False
            g.append(v[:, hs.wrist_pos] / (r[i] / r[i].norm()))
        assert torch.all(v[:, others] == 0), "only the wrist positions move"
        gains.append(torch.stack(g))
    assert gains[0].abs().max() > 0
    assert torch.allclose(gains[0], gains[1], atol=1e-4), "the same gains along a different direction"
    with pytest.raises(ValueError, match="reach_direction"):
        c2 = get_config("egosteer-tiny")
        c2.act_point.reach_direction = True
        c2.validate()


def test_reach_fraction_one_moves_the_named_wrist_exactly_onto_the_point():
    """lam = 1 on the left hand (the fraction head's bias; the rest of the expert still zero): moving
    the point moves every decoded left-wrist target by exactly that much, through non-trivial norm
    stats and the transform's decoding, and nothing else moves. lam = 0 on the right hand."""
    cfg = _cfg()
    cfg.act_point.reach_fraction = True
    cfg.validate()
    rng = np.random.default_rng(7)
    lo = -rng.uniform(0.05, 0.4, 48)
    stats = NormStats(lo.copy(), -lo.copy(), lo, -lo * rng.uniform(0.5, 2.0, 48))
    tf = default_transform(cfg, stats)
    model = build_model(cfg, seed=0).eval()
    with torch.no_grad():
        model.action_expert.reach_fraction.bias.copy_(torch.tensor([1.0, 0.0]))
    out = tf(raw_sample(cfg, rng, training=False))
    assert out["action_pos_scale"].shape == (6,)
    batch = tf.collate([out])
    with torch.no_grad():
        kv = model.encode(batch)
    start = torch.zeros(1, 32, 48)  # velocity 0 off the wrist positions: start from relative identity rotations
    for hs in HAND_SLICES.values():
        start[..., hs.wrist_rot6d] = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    chunks = {}
    points = {"a": [0.05, -0.03, 0.55], "b": [-0.12, 0.04, 0.7]}
    for name, xyz in points.items():
        reach = reach_features(torch.tensor([xyz]), batch["state_t"], cfg.act_point.reach_scale_m)

        def velocity(x, eta):
            return model.action_expert(x, eta, kv, torch.tensor([[0.5, 0.5]]), reach, batch["action_pos_scale"])

        with torch.no_grad():
            x = euler_sample(velocity, start, None, 0, 5)
        chunks[name] = tf.decode_actions(x[0].numpy(), batch["state_t"][0].numpy().astype(np.float64))
    left, right = HAND_SLICES["left"].wrist_pos, HAND_SLICES["right"].wrist_pos
    moved = chunks["a"][:, left] - chunks["b"][:, left]
    np.testing.assert_allclose(moved, np.broadcast_to(np.subtract(points["a"], points["b"]), moved.shape), atol=1e-4)
    others = np.ones(48, dtype=bool)
    others[left] = False
    np.testing.assert_allclose(chunks["a"][:, others], chunks["b"][:, others], atol=1e-5)
    np.testing.assert_allclose(chunks["a"][:, right], chunks["b"][:, right], atol=1e-5)
    batch.pop("action_pos_scale")
    with pytest.raises(KeyError, match="action_pos_scale"):
        model.sample_actions(batch)


def test_prefix_drift_changes_the_training_loss_only_and_needs_the_position_scale():
    """``flow.prefix_drift_p`` perturbs the committed prefix in training mode only (eval losses are
    identical to the model without it) and is refused without ``act_point.reach_fraction``."""
    import copy

    cfg = _cfg()
    cfg.act_point.reach_fraction = True
    cfg.flow.train_max_delay = 5
    drift = copy.deepcopy(cfg)
    drift.flow.prefix_drift_p = 1.0
    drift.validate()
    rng = np.random.default_rng(3)
    tf = default_transform(drift)
    s = raw_sample(drift, rng)
    s["act_point"] = np.array([0.05, -0.02, 0.5])
    batch = tf.collate([tf(s)])
    batch["delay"] = torch.tensor([5])
    model, base = build_model(drift, seed=0), build_model(cfg, seed=0)
    randomize_zero_init(model)
    base.load_state_dict(model.state_dict())
    g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    with torch.no_grad():
        model.eval(), base.eval()
        assert torch.equal(model.compute_loss(batch, generator=g()).cfm, base.compute_loss(batch, generator=g()).cfm)
        model.train(), base.train()
        assert not torch.equal(model.compute_loss(batch, generator=g()).cfm, base.compute_loss(batch, generator=g()).cfm)
    bad = get_config("egosteer-tiny")
    bad.flow.prefix_drift_p = 0.5
    with pytest.raises(ValueError, match="reach_fraction"):
        bad.validate()
    bad.flow.prefix_drift_p = 1.5
    with pytest.raises(ValueError, match="prefix_drift_p"):
        bad.validate()
