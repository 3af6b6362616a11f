"""The point locator (act_point.locator): a convolutional network that finds the instructed object in the
head frame and gives the reach its point and depth."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policy_helpers import act_point_config, randomize_zero_init, raw_sample, record_expert_conditioning
from services.policy.model import build_model, load_checkpoint, save_checkpoint
from services.policy.model.locator import LOCATOR_STRIDE, PointLocator
from services.policy.model.preprocess import default_transform

H, W = 32, 48  # a 8 x 12 cell grid


def _scenes(n: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """n frames with a red and a blue 4x4 square at random places: (uint8 images, centres of red, of
    blue as normalised (u, v), depth of red, of blue: 0.5 m + the square's image row)."""
    img = torch.zeros(n, 3, H, W, dtype=torch.uint8)
    centres = [torch.zeros(n, 2), torch.zeros(n, 2)]
    for i in range(n):
        while True:
            ys = torch.randint(0, H - 4, (2,), generator=gen)
            xs = torch.randint(0, W - 4, (2,), generator=gen)
            if abs(int(ys[0]) - int(ys[1])) >= 5 or abs(int(xs[0]) - int(xs[1])) >= 5:
                break
        for k, channel in enumerate((0, 2)):
            y, x = int(ys[k]), int(xs[k])
            img[i, channel, y:y + 4, x:x + 4] = 220
            centres[k][i] = torch.tensor([(x + 2) / W, (y + 2) / H])
    depth = [0.5 + c[:, 1] for c in centres]
    return img, centres[0], centres[1], depth[0], depth[1]


def test_the_locator_learns_to_find_the_instructed_object_to_a_pixel():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    loc = PointLocator(text_dim=8, image_hw=(H, W), channels=(16, 16, 16), text_features=8)
    words = torch.eye(8)[:2]  # "red", "blue"
    opt = torch.optim.AdamW(loc.parameters(), lr=3e-3)
    for _ in range(400):
        img, red, blue, z_red, z_blue = _scenes(32, gen)
        which = torch.randint(0, 2, (32,), generator=gen)
        uv = torch.where(which[:, None] == 0, red, blue)
        z = torch.where(which == 0, z_red, z_blue)
        loss, _ = loc.loss(loc(img, words[which]), uv, z)
        opt.zero_grad()
        loss.backward()
        opt.step()
    loc.eval()
    img, red, blue, z_red, _ = _scenes(64, gen)
    with torch.no_grad():
        out_red = loc(img, words[[0] * 64])
        out_blue = loc(img, words[[1] * 64])
    px = torch.tensor([W, H])
    err_red = ((loc.point(out_red) - red) * px).norm(dim=1)
    err_blue = ((loc.point(out_blue) - blue) * px).norm(dim=1)
    assert float(err_red.median()) < 1.5 and float(err_blue.median()) < 1.5, (err_red.median(), err_blue.median())
    assert float((err_red < 3).float().mean()) > 0.9, "the instruction picks the object: red when asked for red"
    depth = loc.log_depth_at(out_red, red).exp()
    assert float((depth - z_red).abs().median()) < 0.05, "and its depth where it points"


def test_cells_and_points_are_consistent():
    loc = PointLocator(text_dim=4, image_hw=(H, W))
    assert loc.grid == (H // LOCATOR_STRIDE, W // LOCATOR_STRIDE)
    cells = torch.arange(loc.grid[0] * loc.grid[1])
    assert torch.equal(loc.cell_of(loc.cell_centres(cells)), cells)
    with pytest.raises(ValueError, match="divisible"):
        PointLocator(text_dim=4, image_hw=(30, 48))
    with pytest.raises(ValueError, match="configured"):
        loc(torch.zeros(1, 3, 64, 64, dtype=torch.uint8), torch.zeros(1, 4))


def test_a_track_keeps_the_point_near_the_previous_one():
    from services.policy.model.locator import LocatorOutput

    loc = PointLocator(text_dim=4, image_hw=(H, W))
    n = loc.grid[0] * loc.grid[1]
    far, near = 0, n - 1  # opposite corners: the best cell, and a look-alike scoring a little lower
    logits = torch.full((3, n), -10.0)
    logits[:, far], logits[:, near] = 5.0, 4.0
    out = LocatorOutput(logits=logits, offset=torch.zeros(3, n, 2), log_depth=torch.zeros(3, n))
    centres = loc.cell_centres(torch.tensor([far, near]))
    assert torch.allclose(loc.point(out), centres[[0, 0, 0]]), "without a hint the best cell wins"
    by_near = centres[1] + torch.tensor([2.0 / W, 1.0 / H])  # two pixels right, one down of the look-alike
    hint = torch.stack([by_near, by_near, torch.tensor([float("nan")] * 2)])
    got = loc.point(out, hint, track_px=8.0)
    assert torch.allclose(got[:2], centres[[1, 1]]), "the point follows the previous frame's"
    assert torch.allclose(got[2], centres[0]), "a row without a hint chooses afresh"
    assert torch.allclose(loc.point(out, hint, track_px=0.0), centres[[0, 0, 0]]), "track 0: no track"
    cfg = act_point_config(reach=True)
    cfg.act_point.locator_track_px = -1.0
    with pytest.raises(ValueError, match="locator_track_px"):
        cfg.validate()


def test_the_runtime_tracks_the_locators_point_within_an_episode(tmp_path):
    from test_policy_act_point import _fed_runtime

    from services.policy.protocol import InferenceRequest

    cfg, _, model = _model()
    model.enable_locator()
    model.config.act_point.locator_track_px = 6.0
    rt, state = _fed_runtime(model, model.config, tmp_path / "ck", np.random.default_rng(4))
    seen: list = []
    sample = rt.model.sample_actions

    def spy(batch, **kw):
        seen.append(kw.get("point_hint"))
        return sample(batch, **kw)

    rt.model.sample_actions = spy
    first = rt.infer(InferenceRequest(robot_id="r", step=0, state=state))
    rt.infer(InferenceRequest(robot_id="r", step=8, state=state))
    assert seen[0] is None, "the first chunk of an episode chooses afresh"
    assert torch.allclose(seen[1], torch.tensor([first.point])), "the next one follows the first's point"
    rt.set_instruction("pick up the red cup")
    third = rt.infer(InferenceRequest(robot_id="r", step=16, state=state))
    assert seen[2] is None, "a new instruction names another object: no track"
    rt.infer(InferenceRequest(robot_id="r", step=24, state=state, point=(0.2, 0.3)))
    rt.infer(InferenceRequest(robot_id="r", step=32, state=state))
    assert torch.allclose(seen[4], torch.tensor([third.point])), "a given point is not the locator's: not tracked"
    rt.reset()
    assert rt._point_hint("pick up the red cup") is None, "a reset forgets the track"


def _model():
    cfg = act_point_config(teacher_p=0.0, reach=True)
    model = build_model(cfg, seed=0).eval()
    randomize_zero_init(model)
    return cfg, default_transform(cfg), model


def test_the_transform_writes_the_current_head_frame_only_for_a_locator():
    cfg, tf, model = _model()
    rng = np.random.default_rng(0)
    s = raw_sample(cfg, rng, training=False, raw_hw=(cfg.inputs.image_height, cfg.inputs.image_width))
    assert "head_image" not in tf(s)
    model.enable_locator()
    assert tf.config.act_point.locator, "the transform shares the model's config"
    out = tf(s)
    assert out["head_image"].shape == (3, cfg.inputs.image_height, cfg.inputs.image_width)
    assert np.array_equal(out["head_image"], s["images"]["head"][-1].transpose(2, 0, 1)), "the current frame"
    no_head = tf(dict(s, images={"chest": s["images"]["chest"]}, intrinsics={"chest": s["intrinsics"]["chest"]}))
    assert not no_head["head_image"].any()


def test_the_chunk_is_conditioned_on_the_locators_point_and_depth(tmp_path):
    cfg, tf, model = _model()
    model.enable_locator()
    with torch.no_grad():  # a locator whose answer differs from the pointer's
        for p in model.locator.head.parameters():
            p.copy_(torch.randn(p.shape, generator=torch.Generator().manual_seed(3)))
    rng = np.random.default_rng(1)
    batch = tf.collate([tf(raw_sample(cfg, rng, training=False))])
    noise = torch.randn(1, 32, 48, generator=torch.Generator().manual_seed(0))
    out = model.sample_actions(batch, noise=noise)
    want, depth, _ = model.located_point(batch)
    assert torch.allclose(out.point, want)
    kv = model.encode(batch)
    assert not torch.allclose(out.point, model.act_point(kv, batch)[1]), "not the backbone's pointer"
    # a given point (the oracle pixel) keeps the locator's depth there: the expert's reach is built from it
    got = record_expert_conditioning(model)
    given = torch.tensor([[0.3, 0.6]])
    a = model.sample_actions(batch, noise=noise, point=given)
    assert torch.allclose(a.point, given) and torch.allclose(got["point"], given)
    depth = model.located_point(batch, given)[1]
    assert torch.allclose(got["reach"], model._reach_at(given, depth, batch))
    reach_a = got["reach"]
    with torch.no_grad():
        model.locator.head.bias[3] += 0.5  # every cell 65 % deeper
    b = model.sample_actions(batch, noise=noise, point=given)
    assert not torch.allclose(got["reach"], reach_a, atol=1e-4), "the reach reads the locator's depth"
    ck = load_checkpoint(save_checkpoint(tmp_path / "ck", model, tf, include_world_model=False))
    assert ck.config.act_point.locator and ck.model.locator is not None
    again = ck.model.sample_actions(ck.transform.collate([ck.transform(raw_sample(cfg, np.random.default_rng(1), training=False))]),
                                    noise=noise, point=given)
    assert torch.allclose(again.actions, b.actions, atol=1e-5), "saved and loaded with its weights"


def test_training_adds_the_locators_loss_and_conditions_on_its_point():
    cfg, tf, model = _model()
    model.enable_locator()
    model.train()
    rng = np.random.default_rng(2)
    s = raw_sample(cfg, rng)
    s["act_point"] = np.array([0.05, -0.02, 0.5])
    batch = tf.collate([tf(s, train=True, rng=rng)])
    kv = model.encode(batch)
    point, reach, loss, metrics = model._training_point(kv, batch, torch.Generator().manual_seed(0))
    assert {"loss/locator", "loss/locator_depth", "locator/err_px"} <= set(metrics)
    assert torch.allclose(point, model.located_point(batch)[0]), "teacher_p 0: the locator's own point"
    loss.backward()
    assert model.locator.head.weight.grad is not None and model.locator.head.weight.grad.abs().sum() > 0


def test_a_locator_needs_the_reach():
    cfg = act_point_config(reach=False)
    cfg.act_point.locator = True
    with pytest.raises(ValueError, match="act_point.reach"):
        cfg.validate()
    cfg = act_point_config(reach=True)
    cfg.act_point.locator = True
    cfg.act_point.locator_channels = (16, 20, 24)
    with pytest.raises(ValueError, match="multiple of 8"):
        cfg.validate()


def test_the_lowdim_benchmark_reads_the_locators_point_where_the_expert_would():
    """``benchmarks/lowdim_ceiling.py --point locator`` gives its MLP the locator's point at the
    locator's depth, following the runtime's track hint: the same reach the action expert reads."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    from lowdim_ceiling import located_xyz

    from services.policy.model.reach import reach_features

    cfg, tf, model = _model()
    with pytest.raises(SystemExit, match="needs a checkpoint with a locator"):
        located_xyz(model, {}, None)
    model.enable_locator()
    model.config.act_point.locator_track_px = 8.0
    with torch.no_grad():
        for p in model.locator.head.parameters():
            p.copy_(torch.randn(p.shape, generator=torch.Generator().manual_seed(5)))
    batch = tf.collate([tf(raw_sample(cfg, np.random.default_rng(2), training=False))])
    ap, points = model.config.act_point, []
    for hint in (None, torch.tensor([[0.4, 0.55]])):
        xyz, uv = located_xyz(model, batch, hint)
        want, depth, _ = model.located_point(batch, None, model.instruction_features(batch), hint)
        assert torch.allclose(uv, want)
        assert torch.allclose(reach_features(xyz, batch["state_t"], ap.reach_scale_m, ap.reach_site),
                              model._reach_at(want, depth, batch), atol=1e-5)
        points.append(uv)
    assert not torch.allclose(*points), "the track hint moves the point (it reaches the locator)"
