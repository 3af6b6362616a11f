"""The policy's own pointer (config ``act_point``): label, pointer scores, conditioning, serving."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policy_helpers import act_point_config, randomize_zero_init, raw_sample, record_expert_conditioning
from services.policy.model import build_model
from services.policy.model.preprocess import act_point_uv, default_transform
from services.simulator.grounding import project


def _cfg(enabled: bool = True, teacher_p: float = 0.5):
    return act_point_config(enabled, teacher_p)


def _with_point(cfg, rng, p_cam=(0.05, -0.02, 0.5), cameras=("head", "chest")):
    s = raw_sample(cfg, rng, cameras=cameras)
    s["act_point"] = np.asarray(p_cam)  # T_cam_ref is the identity: camera coordinates
    return s


def test_act_point_label_is_the_grounding_pixel():
    rng = np.random.default_rng(3)
    K = np.array([[86.6, 0, 63.5], [0, 86.6, 47.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0.02, -0.01, 0.1]
    for _ in range(20):
        p = rng.uniform([-0.2, -0.15, 0.4], [0.2, 0.15, 0.8])
        uv, ok = act_point_uv(p, T, K, (96, 128))
        xy = project(p, K, T, 128, 96)
        assert ok == (xy is not None)
        if ok:
            assert np.allclose(1000 * uv, xy, atol=1.0)
    assert act_point_uv([0, 0, -1.0], T, K, (96, 128))[1] is False, "behind the camera"
    assert act_point_uv([5.0, 0, 0.5], T, K, (96, 128))[1] is False, "off the image"
    assert act_point_uv([np.nan, 0, 0.5], T, K, (96, 128))[1] is False


def test_every_training_sample_carries_the_label_keys():
    cfg = _cfg()
    tf = default_transform(cfg)
    rng = np.random.default_rng(0)
    labelled = tf(_with_point(cfg, rng), train=True, rng=rng)
    plain = tf(raw_sample(cfg, rng), train=True, rng=rng)
    assert labelled["point_valid"] and not plain["point_valid"]
    # raw_sample's intrinsics: f = 100, principal point at the centre of a 128 x 96 frame
    assert np.allclose(labelled["point_uv"], [(100 * 0.1 + 64.5) / 128, (-100 * 0.04 + 48.5) / 96], atol=1e-5)
    batch = tf.collate([labelled, plain])
    assert batch["point_uv"].shape == (2, 2) and batch["point_valid"].tolist() == [True, False]
    assert "point_uv" not in tf(raw_sample(cfg, rng, training=False)), "inference samples have no label"


def test_pointer_reads_the_head_cameras_current_frame():
    cfg = _cfg()
    tf = default_transform(cfg)
    model = build_model(cfg, seed=0).eval()
    rng = np.random.default_rng(1)
    batch = tf.collate([tf(_with_point(cfg, rng)), tf(_with_point(cfg, rng, cameras=("chest",)))])
    seen = {}
    head = model.backbone.point_head
    orig = head.forward

    def spy(query, keys):
        seen["keys"] = keys.detach().clone()
        return orig(query, keys)

    head.forward = spy
    with torch.no_grad():
        kv = model.encode(batch)
        logits, has_head = model.point_logits(kv, batch)
    rows, cols = model.point_grid
    assert logits.shape == (2, rows * cols) and has_head.tolist() == [True, False]
    # independently: the head camera's last video group is the run of video tokens after its last
    # <|vision_start|> that precedes the chest camera's intrinsics text
    ids = batch["input_ids"][0]
    starts = (ids == cfg.backbone.vision_start_token_id).nonzero().flatten()
    groups = cfg.inputs.history_frames // cfg.backbone.temporal_patch_size
    first = int(starts[groups - 1]) + 1
    assert (ids[first:first + rows * cols] == cfg.backbone.video_token_id).all()
    expected = kv.hidden_states[0, first:first + rows * cols]
    assert torch.allclose(seen["keys"][0], expected)
    assert torch.all(logits[1] == 0), "no head camera: no scores"
    _, est = model.act_point(kv, batch)
    assert torch.allclose(est[1], torch.tensor([0.5, 0.5]))


def test_point_estimate_stays_on_the_best_cell():
    model = build_model(_cfg(), seed=0)
    rows, cols = model.point_grid
    logits = torch.full((1, rows * cols), -10.0)
    logits[0, 0] = 5.0  # top-left cell ...
    logits[0, rows * cols - 1] = 4.9  # ... and a look-alike in the far corner
    uv = model.point_estimate(logits)[0]
    assert uv[0] < 1.5 / cols and uv[1] < 1.5 / rows, "not averaged into the space between"
    cell = model.point_cell(torch.tensor([[0.99, 0.99], [0.0, 0.0], [0.5 / cols, 1.5 / rows]]))
    assert cell.tolist() == [rows * cols - 1, 0, cols]


def test_a_fresh_point_embedding_leaves_a_trained_expert_unchanged():
    """Enabling act_point on a checkpoint trained without it starts from the same actions."""
    rng = np.random.default_rng(2)
    plain = build_model(_cfg(enabled=False), seed=0).eval()
    randomize_zero_init(plain)
    pointed = build_model(_cfg(), seed=1).eval()
    missing, unexpected = pointed.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and all(k.startswith("action_expert.point_embed.") for k in missing)
    tf = default_transform(_cfg())
    batch = tf.collate([tf(raw_sample(_cfg(), rng, training=False))])
    noise = torch.randn(1, 32, 48, generator=torch.Generator().manual_seed(0))
    a = plain.sample_actions(batch, noise=noise).actions
    out = pointed.sample_actions(batch, noise=noise)
    assert torch.allclose(a, out.actions, atol=1e-5)
    assert out.point is not None and out.point.shape == (1, 2)


def test_training_loss_teaches_the_pointer_and_conditions_on_the_label():
    cfg = _cfg(teacher_p=1.0)
    tf = default_transform(cfg)
    model = build_model(cfg, seed=0).train()
    randomize_zero_init(model)
    with torch.no_grad():
        model.action_expert.point_embed.mlp[-1].weight.normal_(0, 0.05)
    rng = np.random.default_rng(4)
    items = [tf(_with_point(cfg, rng), train=True, rng=rng), tf(raw_sample(cfg, rng), train=True, rng=rng)]
    batch = tf.collate(items)
    got = record_expert_conditioning(model)
    out = model.compute_loss(batch, generator=torch.Generator().manual_seed(0))
    assert {"loss/act_point", "act_point/acc", "act_point/err"} <= set(out.metrics)
    assert out.loss > out.cfm, "the pointer's cross-entropy is part of the loss"
    n = cfg.flow.num_noise_samples
    assert torch.allclose(got["point"][:n], batch["point_uv"][0].expand(n, 2)), "teacher-forced on the label"
    out.loss.backward()
    assert model.backbone.point_head.query.weight.grad.abs().sum() > 0
    assert model.action_expert.point_embed.mlp[0].weight.grad.abs().sum() > 0


def test_pointer_learns_which_square_the_instruction_names():
    """A red and a blue square on a dark image; the instruction names one. The pointer must read the
    instruction (the query) as well as the image: picking the brighter token gets half of them.
    A 2-frame history (one video group), one noise sample per chunk and a stop once it has learnt keep this under a minute: the
    same model on 4 frames for a fixed 300 steps took 117 s here and over 300 s on CI."""
    cfg = _cfg(teacher_p=1.0)
    cfg.act_point.loss_weight = 1.0
    cfg.inputs.history_frames = 2
    cfg.flow.num_noise_samples = 1
    tf = default_transform(cfg)
    torch.manual_seed(0)
    model = build_model(cfg, seed=0).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    rng = np.random.default_rng(5)
    H, W = cfg.inputs.image_height, cfg.inputs.image_width
    rows, cols = model.point_grid
    ch, cw = H // rows, W // cols
    colours = {"red": (230, 30, 30), "blue": (30, 30, 230)}

    def sample():
        cells = rng.choice(rows * cols, size=2, replace=False)
        img = np.full((H, W, 3), 20, np.uint8)
        for (name, rgb), cell in zip(colours.items(), cells):
            r, c = divmod(int(cell), cols)
            img[r * ch:(r + 1) * ch, c * cw:(c + 1) * cw] = rgb
        pick = int(rng.integers(2))
        s = raw_sample(cfg, rng, cameras=("head",), raw_hw=(H, W), instruction=f"pick up the {list(colours)[pick]} cube")
        s["images"]["head"] = np.repeat(img[None], cfg.inputs.history_frames, axis=0)
        r, c = divmod(int(cells[pick]), cols)
        u, v, z = (c + 0.5) * cw - 0.5, (r + 0.5) * ch - 0.5, 0.5  # the pinhole of raw_sample: f = 100, centred
        s["act_point"] = np.array([(u - W / 2) * z / 100, (v - H / 2) * z / 100, z])
        return s

    acc = []
    for step in range(300):
        batch = tf.collate([tf(sample(), train=True, rng=rng) for _ in range(8)])
        out = model.compute_loss(batch, generator=torch.Generator().manual_seed(step))
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        acc.append(out.metrics["act_point/acc"])
        if len(acc) >= 50 and np.mean(acc[-30:]) > 0.95:
            break
    assert np.mean(acc[:20]) < 0.7, "at the start the pointer cannot tell the squares apart"
    assert np.mean(acc[-30:]) > 0.9, f"pointer accuracy {np.mean(acc[-30:]):.2f}"


def _fed_runtime(model, cfg, directory, rng, **kw):
    """A PolicyRuntime on a saved copy of ``model`` with 4 s of both cameras and an instruction."""
    from services.policy.model import save_checkpoint
    from services.policy.runtime import PolicyRuntime

    ck = save_checkpoint(directory, model, default_transform(cfg), include_world_model=False)
    now = {"t": 10.0}
    rt = PolicyRuntime(ck, robot_id="r", device="cpu", clock=lambda: now["t"], num_steps=2, **kw)
    K = np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])
    for i in range(40):
        now["t"] += 0.1
        for cam in ("head", "chest"):
            rt.observe_frame(cam, rng.integers(0, 255, (96, 128, 3), dtype=np.uint8), K, stamp_ns=i + 1)
    rt.set_instruction("pick up the cup")
    return rt, raw_sample(cfg, rng, training=False)["state_history"][-1]


def test_runtime_chunks_carry_the_point(tmp_path):
    from services.policy.protocol import InferenceRequest
    from shared.codec import decode, encode
    from shared.schemas import ActionChunk

    cfg = _cfg()
    rt, state = _fed_runtime(build_model(cfg, seed=0).eval(), cfg, tmp_path / "ck", np.random.default_rng(6))
    chunk = rt.infer(InferenceRequest(robot_id="r", step=0, state=state, delay=0, prefix=np.zeros((0, 48))))
    assert chunk.point is not None and all(0.0 <= x <= 1.0 for x in chunk.point)
    back = decode(encode(chunk), ActionChunk)
    assert back.point == pytest.approx(chunk.point)


def test_a_request_point_steers_the_chunk(tmp_path):
    from services.policy.protocol import InferenceRequest, RequestError

    with pytest.raises(RequestError, match="outside the image"):
        InferenceRequest(robot_id="r", step=0, state=np.zeros(48), point=(1.2, 0.5))
    req = InferenceRequest(robot_id="r", step=0, state=np.zeros(48), point=(0.25, 0.75))
    assert InferenceRequest.from_params(req.to_params()).point == (0.25, 0.75)

    rng = np.random.default_rng(7)
    chunks = {}
    for enabled in (True, False):
        cfg = _cfg(enabled=enabled)
        model = build_model(cfg, seed=0).eval()
        randomize_zero_init(model)
        if enabled:
            with torch.no_grad():
                model.action_expert.point_embed.mlp[-1].weight.normal_(0, 0.5)
        rt, state = _fed_runtime(model, cfg, tmp_path / f"ck{enabled}", rng, noise_scale=0.0)
        if not enabled:
            with pytest.raises(RequestError, match="no act point"):
                rt.infer(InferenceRequest(robot_id="r", step=0, state=state, point=(0.5, 0.5)))
            continue
        for p in ((0.1, 0.1), (0.9, 0.9)):
            chunks[p] = rt.infer(InferenceRequest(robot_id="r", step=0, state=state, point=p))
            assert chunks[p].point == pytest.approx(p)
    assert not np.allclose(chunks[(0.1, 0.1)].actions, chunks[(0.9, 0.9)].actions), "the point conditions the chunk"
