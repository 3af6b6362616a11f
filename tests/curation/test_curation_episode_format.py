"""Episode format: shards written atomically, read back with the webdataset library."""

from __future__ import annotations

import os

import numpy as np
import pytest
import webdataset as wds

from shared.geometry import axis_angle_to_matrix, make_transform
from shared.layout import to_absolute, change_frame
from services.curation import episode_format as ef
from services.curation.motion import actions_from_states


def make_episode(key: str = "ds_clip_s000", T: int = 12, rgb: bool = True, seed: int = 0) -> ef.Episode:
    rng = np.random.default_rng(seed)
    T_c_w = np.stack([make_transform(axis_angle_to_matrix([0, 1, 0], 0.01 * t), [0.001 * t, 0, 0]) for t in range(T)])
    state = np.zeros((T, 48))
    for o in (0, 24):
        R = axis_angle_to_matrix(rng.normal(size=3), 0.3)
        state[:, o:o + 3] = rng.normal(size=3) * 0.1 + [0, 0.1, 0.4]
        state[:, o + 3:o + 9] = np.concatenate([R[:, 0], R[:, 1]])
        state[:, o + 9:o + 24] = rng.normal(size=15) * 0.05
    state[:, 0] += np.linspace(0, 0.05, T)
    frames = rng.integers(0, 255, (T, 48, 64, 3), dtype=np.uint8) if rgb else None
    return ef.Episode(key=key, K=np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]), T_c_w=T_c_w, state=state,
                      action=actions_from_states(state), hand_valid=np.ones((T, 2), bool),
                      timestamps_ns=(np.arange(T) * 1e9 / 30).astype(np.int64), fps=30.0,
                      instructions=["Open the box."], instruction_source="job",
                      source={"dataset": "ds", "path": "/x.mp4"}, provenance={"pipeline": "t"},
                      quality={"camera": {"cam_rot_extent": 1.0}}, rgb=frames)


def test_make_key_has_no_dots():
    assert ef.make_key("ego.dex", "clip.0.mp4", "s000") == "ego-dex_clip-0-mp4_s000"
    assert "." not in ef.make_key("a.b.c")


def test_roundtrip_through_webdataset(tmp_path):
    eps = [make_episode(f"ds_clip{i}_s000", T=10 + i, seed=i) for i in range(3)]
    shard = str(tmp_path / "ds-000000.tar")
    keys = ef.write_shard(shard, eps)
    assert keys == [e.key for e in eps]
    assert os.listdir(tmp_path) == ["ds-000000.tar"]  # no temporary left behind
    got = [ef.from_webdataset(s, decode_rgb=True) for s in wds.WebDataset(shard, shardshuffle=False)]
    assert [g.key for g in got] == keys
    for a, b in zip(eps, got):
        np.testing.assert_allclose(b.state, a.state, atol=1e-6)
        np.testing.assert_allclose(b.action, a.action, atol=1e-6)
        np.testing.assert_allclose(b.T_c_w, a.T_c_w)
        np.testing.assert_allclose(b.K, a.K)
        assert b.instructions == a.instructions and b.instruction_source == "job"
        assert b.rgb.shape == a.rgb.shape  # lossy video: shape and rough content
        assert np.abs(b.rgb.astype(int) - a.rgb.astype(int)).mean() < 60
        assert b.quality == a.quality and b.source == a.source
    # our own reader agrees
    assert [e.key for e in ef.read_shard(shard)] == keys


def test_webdataset_sees_the_fields_as_extensions(tmp_path):
    shard = str(tmp_path / "a.tar")
    ef.write_shard(shard, [make_episode()])
    s = next(iter(wds.WebDataset(shard, shardshuffle=False)))
    assert s["__key__"] == "ds_clip_s000"
    assert {"meta.json", "state.npy", "action.npy", "t_c_w.npy", "intrinsics.npy", "hand_valid.npy",
            "timestamps.npy", "rgb.mp4"} <= set(s)
    # the standard decoders work too
    d = next(iter(wds.WebDataset(shard, shardshuffle=False).decode()))
    assert d["state.npy"].shape == (12, 48) and d["meta.json"]["num_frames"] == 12


def test_failed_write_leaves_nothing(tmp_path):
    shard = str(tmp_path / "b.tar")
    bad = make_episode()
    bad.state[3, 5] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        ef.write_shard(shard, [make_episode("ok"), bad])
    assert os.listdir(tmp_path) == []


def test_rewrite_replaces_atomically(tmp_path):
    shard = str(tmp_path / "c.tar")
    ef.write_shard(shard, [make_episode("one")])
    ef.write_shard(shard, [make_episode("two")])  # a retried unit rewrites the same name
    assert [k for k, _ in ef.iter_samples(shard)] == ["two"]


def test_validation_rejects_bad_shapes_and_keys():
    e = make_episode()
    e.key = "has.dot"
    with pytest.raises(ValueError, match="dot"):
        e.validate()
    e = make_episode()
    e.action = e.action[:-1]
    with pytest.raises(ValueError, match="action"):
        e.validate()
    with pytest.raises(ValueError, match="duplicate"):
        with ef.ShardWriter("/tmp/never-written-curation.tar") as w:
            w.write(make_episode("k"))
            w.write(make_episode("k"))
    assert not os.path.exists("/tmp/never-written-curation.tar")


def test_training_chunk_is_relative_to_the_current_camera_state():
    ep = make_episode(T=40, rgb=False)
    s_t, rel = ef.training_chunk(ep, 5, h=32)
    assert rel.shape == (32, 48)
    np.testing.assert_allclose(to_absolute(s_t, rel), change_frame(ep.state[6:38], ep.T_c_w[5]), atol=1e-9)
    _, rel_end = ef.training_chunk(ep, 39, h=4)  # past the end: the last state repeats
    np.testing.assert_allclose(rel_end[:, 9:24], 0, atol=1e-12)


def test_mp4_encode_decode():
    frames = np.random.default_rng(0).integers(0, 255, (5, 32, 48, 3), dtype=np.uint8)
    out = ef.decode_mp4(ef.encode_mp4(frames, 30.0))
    assert out.shape == frames.shape
