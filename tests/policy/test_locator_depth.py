"""A locator that reads the head camera's depth (act_point.locator_depth): the sensed depth reaches it
through the transform, the runtime and a saved checkpoint, and it learns the act point's depth from it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policy_helpers import act_point_config, raw_sample
from services.policy.model import load_checkpoint
from services.policy.model.locator import PointLocator, sensed_log_depth
from test_locator import _model

H, W = 32, 48


def test_a_depth_locator_reads_the_depth_image_and_refuses_to_go_without_one():
    loc = PointLocator(16, (H, W), (16, 16, 16), depth_input=True).eval()
    with torch.no_grad():
        for q in loc.parameters():  # FiLM and the head start at zero: make every path count
            q.copy_(torch.randn(q.shape, generator=torch.Generator().manual_seed(1)) * 0.3)
    img, text = torch.zeros(1, 3, H, W, dtype=torch.uint8), torch.zeros(1, 16)
    near, far = torch.full((1, H, W), 0.6), torch.full((1, H, W), 0.9)
    a, b = loc(img, text, near), loc(img, text, far)
    assert not torch.allclose(a.log_depth, b.log_depth), "the depth image changes what it gives"
    assert torch.allclose(loc(img, text, near[:, None]).log_depth, a.log_depth), "(B, 1, H, W) or (B, H, W)"
    unsensed = loc(img, text, torch.zeros(1, H, W))
    assert torch.isfinite(unsensed.log_depth).all(), "nothing sensed is an input too, not a NaN"
    with pytest.raises(ValueError, match="depth_input"):
        loc(img, text)
    with pytest.raises(ValueError, match="without depth_input"):
        PointLocator(16, (H, W), (16, 16, 16))(img, text, near)
    with pytest.raises(ValueError, match="is not"):
        loc(img, text, torch.full((1, H // 2, W // 2), 0.6))
    log_d, sensed = sensed_log_depth(torch.tensor([[[float("nan"), 30.0], [0.5, 1.0]]]), (2, 2))
    assert sensed.flatten().tolist() == [0.0, 0.0, 1.0, 1.0], "NaN and far readings are not sensed"
    assert log_d.flatten()[2].item() == pytest.approx(np.log(0.5))


def test_the_transform_writes_the_head_depth_only_for_a_depth_locator():
    cfg, tf, model = _model()
    i = cfg.inputs
    s = raw_sample(cfg, np.random.default_rng(0), training=False, raw_hw=(2 * i.image_height, 2 * i.image_width))
    s["depth"] = {"head": np.full((2 * i.image_height, 2 * i.image_width), 0.75, np.float32)}
    model.enable_locator()
    assert "head_depth" not in tf(s), "a colour-only locator reads no depth"
    with pytest.raises(ValueError, match="fresh=True"):
        model.enable_locator(depth=True)
    model.enable_locator(depth=True, fresh=True)
    assert model.locator.depth_input and tf.config.act_point.locator_depth
    out = tf(s)
    assert out["head_depth"].shape == (1, i.image_height, i.image_width)
    assert np.allclose(out["head_depth"], 0.75), "resized to the model's resolution"
    assert not tf({k: v for k, v in s.items() if k != "depth"})["head_depth"].any(), "no depth: nothing sensed"
    cfg2 = act_point_config(teacher_p=0.0, reach=True)
    cfg2.act_point.locator_depth = True
    with pytest.raises(ValueError, match="locator_depth"):
        cfg2.validate()


def test_the_runtime_gives_the_sensed_depth_to_the_locator_and_a_saved_checkpoint_keeps_it(tmp_path):
    from test_policy_act_point import _fed_runtime

    from services.policy.protocol import InferenceRequest

    cfg, tf, model = _model()
    model.enable_locator(depth=True, fresh=True)
    rt, state = _fed_runtime(model, model.config, tmp_path / "ck", np.random.default_rng(4))
    assert rt.wants_depth
    seen: list[torch.Tensor] = []
    forward = rt.model.locator.forward

    def spy(image, instruction, depth=None):
        seen.append(depth)
        return forward(image, instruction, depth)

    rt.model.locator.forward = spy
    rt.infer(InferenceRequest(robot_id="r", step=0, state=state))
    assert rt.counts["depth_missing"] == 1, "no depth frame yet: counted, the chunk still served"
    assert not seen[-1].any(), "nothing sensed"
    assert rt.observe_depth("head", np.full((96, 128), 0.7, np.float32))
    rt.infer(InferenceRequest(robot_id="r", step=8, state=state))
    i = model.config.inputs
    assert seen[-1].shape == (1, 1, i.image_height, i.image_width) and torch.allclose(seen[-1], torch.tensor(0.7)), "the sensed depth"
    assert rt.observe_depth("head", np.full((48, 64), 1100, np.uint16), encoding="depth16mm")
    rt.infer(InferenceRequest(robot_id="r", step=16, state=state))
    assert torch.allclose(seen[-1], torch.tensor(1.1)), "millimetre frames of any size are read as metres"
    rt.reset()
    assert rt._depth is None, "a reset forgets the depth frame"
    assert not rt.observe_depth("head", np.zeros((96, 128), np.float64)), "a float64 image is no depth32f frame"
    assert not rt.observe_depth("chest", np.zeros((96, 128), np.float32)), "only the head camera's depth is read"
    assert rt.rejects["bad_depth"] == 1
    ck = load_checkpoint(tmp_path / "ck")
    assert ck.config.act_point.locator_depth and ck.model.locator.depth_input, "the saved config rebuilds it"


def test_a_colour_only_runtime_ignores_depth_frames(tmp_path):
    from test_policy_act_point import _fed_runtime

    cfg, tf, model = _model()
    model.enable_locator()
    rt, _ = _fed_runtime(model, model.config, tmp_path / "ck", np.random.default_rng(4))
    assert not rt.wants_depth
    assert not rt.observe_depth("head", np.full((96, 128), 0.7, np.float32))
    assert rt.counts["depth_ignored"] == 1 and not rt.rejects


def test_a_depth_locator_learns_the_offset_to_the_act_point_from_the_sensed_surface():
    """The act point lies 3 cm behind the sensed surface of a square at a random depth: with the depth
    image a locator reads it to ~1-2 cm in a few hundred steps; from colour alone it is off by the spread
    of the depths (~8 cm)."""
    gen = torch.Generator().manual_seed(0)

    def scenes(n: int):
        img = torch.zeros(n, 3, H, W, dtype=torch.uint8)
        depth = torch.full((n, H, W), 1.0)
        uv, z = torch.zeros(n, 2), torch.zeros(n)
        for k in range(n):
            y, x = int(torch.randint(0, H - 8, (1,), generator=gen)), int(torch.randint(0, W - 8, (1,), generator=gen))
            img[k, 0, y:y + 8, x:x + 8] = 220
            surface = 0.6 + 0.3 * float(torch.rand(1, generator=gen))
            depth[k, y:y + 8, x:x + 8] = surface
            uv[k] = torch.tensor([(x + 4) / W, (y + 4) / H])
            z[k] = surface + 0.03
        return img, depth, uv, z

    text = torch.zeros(1, 16)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # 300 steps of Adam end 1.5-4 cm apart with 1 or 2 threads: pin the numerics
    try:
        errs = {use_depth: _fit_depth(scenes, text, use_depth) for use_depth in (True, False)}
    finally:
        torch.set_num_threads(threads)
    assert errs[True] < 0.025, errs
    assert errs[False] > 3 * errs[True], errs


def _fit_depth(scenes, text, use_depth: bool) -> float:
    """Median depth error (m) on 64 new scenes of a locator trained 300 steps on ``scenes``."""
    torch.manual_seed(0)
    loc = PointLocator(16, (H, W), (16, 16, 16), depth_input=use_depth)
    opt = torch.optim.Adam(loc.parameters(), lr=3e-3)
    for _ in range(300):
        img, depth, uv, z = scenes(32)
        out = loc(img, text.expand(32, -1), depth if use_depth else None)
        loss, _ = loc.loss(out, uv, z)
        opt.zero_grad()
        loss.backward()
        opt.step()
    img, depth, uv, z = scenes(64)
    with torch.no_grad():
        out = loc.eval()(img, text.expand(64, -1), depth if use_depth else None)
        return float((loc.log_depth_at(out, uv).exp() - z).abs().median())
