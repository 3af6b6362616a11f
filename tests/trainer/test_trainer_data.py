"""Streams, the mixture, sample assembly, bad input, worker loading and resumable stream state."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from services.trainer.data import (
    DataFeed,
    DatasetSpec,
    DatasetStream,
    Mixture,
    Stream,
    StreamSpec,
    build_datasets,
    mixture_probabilities,
)
from services.trainer.episodes import EpisodeEntry, SampleAssembler, ShardIndex, WarnOnce, index_shard, load_episode
from trainer_helpers import corrupt_copy, write_intervention_shard, write_shard_with_nan_actions, write_task_shard


def _spec(specs, tiny_cfg, **kw):
    from services.policy.model import default_transform

    base = dict(datasets=specs, model_cfg=tiny_cfg, transform=default_transform(tiny_cfg), seed=0, rank=0, world=1,
                streams=2, micro_batch=2, buffer_size=8, window=4, keep_prob=0.2, max_delay=0, partition_shards=True)
    base.update(kw)
    return StreamSpec(**base)


class _FakeSource:
    def __init__(self, d: int) -> None:
        self.d, self.n = d, 0

    def next(self):
        self.n += 1
        return (self.d, 0, 0, self.n, 0, 0), {}


def test_mixture_draws_in_proportion_to_w_sqrt_n():
    """Chi-square on 10,000 emitted samples against p_i ~ w_i sqrt(n_i)."""
    w, n = [1.0, 4.0, 10.0], [90_000, 10_000, 2_500]
    specs = [DatasetSpec(f"d{i}", wi, "all", [ShardIndex("x.tar", 0, 0, [EpisodeEntry("e", {}, ni, ni - 1)])])
             for i, (wi, ni) in enumerate(zip(w, n))]
    expected_p = np.array([wi * math.sqrt(ni) for wi, ni in zip(w, n)])
    expected_p /= expected_p.sum()
    assert np.allclose(mixture_probabilities(specs), expected_p)
    mix = Mixture([_FakeSource(i) for i in range(3)], expected_p, capacity=256, rng=np.random.default_rng(1))
    counts = np.bincount([mix.next()[0][0] for _ in range(10_000)], minlength=3)
    exp = expected_p * 10_000
    chi2 = float(((counts - exp) ** 2 / exp).sum())
    assert chi2 < 13.82, (counts, exp, chi2)  # df = 2, p = 0.001


def test_stream_visits_every_shard_in_random_order(specs, tiny_cfg):
    a = specs[0]
    st = DatasetStream(a, 0, list(range(len(a.shards))), SampleAssembler(tiny_cfg), seed=0, stream=0, window=2,
                       keep_prob=0.2, max_delay=0, warn=WarnOnce())
    while st.epoch < 2:
        st.next()
    assert set(st.visited) == set(range(len(a.shards)))
    assert all(v >= 2 for v in st.visited.values())
    perms = {tuple(st._perm(e)) for e in range(6)}
    assert len(perms) > 1  # a fresh shard order per pass


def test_keep_probability_is_about_a_fifth(specs, tiny_cfg):
    a = specs[0]
    st = DatasetStream(a, 0, list(range(len(a.shards))), SampleAssembler(tiny_cfg), seed=3, stream=0, window=1,
                       keep_prob=0.2, max_delay=0, warn=WarnOnce())
    emitted = 0
    while st.epoch < 6:
        st.next()
        emitted += 1
    anchors = 6 * a.shards[0].anchors * len(a.shards)
    assert 0.15 < emitted / anchors < 0.25


def test_shards_are_partitioned_over_global_streams(specs, tiny_cfg):
    sp = _spec(specs, tiny_cfg, streams=2, world=2, rank=1)
    parts = [sp.shards_for(g, 0) for g in range(4)]
    assert sorted(sum(parts, [])) == list(range(len(specs[0].shards)))  # 4 shards, 4 streams: one each
    assert sp.shards_for(0, 1) == [0, 1]  # dataset b has 2 < 4 shards: every stream reads all


def test_sample_matches_the_episode_format_training_view(specs, tiny_cfg):
    """Assembly + transform give the relative chunk of ``training_chunk`` and the camera-frame state."""
    from services.curation.episode_format import training_chunk
    from services.policy.model import NormStats, default_transform, history_indices, relative_camera_motion
    from shared.layout import change_frame

    sh = specs[1].shards[0]
    le = load_episode(sh.path, sh.episodes[0], tiny_cfg.inputs.cameras)
    asm = SampleAssembler(tiny_cfg)
    t = 45
    raw = asm.assemble(le, t, 0, 3)
    k, h = tiny_cfg.inputs.history_frames, tiny_cfg.inputs.chunk_horizon
    hist = history_indices(t, k, 1.0, 30.0)
    assert hist == [max(0, t - 30 * (k - 1 - i)) for i in range(k)]  # 1 FPS from 30 Hz, clamped at 0
    np.testing.assert_array_equal(raw["state_history"], le.ep.state[hist])
    assert raw["images"]["head"].shape == (k, 64, 64, 3) and "chest" not in raw["images"]
    np.testing.assert_array_equal(raw["images"]["head"][-1], le.frames["head"][t])
    np.testing.assert_array_equal(raw["future_images"]["head"], le.frames["head"][min(t + h - 1, len(le) - 1)])
    assert raw["action_mask"].sum() == len(le) - t and raw["delay"] == 3
    np.testing.assert_allclose(raw["camera_motion"]["head"],
                               relative_camera_motion(le.ep.T_c_w[t], le.ep.T_c_w[len(le) - 1]))
    tf = default_transform(tiny_cfg, NormStats.identity())
    out = tf(raw, train=False)
    s_t, rel = training_chunk(le.ep, t, h)
    valid = raw["action_mask"]
    np.testing.assert_allclose(out["actions"][valid], rel[valid], atol=1e-5)
    np.testing.assert_allclose(out["state_t"], change_frame(le.ep.state[t], le.ep.T_c_w[t]), atol=1e-6)
    assert out["delay"] == 3


def test_corrupt_and_truncated_shards_are_skipped(shard_sets, tmp_path):
    good = shard_sets["a"][:2]
    bad = [corrupt_copy(good[0], str(tmp_path / "garbage.tar")), corrupt_copy(good[1], str(tmp_path / "cut.tar"), "cut")]
    assert index_shard(bad[0]).error and index_shard(bad[1]).error
    warn = WarnOnce()
    from services.trainer.config import DatasetConfig

    specs = build_datasets([DatasetConfig("a", good + bad)], {"a": good + bad}, None, warn)
    assert [s.path for s in specs[0].shards] == good
    assert warn.counts["corrupt_shard"] == 2


def test_zero_frame_dataset_skipped_and_nothing_left_refused(shard_sets, tmp_path):
    from services.curation.episode_format import ShardWriter
    from services.trainer.config import DatasetConfig

    empty = tmp_path / "empty.tar"
    ShardWriter(str(empty)).close()
    warn = WarnOnce()
    specs = build_datasets([DatasetConfig("a", shard_sets["a"]), DatasetConfig("e", [str(empty)])],
                           {"a": shard_sets["a"], "e": [str(empty)]}, None, warn)
    assert [s.name for s in specs] == ["a"] and warn.counts["empty_dataset"] == 1
    with pytest.raises(ValueError, match="no dataset has usable frames"):
        build_datasets([DatasetConfig("e", [str(empty)])], {"e": [str(empty)]}, None, WarnOnce())


def test_nan_action_samples_are_skipped_and_counted(tmp_path, tiny_cfg):
    from services.trainer.config import DatasetConfig

    p = write_shard_with_nan_actions(str(tmp_path / "nan.tar"), frames=40, nan_frames=(20,))
    specs = build_datasets([DatasetConfig("n", [p])], {"n": [p]}, None)
    sp = _spec(specs, tiny_cfg, keep_prob=1.0, window=8, streams=1)
    s = Stream(sp, 0)
    for _ in range(20):
        out = s.produce()
        assert torch.isfinite(out["batch"]["actions"]).all()
    # anchors t in [20 - 31, 20] have the NaN action inside their chunk
    assert s.warn.counts["nan_sample"] > 0


def test_intervention_segments_only(tmp_path, tiny_cfg):
    from services.trainer.config import DatasetConfig

    p = write_intervention_shard(str(tmp_path / "dg.tar"), frames=40, segment=(10, 25))
    idx = index_shard(p, "intervention")
    assert idx.anchors == 15 and idx.frames == 40
    specs = build_datasets([DatasetConfig("dg", [p], segments="intervention")], {"dg": [p]}, None)
    assert specs[0].frames == 15
    sp = _spec(specs, tiny_cfg, keep_prob=1.0, window=4, streams=1)
    s = Stream(sp, 0)
    ts = [r[3] for _ in range(12) for r in s.produce()["refs"]]
    assert ts and all(10 <= t < 25 for t in ts)


def test_stream_state_resumes_the_same_batches(specs, tiny_cfg, vlm_dir):
    """A stream rebuilt from a saved state (buffer and window as references) continues identically."""
    import json

    from services.policy.model import default_transform
    from services.trainer.vlm import VLMEncoder, VLMSpec

    tf = default_transform(tiny_cfg)
    vlm = VLMSpec.from_dir(vlm_dir, 2, VLMEncoder(tiny_cfg, tf.tokenizer, 256))
    sp = _spec(specs, tiny_cfg, vlm=vlm, max_delay=5, digest=True)
    s = Stream(sp, 1)
    for _ in range(5):
        s.produce()
    st = json.loads(json.dumps(s.state_dict()))  # what the checkpoint stores
    a = [s.produce() for _ in range(3)]
    s2 = Stream(sp, 1)
    s2.load_state_dict(st)
    b = [s2.produce() for _ in range(3)]
    assert [x["digest"] for x in a] == [x["digest"] for x in b]
    for x, y in zip(a, b):
        assert x["refs"] == y["refs"]
        for k in x["vlm"]:
            assert torch.equal(x["vlm"][k], y["vlm"][k])


def test_round_robin_is_the_same_in_process_and_in_workers(specs, tiny_cfg):
    """Batches depend on (seed, streams), not on the number of worker processes; a feed resumes."""
    sp = _spec(specs, tiny_cfg, digest=True)
    inproc = DataFeed(sp, num_workers=0)
    seq = [inproc.next() for _ in range(6)]
    assert [x["stream"] for x in seq] == [0, 1, 0, 1, 0, 1]
    workers = DataFeed(sp, num_workers=2)
    try:
        assert [workers.next()["digest"] for _ in range(6)] == [x["digest"] for x in seq]
    finally:
        workers.close()
    # resume after 3 consumed batches: the 4th comes from stream 1
    head = DataFeed(sp, num_workers=0)
    for _ in range(3):
        head.next()
    resumed = DataFeed(sp, num_workers=0, state=copy.deepcopy(head.state_dict()))
    assert [resumed.next()["digest"] for _ in range(3)] == [x["digest"] for x in seq[3:]]


def test_unreadable_episodes_at_read_time_are_skipped(specs, tmp_path, tiny_cfg):
    """A shard that indexes fine but whose video does not decode: its dataset drops out, the run goes on."""
    from services.curation.episode_format import ShardWriter, episode_to_sample
    from services.trainer.config import DatasetConfig
    from services.trainer.synthetic import synthetic_episode

    members = episode_to_sample(synthetic_episode("badvid", 40, seed=3))
    members["rgb.mp4"] = b"\x00" * 1000
    p = str(tmp_path / "badvid.tar")
    with ShardWriter(p) as w:
        w.write_sample("badvid", members)
    good = specs[1].shards[0].path
    ds = build_datasets([DatasetConfig("good", [good]), DatasetConfig("bad", [p])], {"good": [good], "bad": [p]}, None)
    assert len(ds) == 2  # structurally fine: found only when read
    s = Stream(_spec(ds, tiny_cfg, streams=1), 0)
    for _ in range(8):
        s.produce()
    assert s.warn.counts["bad_video"] >= 1
    assert s.mixture.probs[1] == 0.0  # the unreadable dataset left the mixture


def test_robot_episodes_from_the_recorder_give_both_cameras(tmp_path, tiny_cfg):
    """Episodes written by the robot stack's recorder: chest camera members, intervention flags."""
    recorder = pytest.importorskip("services.teleop.recorder")
    from services.policy.model import NormStats, default_transform, relative_camera_motion
    from services.trainer.config import DatasetConfig
    from services.trainer.synthetic import synthetic_episode
    from shared.geometry import make_transform

    T = 40
    ep = synthetic_episode("robot_ep", T, seed=11)
    chest = synthetic_episode("chest", T, size=(80, 60), seed=12)
    offset = make_transform(None, np.array([0.0, 0.3, 0.1]))
    iv = np.zeros(T, bool)
    iv[5:20] = True
    rob = recorder.RobotEpisode(
        episode=ep, chest_rgb=chest.rgb, chest_depth=None, chest_T_c_w=np.stack([offset @ x for x in ep.T_c_w]),
        chest_K=chest.K, joint_position=np.zeros((T, 26)), joint_velocity=np.zeros((T, 26)),
        joint_target=np.zeros((T, 26)), command=ep.action, intervention=iv, mode=np.full(T, 2, np.uint8),
        robot={"task": "synthetic", "success": True})
    with recorder.RobotShardWriter(tmp_path / "robot", episodes_per_shard=4) as w:
        w.write(rob)
    shards = sorted(str(p) for p in (tmp_path / "robot").glob("*.tar"))
    assert shards
    specs = build_datasets([DatasetConfig("r", shards, segments="intervention")], {"r": shards}, None)
    assert specs[0].frames == 15
    sh = specs[0].shards[0]
    le = load_episode(sh.path, sh.episodes[0], tiny_cfg.inputs.cameras, "intervention")
    assert set(le.frames) == {"head", "chest"} and le.frames["chest"].shape[1:3] == (60, 80)
    raw = SampleAssembler(tiny_cfg).assemble(le, 10, 0, 2)
    assert set(raw["images"]) == {"head", "chest"}
    np.testing.assert_allclose(raw["camera_motion"]["chest"],
                               relative_camera_motion(le.T_c_w["chest"][10], le.T_c_w["chest"][39]))
    out = default_transform(tiny_cfg, NormStats.identity())(raw, train=False)
    assert out["camera_present"].tolist() == [True, True] and out["wm_camera_valid"].tolist() == [True, True]


def test_task_filter_and_task_balance(tmp_path, tiny_cfg):
    """A DAgger-like mixture: demos of two tasks (3:1 frames) + segments of task b only. With
    balance="task" both tasks get half of the draws, and inside b the two datasets split by
    w * sqrt(n); a tasks filter keeps only the named task's episodes."""
    from services.trainer.config import DatasetConfig

    demo = write_task_shard(tmp_path / "demo.tar", [("a", 60), ("a", 60), ("a", 60), ("b", 60)], 1)
    dag = write_task_shard(tmp_path / "dag.tar", [("b", 30), ("b", 31)], 2)
    ds = [DatasetConfig("robot", [demo], 1.0), DatasetConfig("dagger", [dag], 3.0)]
    paths = {"robot": [demo], "dagger": [dag]}

    plain = build_datasets(ds, paths, str(tmp_path / "idx"))
    assert [s.name for s in plain] == ["robot", "dagger"]
    p_plain = mixture_probabilities(plain)

    bal = build_datasets(ds, paths, str(tmp_path / "idx"), balance="task")
    names = [s.name for s in bal]
    assert names == ["robot/a", "robot/b", "dagger/b"]
    p = dict(zip(names, mixture_probabilities(bal)))
    assert p["robot/a"] == pytest.approx(0.5)
    assert p["robot/b"] + p["dagger/b"] == pytest.approx(0.5)
    n_rb, n_db = 60, 30 + 31
    assert p["dagger/b"] / p["robot/b"] == pytest.approx(3.0 * math.sqrt(n_db) / math.sqrt(n_rb))
    assert p["robot/a"] > p_plain[0] * 3 / 4  # task a no longer starved by the segments
    for s in bal:  # every per-task dataset holds only its task's episodes
        assert {e.task for sh in s.shards for e in sh.episodes} == {s.name.split("/")[1]}
    st = DatasetStream(bal[2], 2, [0], SampleAssembler(tiny_cfg), seed=0, stream=0, window=2, keep_prob=1.0,
                       max_delay=0, warn=WarnOnce())
    ref, _ = st.next()
    assert bal[2].shards[ref[1]].episodes[ref[2]].key.startswith("b-2")

    only_a = build_datasets([DatasetConfig("robot", [demo], 1.0, tasks=["a"])], {"robot": [demo]}, None)
    assert [e.task for sh in only_a[0].shards for e in sh.episodes] == ["a", "a", "a"]
    warn = WarnOnce()
    with pytest.raises(ValueError, match="no dataset has usable frames"):
        build_datasets([DatasetConfig("robot", [demo], 1.0, tasks=["zzz"])], {"robot": [demo]}, None, warn)
    assert warn.counts["empty_dataset"] == 1


def test_base_balance_keeps_the_demonstrations_task_shares(tmp_path):
    """balance="base": each task keeps its share of the first dataset's frames (here 3:1), the
    segments split only their own task's share, and a task the first dataset lacks is refused."""
    from services.trainer.config import ConfigError, DatasetConfig

    demo = write_task_shard(tmp_path / "demo.tar", [("a", 60), ("a", 60), ("a", 60), ("b", 60)], 1)
    dag = write_task_shard(tmp_path / "dag.tar", [("b", 30), ("b", 31)], 2)
    ds = [DatasetConfig("robot", [demo], 1.0), DatasetConfig("dagger", [dag], 3.0)]
    paths = {"robot": [demo], "dagger": [dag]}
    bal = build_datasets(ds, paths, str(tmp_path / "idx"), balance="base")
    p = dict(zip([s.name for s in bal], mixture_probabilities(bal)))
    assert set(p) == {"robot/a", "robot/b", "dagger/b"}
    assert p["robot/a"] == pytest.approx(0.75)  # what robot alone gives task a
    assert p["robot/b"] + p["dagger/b"] == pytest.approx(0.25)
    assert p["dagger/b"] / p["robot/b"] == pytest.approx(3.0 * math.sqrt(30 + 31) / math.sqrt(60))

    other = write_task_shard(tmp_path / "other.tar", [("c", 30)], 3)
    with pytest.raises(ConfigError, match=r"\['c'\] are not in the first dataset 'robot'"):
        build_datasets(ds + [DatasetConfig("new", [other], 1.0)], {**paths, "new": [other]}, None, balance="base")


def test_balance_is_validated():
    from services.trainer.config import ConfigError, load_config

    with pytest.raises(ConfigError, match="data.balance"):
        load_config(None, recipe="posttrain", overrides={"data.datasets": [{"name": "r", "shards": ["x.tar"]}],
                                                          "data.balance": "episode"})


def test_pointer_only_dataset_masks_every_chunk_step(shard_sets, tiny_cfg, tmp_path):
    """A dataset with ``action_loss: false`` reaches the batch with every action step masked (so
    L_CFM ignores it), while the other dataset keeps its chunk mask; the mixture table says which."""
    from services.trainer.config import DatasetConfig
    from services.trainer.data import mixture_table

    ds = [DatasetConfig("a", shard_sets["a"], 1.0), DatasetConfig("open", shard_sets["b"], 1.0, action_loss=False)]
    specs = build_datasets(ds, {"a": shard_sets["a"], "open": shard_sets["b"]}, str(tmp_path / "index"))
    assert [s.action_loss for s in specs] == [True, False]
    assert [r["action_loss"] for r in mixture_table(specs)] == [True, False]
    s = Stream(_spec(specs, tiny_cfg, keep_prob=1.0, streams=1, micro_batch=4), 0)
    seen = {0: 0, 1: 0}
    for _ in range(8):
        out = s.produce()
        mask = out["batch"]["action_mask"]
        for row, ref in enumerate(out["refs"]):
            seen[ref[0]] += 1
            if ref[0] == 1:
                assert not mask[row].any()
            else:
                assert mask[row].any()
    assert seen[0] > 0 and seen[1] > 0


def test_config_refuses_a_mixture_without_action_loss(shard_sets, tmp_path):
    from services.trainer.config import ConfigError, load_config

    ov = {"run_dir": str(tmp_path / "r"),
          "data.datasets": [{"name": "a", "shards": shard_sets["a"], "action_loss": False}]}
    with pytest.raises(ConfigError, match="nothing would train the actions"):
        load_config(None, recipe="posttrain", overrides=ov)
