"""A recorded episode reads back with the webdataset library and as a LeRobot v3.0 dataset."""

import json

import numpy as np
import pytest

from services.teleop.recorder import EpisodeRecorder, RobotShardWriter, read_robot_shard
from services.teleop.stack import RobotStack


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("robot")
    st = RobotStack(image_size=(160, 120))
    eps = []
    with RobotShardWriter(out, "t", episodes_per_shard=8) as w:
        for seed in (0, 1):
            rec = EpisodeRecorder()
            r = st.run_episode("press_button", seed, recorder=rec)
            assert r.success
            w.write(r.episode)
            eps.append(r.episode)
    return w.shards, eps


def test_episode_has_every_stream_at_30hz(recorded):
    shards, eps = recorded
    ep = eps[0]
    T = len(ep.episode)
    assert T > 30
    dt = np.diff(ep.episode.timestamps_ns) / 1e9
    assert np.all(np.abs(dt - 1 / 30) < 0.011), "30 Hz on the 100 Hz control clock"
    assert ep.episode.rgb.shape == (T, 120, 160, 3) and ep.chest_rgb.shape == (T, 120, 160, 3)
    assert ep.episode.depth.shape == (T, 120, 160) and ep.chest_depth.shape == (T, 120, 160)
    assert ep.episode.T_c_w.shape == (T, 4, 4) and ep.chest_T_c_w.shape == (T, 4, 4)
    assert ep.joint_position.shape == (T, 26) and ep.joint_target.shape == (T, 26)
    assert ep.command.shape == (T, 48) and ep.intervention.shape == (T,) and not ep.intervention.any()
    assert ep.episode.instructions and ep.robot["success"] is True
    # a robot's action is its command (the measured next state lags it and loses the grip force)
    assert np.allclose(ep.episode.action, ep.command, atol=1e-5)
    assert not np.allclose(ep.episode.action[:-1], ep.episode.state[1:], atol=1e-3)


def test_episode_records_where_the_hand_should_act(recorded):
    """``act_point.npy``: the named button's press point every frame, on the head image (the pointer label)."""
    from services.policy.model.preprocess import act_point_uv
    from services.simulator.core import Simulator
    from services.simulator.grounding import project

    shards, eps = recorded
    for seed, ep in enumerate(eps):
        T = len(ep.episode)
        assert ep.act_point.shape == (T, 3) and np.all(np.isfinite(ep.act_point))
        with Simulator(image_size=(160, 120)) as sim:
            sim.reset("press_button", seed)
            press = np.asarray(sim.privileged()["goal"]["press_point"])
        assert np.allclose(ep.act_point[0], press, atol=1e-5)
        assert np.linalg.norm(ep.act_point[-1] - press) < 0.02, "a pressed button moves by its travel only"
        K, Tcw = ep.episode.K, ep.episode.T_c_w[0]
        uv, ok = act_point_uv(ep.act_point[0], Tcw, K, (120, 160))
        assert ok
        # the same pixel the grounding exporter labels, on its [0, 1000] scale
        assert np.allclose(1000 * uv, project(ep.act_point[0], K, Tcw, 160, 120), atol=1.0)
    back = read_robot_shard(shards[0])
    assert np.allclose(back[0].act_point, eps[0].act_point, atol=1e-6)


def test_recorded_actions_replayed_as_policy_chunks_redo_the_task(recorded):
    """What a perfect imitation of the recorded actions would do: drive the policy path with them.

    The training target of a chunk at frame t is ``action[t:t+32]`` (relative to the state at t);
    executed as absolute chunks through the arbiter's RTC executor at delay 4 and the controller's
    fingertip retargeting, they must press the button again on the same seed.
    """
    from shared.layout import change_frame

    for seed, ep in enumerate(recorded[1]):
        _replay(ep, seed, change_frame(ep.episode.action, ep.episode.T_c_w[0]))


def _replay(ep, seed, cam):
    from services.teleop.policy_drivers import replay_policy

    st = RobotStack(image_size=None, policy=replay_policy(cam, latency_steps=4))
    r = st.run_episode("press_button", seed, driver="policy", max_time=len(cam) / 30 + 2.0)
    assert r.success, r.reason
    ex = r.status["arbiter"]["executor"]
    assert ex["bad_chunks"] == 0 and ex["idle_ticks"] == 0


def test_shard_reads_back_with_webdataset(recorded):
    import webdataset as wds

    from services.curation.episode_format import from_webdataset

    shards, eps = recorded
    samples = list(wds.WebDataset(shards, shardshuffle=False))
    assert [s["__key__"] for s in samples] == [e.key for e in eps]
    s = samples[0]
    for member in ("rgb.mp4", "chest_rgb.mp4", "depth.npy", "joint_position.npy", "intervention.npy", "robot.json",
                   "meta.json", "state.npy", "t_c_w.npy"):
        assert member in s
    ep = from_webdataset(s, decode_rgb=True)
    assert ep.rgb.shape[0] == len(ep) and json.loads(s["robot.json"])["success"]
    assert json.loads(s["meta.json"])["quality"]["success"] is True
    back = read_robot_shard(shards[0], decode_rgb=True)
    assert np.allclose(back[0].joint_position, eps[0].joint_position, atol=1e-5)


def test_exports_a_lerobot_v3_dataset(recorded, tmp_path):
    import av
    import pyarrow.parquet as pq

    from services.teleop.lerobot_export import export_lerobot

    shards, eps = recorded
    root = tmp_path / "lerobot"
    info = export_lerobot(read_robot_shard(shards[0], decode_rgb=True), root)
    # the v3.0 layout
    for rel in ("meta/info.json", "meta/stats.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet",
                "data/chunk-000/file-000.parquet", "videos/observation.images.head/chunk-000/file-000.mp4",
                "videos/observation.images.chest/chunk-000/file-000.mp4"):
        assert (root / rel).is_file(), rel
    meta = json.loads((root / "meta/info.json").read_text())
    assert meta["codebase_version"] == "v3.0" and meta["total_episodes"] == 2
    assert meta["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    data = pq.read_table(root / "data/chunk-000/file-000.parquet").to_pydict()
    n = sum(len(e.episode) for e in eps)
    assert len(data["index"]) == n == meta["total_frames"] and data["index"] == list(range(n))
    assert len(data["observation.state"][0]) == 48 and len(data["action.joint_target"][0]) == 26
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert episodes["dataset_from_index"] == [0, len(eps[0].episode)]
    assert episodes["dataset_to_index"][-1] == n
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert b"pandas" in tasks.schema.metadata and tasks.column("task").to_pylist()
    stats = json.loads((root / "meta/stats.json").read_text())
    assert len(stats["observation.state"]["mean"]) == 48 and np.array(stats["observation.images.head"]["mean"]).shape == (3, 1, 1)
    # the video holds both episodes back to back and decodes with PyAV
    with av.open(str(root / "videos/observation.images.head/chunk-000/file-000.mp4")) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == n
    k = episodes["videos/observation.images.head/from_timestamp"][1] * meta["fps"]
    assert abs(k - len(eps[0].episode)) < 1e-6
    # frame of episode 1 from the video matches the shard's first frame of episode 1 (lossy codec)
    err = np.abs(frames[int(round(k))].astype(int) - eps[1].episode.rgb[0].astype(int)).mean()
    assert err < 12
    assert info["total_tasks"] >= 1


def test_a_carried_object_s_act_point_is_where_it_goes():
    """Ball in bucket: the ball's centre until it is carried, then the drop point over the bucket's
    opening (what the hand reaches for next), then the ball again once it is let go inside."""
    from services.simulator.core import Simulator
    from services.simulator.grounding import DROP_CLEARANCE
    from services.simulator.scene import half_height

    st = RobotStack(image_size=(64, 48))
    rec = EpisodeRecorder()
    r = st.run_episode("ball_in_bucket", 1, recorder=rec)
    assert r.success, r.reason
    ap = r.episode.act_point
    with Simulator(image_size=None) as sim:
        sim.reset("ball_in_bucket", 1)
        p = sim.privileged()
        ball, goal = p["roles"]["target"], p["goal"]
        start = np.asarray(p["objects"][ball]["pos"])
        drop = np.array([*goal["center"][:2], goal["rim_z"] + half_height(p["objects"][ball]["size"]) + DROP_CLEARANCE])
    assert np.allclose(ap[0], start, atol=1e-3), "on the table: the ball"
    at_drop = np.linalg.norm(ap - drop, axis=1) < 0.005  # the bucket is not moved by a clean demonstration
    assert at_drop.sum() > 15, "carried for at least half a second: the drop point"
    first, last = np.flatnonzero(at_drop)[[0, -1]]
    assert np.all(at_drop[first:last + 1]), "one carry, no flicker"
    assert 0 < first and last < len(ap) - 1
    assert ap[-1][2] < goal["rim_z"], "let go: the ball again, inside the bucket"


@pytest.mark.parametrize("task", ["open_drawer", "lift_box"])
def test_a_pulled_drawer_s_or_a_lifted_box_s_act_point_is_where_it_goes(task):
    """The handle (the box's centre) until a hand is on the drawer (the box is lifted 5 mm by both
    hands on it), then one fixed point: the handle at the needed opening plus a margin (the box's
    start raised to the needed height plus a margin), so the reach toward it says how much is left."""
    from services.simulator.core import Simulator
    from services.simulator.grounding import LIFT_MARGIN, PULL_MARGIN

    st = RobotStack(image_size=(64, 48))
    r = st.run_episode(task, 1, recorder=EpisodeRecorder())
    assert r.success, r.reason
    ap = r.episode.act_point
    with Simulator(image_size=None) as sim:
        sim.reset(task, 1)
        g = sim.privileged()["goal"]
    if task == "open_drawer":
        start = np.asarray(g["handle_pos"])
        dest = start + np.asarray(g["pull_dir"]) / np.linalg.norm(g["pull_dir"]) * (g["open_at_least"] + PULL_MARGIN)
    else:
        start = np.asarray(g["start_pos"])
        dest = start + [0.0, 0.0, g["held_height"] + LIFT_MARGIN]
    assert np.allclose(ap[0], start, atol=1e-3), "at rest: the handle, the box's centre"
    at_dest = np.linalg.norm(ap - dest, axis=1) < 0.005  # the cabinet and the box's start stay put
    first = int(np.flatnonzero(at_dest)[0])
    assert first > 0 and at_dest[first:].all(), "one switch, no flicker, until the success ends the episode"
    assert at_dest.sum() >= 5 and np.linalg.norm(ap[first - 1] - start) < 0.012, \
        "switched at the touch (the handle not yet moved), the box once 5 mm up"
