"""Shapes through every module, which backbone layer each expert reads, RTC prefix, world model."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from policy_helpers import raw_sample, randomize_zero_init
from services.policy.model import DinoTeacher, build_model, get_config
from services.policy.model.flow import cfm_loss, euler_sample, rtc_noisy_inputs, sample_delay, sample_eta


def _targets(cfg, batch):
    teacher = DinoTeacher.from_config(cfg.world_model)
    fp = batch["future_pixels"]
    feats = teacher(fp.reshape(-1, *fp.shape[2:]))
    return feats.reshape(fp.shape[0], fp.shape[1], *feats.shape[1:])


@pytest.mark.parametrize("cams", ["batch_one_cam", "batch_two_cams"])
def test_shapes_through_every_module(cams, tiny_model, rtc_cfg, request):
    batch = request.getfixturevalue(cams)
    cfg = rtc_cfg
    B, L = batch["input_ids"].shape
    n_present = int(batch["camera_present"].sum())
    assert n_present == (2 if cams == "batch_one_cam" else 4)
    kv = tiny_model.encode(batch)
    b = cfg.backbone
    assert len(kv.keys) == len(kv.values) == b.num_hidden_layers
    for k, v in zip(kv.keys, kv.values):
        assert k.shape == v.shape == (B, b.num_key_value_heads, L, b.head_dim)
    assert kv.key_mask.shape == (B, L) and kv.next_position.shape == (B,)
    assert bool((kv.next_position > 0).all())

    h = cfg.inputs.chunk_horizon
    v = tiny_model.action_expert(torch.randn(B, h, 48), torch.rand(B, h), kv)
    assert v.shape == (B, h, 48) and torch.isfinite(v).all()

    wm = tiny_model.world_model
    n_cam = len(cfg.inputs.cameras)
    pred = wm(batch["actions"], batch["camera_motion"], kv, batch["wm_camera_valid"])
    grid = cfg.world_model.grid
    assert cfg.world_model.num_queries == (grid // 2) ** 2
    assert pred.shape == (B, n_cam, grid * grid, cfg.world_model.teacher_hidden_size)
    target = _targets(cfg, batch)
    assert target.shape == pred.shape

    out = tiny_model.sample_actions(batch, num_steps=3)
    assert out.actions.shape == (B, h, 48)
    assert set(out.timing_s) == {"backbone", "denoise"}


def test_loss_backpropagates_into_backbone(tiny_model, rtc_cfg, batch_two_cams):
    tiny_model.train()
    out = tiny_model.compute_loss(batch_two_cams, teacher=DinoTeacher.from_config(rtc_cfg.world_model))
    assert out.wm is not None and torch.isfinite(out.loss)
    out.loss.backward()
    q = tiny_model.backbone.qwen
    assert q.language_model.layers[0].self_attn.k_proj.weight.grad.abs().sum() > 0
    assert q.visual.patch_embed.proj.weight.grad.abs().sum() > 0
    assert tiny_model.backbone.proprio_encoder.fc1.weight.grad.abs().sum() > 0
    assert tiny_model.world_model.queries.grad.abs().sum() > 0
    for blk in tiny_model.action_expert.blocks:
        assert blk.attn.backbone_k_proj.weight.grad.abs().sum() > 0


def _perturbed(kv, layer, which):
    kv2 = copy.copy(kv)
    kv2.keys, kv2.values = list(kv.keys), list(kv.values)
    seq = kv2.keys if which == "k" else kv2.values
    seq[layer] = seq[layer] + torch.randn_like(seq[layer])
    return kv2


@pytest.mark.parametrize("which", ["k", "v"])
def test_action_expert_layer_l_reads_backbone_layer_2l(tiny_model, rtc_cfg, batch_two_cams, which):
    kv = tiny_model.encode(batch_two_cams)
    B, h = 2, rtc_cfg.inputs.chunk_horizon
    x, eta = torch.randn(B, h, 48), torch.rand(B, h)
    ref = tiny_model.action_expert(x, eta, kv)
    read = set(rtc_cfg.action_expert.backbone_layers())
    assert read == {0, 2}
    for layer in range(rtc_cfg.backbone.num_hidden_layers):
        out = tiny_model.action_expert(x, eta, _perturbed(kv, layer, which))
        if layer in read:
            assert not torch.allclose(out, ref), f"perturbing backbone layer {layer} changed nothing"
        else:
            assert torch.equal(out, ref), f"action expert read backbone layer {layer}"


def test_world_model_layer_l_reads_backbone_layer_7l_stride(tiny_model, rtc_cfg, batch_two_cams):
    kv = tiny_model.encode(batch_two_cams)
    args = (batch_two_cams["actions"], batch_two_cams["camera_motion"])
    ref = tiny_model.world_model(*args, kv)
    read = set(rtc_cfg.world_model.expert.backbone_layers())
    assert read == {0, 3}
    for layer in range(rtc_cfg.backbone.num_hidden_layers):
        out = tiny_model.world_model(*args, _perturbed(kv, layer, "k"))
        assert torch.equal(out, ref) != (layer in read)
    assert get_config("egosteer-2b").world_model.expert.backbone_layers() == [0, 7, 14, 21]
    assert get_config("egosteer-2b").action_expert.backbone_layers() == list(range(0, 28, 2))


def test_padding_tokens_are_invisible_to_the_experts(tiny_model, transform, tiny_cfg, rng):
    """A sample's chunk must not depend on how much padding the batch gave it."""
    s1 = transform(raw_sample(tiny_cfg, rng, cameras=("head",)))
    s2 = transform(raw_sample(tiny_cfg, rng, instruction="stack the cup on the plate with the left hand please"))
    alone = transform.collate([s1])
    padded = transform.collate([s1, s2])
    assert padded["attention_mask"][0].sum() < padded["attention_mask"].shape[1]
    noise = torch.randn(1, 32, 48)
    a = tiny_model.sample_actions(alone, noise=noise, num_steps=2).actions
    b = tiny_model.sample_actions(padded, noise=torch.cat([noise, noise]), num_steps=2).actions[:1]
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_world_model_changes_the_loss_but_not_inference(rtc_cfg, batch_two_cams):
    model = build_model(rtc_cfg, seed=0)
    randomize_zero_init(model)
    model.eval()
    batch = dict(batch_two_cams, wm_target=_targets(rtc_cfg, batch_two_cams))
    g = lambda: torch.Generator().manual_seed(7)  # noqa: E731
    noise = torch.randn(2, 32, 48, generator=g())
    prefix = batch["actions"][:, :4]

    with torch.no_grad():
        loss_a = model.compute_loss(batch, generator=g())
        act_a = model.sample_actions(batch, prefix=prefix, delay=4, noise=noise).actions
        for p in model.world_model.parameters():
            p.add_(torch.randn_like(p))
        loss_b = model.compute_loss(batch, generator=g())
        act_b = model.sample_actions(batch, prefix=prefix, delay=4, noise=noise).actions
    assert torch.equal(loss_a.cfm, loss_b.cfm)
    assert not torch.allclose(loss_a.wm, loss_b.wm)
    assert not torch.allclose(loss_a.loss, loss_b.loss)
    assert torch.equal(act_a, act_b)

    # and a model built without the world model samples the very same chunk
    cfg = copy.deepcopy(rtc_cfg)
    cfg.world_model.enabled = False
    bare = build_model(cfg).eval()
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("world_model.")}
    bare.load_state_dict(state, strict=True)
    assert torch.equal(bare.sample_actions(batch, prefix=prefix, delay=4, noise=noise).actions, act_a)


@pytest.mark.parametrize("delay", [0, 1, 4, 5])
def test_chunk_prefix_equals_committed_prefix(tiny_model, batch_two_cams, delay):
    prefix = torch.randn(2, delay, 48)
    out = tiny_model.sample_actions(batch_two_cams, prefix=prefix, delay=delay, num_steps=4)
    assert torch.equal(out.actions[:, :delay], prefix)
    assert out.delay == delay
    if delay:
        other = tiny_model.sample_actions(batch_two_cams, prefix=prefix + 1, delay=delay, num_steps=4)
        assert not torch.allclose(other.actions[:, delay:], out.actions[:, delay:]), "suffix ignores the prefix"


def test_delay_beyond_training_is_rejected(tiny_model, batch_two_cams, tiny_cfg):
    with pytest.raises(ValueError, match="trained"):
        tiny_model.sample_actions(batch_two_cams, prefix=torch.zeros(2, 6, 48), delay=6)
    pre = build_model(tiny_cfg).eval()  # pre-training config: d = 0 only
    with pytest.raises(ValueError, match="trained"):
        pre.sample_actions(batch_two_cams, prefix=torch.zeros(2, 1, 48), delay=1)


def test_backbone_runs_once_per_chunk(tiny_model, batch_two_cams):
    calls = {"backbone": 0, "expert": 0}
    h1 = tiny_model.backbone.register_forward_hook(lambda *a: calls.__setitem__("backbone", calls["backbone"] + 1))
    h2 = tiny_model.action_expert.register_forward_hook(lambda *a: calls.__setitem__("expert", calls["expert"] + 1))
    tiny_model.sample_actions(batch_two_cams, num_steps=7)
    h1.remove(), h2.remove()
    assert calls == {"backbone": 1, "expert": 7}


def test_proprio_mask_p_one_hides_the_state_at_inference_too(tiny_model, batch_two_cams):
    """backbone.proprio_mask_p = 1 (expert_refit --mask-proprio): every proprio frame is the mask
    token in eval mode as in training, so the backbone's KV is the same whatever the state."""
    m = copy.deepcopy(tiny_model).eval()
    other = dict(batch_two_cams, proprio=torch.randn_like(batch_two_cams["proprio"]) * 3)
    with torch.no_grad():
        differs = (m.encode(batch_two_cams).keys[0] - m.encode(other).keys[0]).abs().max().item()
        m.config.backbone.proprio_mask_p = 1.0
        same = (m.encode(batch_two_cams).keys[0] - m.encode(other).keys[0]).abs().max().item()
    assert differs > 1e-4, "with p < 1 the state reaches the backbone at inference"
    assert same == 0.0
    toks = m.backbone.embed_proprio(other["proprio"], None, None)
    assert (toks == m.backbone.proprio_mask_token).all()


def test_training_dropouts(tiny_model, transform, tiny_cfg):
    bb = tiny_model.backbone
    proprio = torch.zeros(4000, 4, 48)
    bb.train()
    toks = bb.embed_proprio(proprio, None, torch.Generator().manual_seed(0))
    masked = (toks == bb.proprio_mask_token).all(-1).float().mean().item()
    assert abs(masked - 0.75) < 0.03
    bb.eval()
    assert not (bb.embed_proprio(proprio[:8], None, None) == bb.proprio_mask_token).all(-1).any()
    valid = torch.ones(8, 4, dtype=torch.bool)
    valid[:, 0] = False
    toks = bb.embed_proprio(proprio[:8], valid, None)
    assert (toks[:, 0] == bb.proprio_mask_token).all() and not (toks[:, 1] == bb.proprio_mask_token).all()

    rng = np.random.default_rng(1)
    raw = raw_sample(tiny_cfg, rng)
    kept = [transform(raw, train=True, rng=rng)["camera_present"][1] for _ in range(400)]
    assert abs(np.mean(kept) - 0.5) < 0.08
    assert all(transform(raw)["camera_present"])  # never at inference


def test_flow_timestep_distribution_and_rtc_inputs(rtc_cfg):
    f = rtc_cfg.flow
    eta = sample_eta((200_000,), f, generator=torch.Generator().manual_seed(0))
    assert float(eta.min()) >= 0 and float(eta.max()) <= f.time_s
    u = (f.time_s - eta) / f.time_s  # ~ Beta(1.5, 1): CDF u^1.5, mean 0.6
    assert abs(float(u.mean()) - 0.6) < 0.005
    for q in (0.25, 0.5, 0.9):
        assert abs(float((u <= q).float().mean()) - q**1.5) < 0.005

    d = sample_delay(10_000, 5, generator=torch.Generator().manual_seed(0))
    assert set(d.unique().tolist()) == set(range(6))
    assert sample_delay(4, 0).eq(0).all()

    a, n = torch.randn(3, 32, 48), torch.randn(3, 32, 48)
    delay = torch.tensor([0, 2, 5])
    x, eta_tok, suffix = rtc_noisy_inputs(a, n, torch.tensor([0.1, 0.5, 0.9]), delay)
    for i, di in enumerate(delay.tolist()):
        assert torch.equal(x[i, :di], a[i, :di]) and (eta_tok[i, :di] == 1).all()
        assert (~suffix[i, :di]).all() and suffix[i, di:].all()
    torch.testing.assert_close(x[1, 2:], 0.5 * n[1, 2:] + 0.5 * a[1, 2:])
    # the prefix is out of the loss: any velocity there leaves it unchanged
    v = torch.randn_like(a)
    v2 = v.clone()
    v2[2, :5] += 100
    assert torch.equal(cfm_loss(v, a, n, suffix), cfm_loss(v2, a, n, suffix))


def test_euler_integrates_a_known_flow():
    """With the exact velocity of a straight path to a target, Euler lands on the target."""
    target = torch.randn(2, 32, 48)
    noise = torch.randn(2, 32, 48)
    out = euler_sample(lambda x, eta: target - noise, noise, target[:, :3], 3, num_steps=5)
    torch.testing.assert_close(out, target)
    with pytest.raises(ValueError):
        euler_sample(lambda x, e: x, noise, None, 2, 3)


def test_egosteer_2b_builds_on_meta_with_paper_sizes():
    model = build_model("egosteer-2b", device="meta")
    assert all(p.device.type == "meta" for p in model.parameters())
    n = model.parameter_counts()
    assert 1.9e9 < n["backbone"] < 2.3e9, n  # Qwen3-VL-2B
    assert 2.5e8 < n["action_expert"] < 3.3e8, n  # ~300M
    assert 6.0e7 < n["world_model"] < 8.0e7, n  # ~70M
    cfg = model.config
    assert (cfg.action_expert.num_layers, cfg.action_expert.hidden_size, cfg.action_expert.intermediate_size) == (14, 1024, 2816)
    assert (cfg.action_expert.num_heads, cfg.action_expert.head_dim) == (8, 128)
    assert (cfg.world_model.expert.num_layers, cfg.world_model.expert.intermediate_size) == (4, 4096)
    assert cfg.world_model.num_queries == 144 and cfg.world_model.grid == 24
    assert (cfg.inputs.history_frames, cfg.inputs.history_fps, cfg.inputs.chunk_horizon) == (6, 1.0, 32)
    assert (cfg.flow.deploy_delay, cfg.flow.deploy_keep_steps, cfg.flow.num_noise_samples) == (4, 12, 4)
    tc = model.backbone.qwen.config.text_config
    assert (tc.num_hidden_layers, tc.hidden_size, tc.num_key_value_heads) == (28, 2048, 8)


def test_vlm_loss_on_text_and_single_image_samples(tiny_model, transform, rtc_cfg):
    """L_VLM: next-token loss on co-training conversations through Qwen3-VL's own forward."""
    from services.policy.model.preprocess import patchify_video

    b = rtc_cfg.backbone
    tok = transform.tokenizer
    ids = tok.encode("user: what is on the table? assistant: a cup and a plate", add_special_tokens=False).ids
    x = torch.tensor([ids])
    labels = x.clone()
    labels[:, : len(ids) // 2] = -100  # only the answer is supervised
    loss = tiny_model.vlm_loss({"input_ids": x, "attention_mask": torch.ones_like(x), "labels": labels})
    assert torch.isfinite(loss) and 0 < loss.detach().item() < 20

    img = np.random.default_rng(0).random((64, 64, 3), dtype=np.float32) * 2 - 1
    pix = torch.from_numpy(patchify_video(np.stack([img, img]).transpose(0, 3, 1, 2), b.patch_size, 2, 2))
    n_img = pix.shape[0] // 4
    seq = [b.vision_start_token_id] + [b.image_token_id] * n_img + [b.vision_end_token_id] + ids
    x = torch.tensor([seq])
    types = (x == b.image_token_id).long()
    labels = torch.full_like(x, -100)
    labels[:, -len(ids) // 2 :] = x[:, -len(ids) // 2 :]
    tiny_model.train()
    loss = tiny_model.vlm_loss({
        "input_ids": x, "attention_mask": torch.ones_like(x), "labels": labels, "pixel_values": pix,
        "image_grid_thw": torch.tensor([[1, 8, 8]]), "mm_token_type_ids": types,
    })
    loss.backward()
    assert tiny_model.backbone.qwen.visual.patch_embed.proj.weight.grad.abs().sum() > 0


def test_expert_heads_may_share_backbone_kv_heads(transform, tiny_cfg, rng):
    """GQA-style pairing (expert heads a multiple of the backbone's KV heads) runs end to end."""
    cfg = copy.deepcopy(tiny_cfg)
    cfg.backbone.num_key_value_heads = 1
    model = build_model(cfg, seed=0)
    randomize_zero_init(model)
    assert model.action_expert.blocks[0].attn.kv_groups == 2
    batch = transform.collate([transform(raw_sample(cfg, rng))])
    out = model.compute_loss(batch)
    assert torch.isfinite(out.loss)
    assert model.sample_actions(batch, num_steps=2).actions.shape == (1, 32, 48)
    bad = copy.deepcopy(tiny_cfg)
    bad.action_expert.num_heads, bad.action_expert.hidden_size = 3, 96
    with pytest.raises(ValueError, match="multiple"):
        bad.validate()


def test_wrist_position_weight_makes_a_wrong_reach_cost_more(batch_two_cams):
    """flow.wrist_pos_weight: the same 5 cm error on the 3 wrist-position dimensions of one hand costs
    k times more than at the paper's plain mean, an error on a fingertip dimension costs less."""
    from shared.layout import HAND_SLICES

    torch.manual_seed(0)
    B, h, A = 2, 32, 48
    a, n = torch.randn(B, h, A), torch.randn(B, h, A)
    suffix = torch.ones(B, h, dtype=torch.bool)
    exact = a - n
    wrist, tip = exact.clone(), exact.clone()
    wrist[..., HAND_SLICES["left"].wrist_pos] += 0.5
    tip[..., HAND_SLICES["left"].fingertips.start:HAND_SLICES["left"].fingertips.start + 3] += 0.5
    w = torch.ones(A)
    for hs in HAND_SLICES.values():
        w[hs.wrist_pos] = 8.0
    assert float(cfm_loss(exact, a, n, suffix, dim_weights=w)) == pytest.approx(0.0, abs=1e-9)
    plain_w, plain_t = float(cfm_loss(wrist, a, n, suffix)), float(cfm_loss(tip, a, n, suffix))
    assert plain_w == pytest.approx(plain_t)
    weighted_w, weighted_t = float(cfm_loss(wrist, a, n, suffix, dim_weights=w)), float(cfm_loss(tip, a, n, suffix, dim_weights=w))
    assert weighted_w == pytest.approx(plain_w * 8 * 48 / (6 * 8 + 42), rel=1e-5)
    assert weighted_t < plain_t
    assert torch.equal(cfm_loss(wrist, a, n, suffix, dim_weights=torch.ones(A)), cfm_loss(wrist, a, n, suffix))

    cfg = get_config("egosteer-tiny")
    cfg.flow.wrist_pos_weight = 0.0
    with pytest.raises(ValueError, match="wrist_pos_weight"):
        cfg.validate()


def test_slow_prefix_moves_only_the_prefix_toward_holding_still():
    """Slowed samples' prefix steps lie between the stay action and the demonstration (one alpha per
    sample, spread over (0, 1)); the suffix and the unpicked samples are untouched."""
    from services.policy.model.flow import prefix_mask, slow_prefix

    B, h, A = 400, 32, 48
    x, hold = torch.randn(B, h, A), torch.randn(B, A)
    pre = prefix_mask(torch.full((B,), 4), h)
    assert torch.equal(slow_prefix(x, pre, hold, 0.0, torch.Generator().manual_seed(0)), x)
    y = slow_prefix(x, pre, hold, 0.5, torch.Generator().manual_seed(0))
    assert torch.equal(y[:, 4:], x[:, 4:])
    dy, dx = (y[:, :4] - hold[:, None]).flatten(1), (x[:, :4] - hold[:, None]).flatten(1)
    a = (dy * dx).sum(1) / (dx * dx).sum(1)  # one alpha per sample fits every prefix value
    torch.testing.assert_close(dy, a[:, None] * dx, atol=1e-5, rtol=1e-5)
    slowed = ~torch.isclose(y[:, :4], x[:, :4]).all(-1).all(-1)
    assert 0.4 < float(slowed.float().mean()) < 0.6
    assert float(a[slowed].min()) >= 0 and float(a[slowed].max()) < 1 and float(a[slowed].std()) > 0.2


def test_slow_prefix_training_needs_and_uses_the_stay_action(rtc_cfg, tiny_cfg, rng):
    """With ``flow.slow_prefix_p`` the transform adds the normalised stay action (the same for every
    state: holding still is zero motion) and the loss changes in training mode only."""
    from services.policy.model import default_transform

    cfg = copy.deepcopy(rtc_cfg)
    cfg.flow.slow_prefix_p = 1.0
    tf = default_transform(cfg)
    items = [tf(raw_sample(cfg, rng)) for _ in range(2)]
    assert "action_hold" in items[0] and np.allclose(items[0]["action_hold"], items[1]["action_hold"])
    batch = tf.collate(items)
    batch["delay"] = torch.tensor([5, 5])
    model = build_model(cfg, seed=0)
    randomize_zero_init(model)
    g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    with torch.no_grad():
        base = build_model(rtc_cfg, seed=0)
        base.load_state_dict(model.state_dict())
        model.eval(), base.eval()
        assert torch.equal(model.compute_loss(batch, generator=g()).cfm, base.compute_loss(batch, generator=g()).cfm)
        model.train(), base.train()
        assert not torch.equal(model.compute_loss(batch, generator=g()).cfm, base.compute_loss(batch, generator=g()).cfm)
        with pytest.raises(KeyError, match="action_hold"):
            model.compute_loss({k: v for k, v in batch.items() if k != "action_hold"}, generator=g())
    with pytest.raises(ValueError, match="slow_prefix_p"):
        bad = copy.deepcopy(rtc_cfg)
        bad.flow.slow_prefix_p = 1.5
        bad.validate()


def test_drift_prefix_moves_only_the_prefix_wrist_positions_along_a_ramp():
    """Drifted samples' prefix wrist positions move by (k + 1) / d of one offset per sample, in metres
    through the position scale; the other 42 dims, the suffix and the unpicked samples are untouched."""
    from services.policy.model.flow import drift_prefix, prefix_mask
    from shared.layout import WRIST_POS_DIMS

    B, h, A, d = 2000, 32, 48, 4
    x = torch.randn(B, h, A)
    scale = torch.full((B, 6), 5.0)  # 5 normalised units per metre
    pre = prefix_mask(torch.full((B,), d), h)
    assert torch.equal(drift_prefix(x, pre, scale, 0.0, 0.01, torch.Generator().manual_seed(0)), x)
    y = drift_prefix(x, pre, scale, 0.5, 0.01, torch.Generator().manual_seed(0))
    assert torch.equal(y[:, d:], x[:, d:])
    others = torch.ones(A, dtype=torch.bool)
    others[torch.as_tensor(WRIST_POS_DIMS)] = False
    assert torch.equal(y[..., others], x[..., others])
    dx = (y - x)[:, :d][..., torch.as_tensor(WRIST_POS_DIMS)]  # (B, d, 6)
    moved = dx.abs().amax((1, 2)) > 0
    assert 0.45 < float(moved.float().mean()) < 0.55
    ramp = torch.arange(1, d + 1).float() / d
    torch.testing.assert_close(dx[moved], ramp[None, :, None] * dx[moved][:, -1:, :], atol=1e-5, rtol=1e-5)
    end_m = dx[moved][:, -1] / 5.0  # the last prefix step's offset, in metres
    assert abs(float(end_m.std()) - 0.01) < 0.001 and abs(float(end_m.mean())) < 0.001
    none = prefix_mask(torch.zeros(B, dtype=torch.long), h)  # d = 0: no prefix, nothing to drift
    assert torch.equal(drift_prefix(x, none, scale, 1.0, 0.01, torch.Generator().manual_seed(0)), x)
