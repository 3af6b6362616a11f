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


def test_the_offset_head_needs_the_act_point():
    cfg = get_config("egosteer-tiny")
    cfg.act_point.offset = True
    with pytest.raises(ValueError, match="act_point.enabled"):
        cfg.validate()
