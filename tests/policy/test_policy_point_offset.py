"""The pointer's sub-cell offset (config ``act_point.offset``): the best cell's centre plus a regressed offset."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policy_helpers import act_point_config, raw_sample
from services.policy.model import build_model, get_config
from services.policy.model.preprocess import default_transform


def _cfg(offset: bool = True):
    cfg = act_point_config(teacher_p=1.0, reach=True)
    cfg.act_point.offset = offset
    return cfg.validate()


def _labelled(cfg, rng, xyz=(0.05, -0.02, 0.5)) -> dict:
    s = raw_sample(cfg, rng, cameras=("head",))
    s["act_point"] = np.array(xyz)
    return s


def test_without_the_offset_head_nothing_changes():
    cfg = _cfg(offset=False)
    model = build_model(cfg, seed=0)
    assert model.point_offset is None
    assert not any(k.startswith("point_offset.") for k in model.state_dict())


def test_the_estimate_is_the_best_cells_centre_plus_its_offset():
    cfg = _cfg()
    tf = default_transform(cfg)
    model = build_model(cfg, seed=0).eval()
    rng = np.random.default_rng(0)
    batch = tf.collate([tf(raw_sample(cfg, rng, training=False))])
    with torch.no_grad():
        kv = model.encode(batch)
        logits, est0, _ = model._pointer(kv, batch)
        best = logits.argmax(1)
        np.testing.assert_allclose(est0.numpy(), model.cell_centres(best).numpy(), atol=1e-6,
                                   err_msg="a fresh offset head is zero: the best cell's centre")
        model.point_offset.bias.copy_(torch.tensor([0.25, -0.4]))
        _, est, _ = model._pointer(kv, batch)
    rows, cols = model.point_grid
    np.testing.assert_allclose((est - est0).numpy()[0], [0.25 / cols, -0.4 / rows], atol=1e-6)
    # the chunk is conditioned on the refined point
    out = model.sample_actions(batch, noise=torch.zeros(1, 32, 48))
    np.testing.assert_allclose(out.point.numpy(), est.numpy(), atol=1e-6)


def test_the_offset_head_learns_where_in_the_cell_the_label_lies():
    cfg = _cfg()
    tf = default_transform(cfg)
    torch.manual_seed(0)
    model = build_model(cfg, seed=0).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    rng = np.random.default_rng(4)
    first = tf(_labelled(cfg, rng), train=True, rng=rng)
    rows, cols = model.point_grid
    uv = first["point_uv"]
    cell = np.floor(uv * [cols, rows])
    want = uv * [cols, rows] - (cell + 0.5)  # cell units, in [-0.5, 0.5)
    assert np.abs(want).max() > 0.1, "the label should not sit at a cell centre for this test to mean anything"
    losses = []
    for step in range(60):
        batch = tf.collate([tf(_labelled(cfg, rng), train=True, rng=rng) for _ in range(4)])
        out = model.compute_loss(batch, generator=torch.Generator().manual_seed(step))
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        losses.append(out.metrics["loss/act_offset"])
    assert np.mean(losses[-10:]) < 0.3 * np.mean(losses[:5]), f"offset L1 {losses[:5]} -> {losses[-10:]}"
    model.eval()
    batch = tf.collate([tf(_labelled(cfg, rng), train=True, rng=rng)])
    with torch.no_grad():
        kv = model.encode(batch)
        logits, est, _ = model._pointer(kv, batch)
    assert int(logits.argmax(1)) == int(cell[1] * cols + cell[0]), "the pointer learned the labelled cell"
    err = np.abs(est[0].numpy() - uv) * [cols, rows]
    assert err.max() < 0.5 * np.abs(want).max(), f"refined {err} cells off, the centre {np.abs(want)}"


def test_the_depth_is_read_at_the_refined_point():
    cfg = _cfg()
    cfg.act_point.depth_slope = True
    cfg.validate()
    model = build_model(cfg, seed=0).eval()
    rows, cols = model.point_grid
    log_depth = torch.zeros(1, rows * cols)
    log_depth[0, 5] = 0.1
    slope = torch.zeros(1, rows * cols, 2)
    slope[0, 5] = torch.tensor([0.2, -0.4])
    centre = model.cell_centres(torch.tensor([5]))
    uv = centre + torch.tensor([[0.25 / cols, 0.5 / rows]]) * 0.9  # 0.225 and 0.45 of a cell off the centre
    got = model.point_log_depth(uv, log_depth, slope)
    np.testing.assert_allclose(got.numpy(), [0.1 + 0.2 * 0.225 - 0.4 * 0.45], atol=1e-5)
    np.testing.assert_allclose(model.point_log_depth(uv, log_depth).numpy(), [0.1], atol=1e-6)


def test_the_refinements_need_what_they_refine():
    offset_alone = get_config("egosteer-tiny")
    offset_alone.act_point.offset = True
    slope_without_offset = act_point_config(teacher_p=1.0, reach=True)
    slope_without_offset.act_point.depth_slope = True
    for cfg, match in ((offset_alone, "act_point.enabled"), (slope_without_offset, "depth_slope")):
        with pytest.raises(ValueError, match=match):
            cfg.validate()


def _plane_label(cfg, rng, cell_uv0, cell_size) -> dict:
    """A labelled sample whose act point lies somewhere in one cell, at a depth that grows down the
    image (as the table does under a camera looking down on it): 10 cm across the cell."""
    s = raw_sample(cfg, rng, cameras=("head",))
    uv = cell_uv0 + rng.uniform(0.05, 0.95, 2) * cell_size
    z = 0.6 + 0.1 * (uv[1] - cell_uv0[1]) / cell_size[1]
    K = s["intrinsics"]["head"]
    px = uv * [128, 96] - 0.5
    s["act_point"] = np.array([(px[0] - K[0, 2]) / K[0, 0] * z, (px[1] - K[1, 2]) / K[1, 1] * z, z])
    return s


@pytest.mark.parametrize("seed", [0])
def test_the_depth_slope_learns_the_depth_across_a_cell(seed):
    losses = {}
    for slope_on in (False, True):
        cfg = _cfg()
        cfg.act_point.depth_slope = slope_on
        cfg.validate()
        tf = default_transform(cfg)
        torch.manual_seed(seed)
        model = build_model(cfg, seed=seed).train()
        with torch.no_grad():  # start both at the mean depth: what is left to learn is the slope
            model.point_depth.weight.zero_()
            model.point_depth.bias.fill_(float(np.log(0.65)))
        opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
        rng = np.random.default_rng(seed)
        rows, cols = model.point_grid
        size = np.array([1.0 / cols, 1.0 / rows])
        cell0 = np.array([cols // 2, rows // 2]) * size
        hist = []
        for step in range(80):
            batch = tf.collate([tf(_plane_label(cfg, rng, cell0, size), train=True, rng=rng) for _ in range(4)])
            out = model.compute_loss(batch, generator=torch.Generator().manual_seed(step))
            opt.zero_grad()
            out.loss.backward()
            opt.step()
            hist.append(out.metrics["loss/act_depth"])
        losses[slope_on] = float(np.mean(hist[-15:]))
    # without the slope the best a cell can do is the median depth (mean |error| ~ 1/4 of the 0.15 log
    # range); with it, the label's place in the cell explains the depth
    assert losses[True] < 0.6 * losses[False], losses
