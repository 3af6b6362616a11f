"""Percentile normalisation from a random subset: 1st/99th percentiles -> -1/1, wrist rotations untouched."""

from __future__ import annotations

import numpy as np

from services.trainer.normstats import compute_from_datasets, load_norm_stats, sample_norm_arrays, save_norm_stats
from shared.layout import ROTATION_MASK


def test_percentiles_map_to_minus_one_and_one(specs, tiny_cfg, tmp_path):
    s, a = sample_norm_arrays(specs, tiny_cfg, 400, seed=0)
    stats = compute_from_datasets(specs, tiny_cfg, 400, seed=0)
    np.testing.assert_allclose(stats.action_q01, np.percentile(a, 1, axis=0))
    np.testing.assert_allclose(stats.state_q99, np.percentile(s, 99, axis=0))
    q01, q99 = stats.action_q01, stats.action_q99
    lo, hi = stats.normalize_action(q01[None])[0], stats.normalize_action(q99[None])[0]
    moving = ~ROTATION_MASK & (q99 - q01 > 1e-6)
    np.testing.assert_allclose(lo[moving], -1.0, atol=1e-9)
    np.testing.assert_allclose(hi[moving], 1.0, atol=1e-9)
    # wrist rotations (6D) pass through unchanged
    np.testing.assert_array_equal(lo[ROTATION_MASK], q01[ROTATION_MASK])
    x = a[:50]
    np.testing.assert_array_equal(stats.normalize_action(x)[:, ROTATION_MASK], x[:, ROTATION_MASK])
    # about 98 % of the subset lies inside [-1, 1] per normalised dimension
    inside = np.abs(stats.normalize_action(a)[:, moving]) <= 1.0 + 1e-9
    assert 0.96 < inside.mean() < 0.995
    p = save_norm_stats(stats, tmp_path / "norm_stats.json", {"samples": 400})
    back = load_norm_stats(p)
    np.testing.assert_array_equal(back.action_q99, stats.action_q99)


def test_subset_is_random_but_seeded(specs, tiny_cfg):
    a1 = sample_norm_arrays(specs, tiny_cfg, 100, seed=1)[1]
    a2 = sample_norm_arrays(specs, tiny_cfg, 100, seed=1)[1]
    a3 = sample_norm_arrays(specs, tiny_cfg, 100, seed=2)[1]
    np.testing.assert_array_equal(a1, a2)
    assert a1.shape != a3.shape or not np.array_equal(a1, a3)


def test_stats_are_those_the_transform_applies(specs, tiny_cfg):
    """The percentiles are of exactly the quantities the transform normalises (camera frame, relative)."""
    from services.policy.model import EgoSteerTransform
    from services.policy.model.tokenizer import train_tiny_tokenizer
    from services.trainer.episodes import SampleAssembler, load_episode

    stats = compute_from_datasets(specs, tiny_cfg, 2000, seed=0)
    tf = EgoSteerTransform(tiny_cfg, train_tiny_tokenizer(), stats)
    asm = SampleAssembler(tiny_cfg)
    acts = []
    for spec in specs:
        for sh in spec.shards:
            for e in sh.episodes:
                le = load_episode(sh.path, e, tiny_cfg.inputs.cameras)
                for t in le.anchors[::3]:
                    out = tf(asm.assemble(le, int(t), 0, 0), train=False)
                    acts.append(out["actions"][out["action_mask"]])
    a = np.concatenate(acts)[:, ~ROTATION_MASK]
    assert 0.9 < (np.abs(a) <= 1.0).mean() < 1.0
