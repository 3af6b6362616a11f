"""The simulator service on a real Zenoh router: reset, step, stream, commands, bad input."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest

from services.simulator.service import SimulatorService
from services.simulator.tasks import TASKS
from shared import schemas
from shared.robot import NUM_JOINTS
from shared.service import run_service

pytestmark = pytest.mark.bus


@pytest.fixture
def sim_service(bus_cfg, node):
    # pytest's log capture keeps each record's exc_info; for a failed RPC that traceback holds the
    # bus's on_query frame and with it the Zenoh Query, whose final reply then waits for the
    # caller's timeout. Silence the bus logger during these tests (reported to the bus owner).
    bus_log = logging.getLogger("egosteer.bus")
    bus_log.disabled = True
    stop = threading.Event()
    th = threading.Thread(
        target=run_service, args=(SimulatorService, bus_cfg, stop),
        kwargs=dict(install_signals=False, status_period_s=0.5, task="press_button", seed=0, width=160, height=120,
                    paused=True),
        daemon=True,
    )
    th.start()
    assert node.wait_for(["simulator"], timeout=30) == []
    yield node.topics.rpc("simulator")
    stop.set()
    th.join(15)
    bus_log.disabled = False
    assert not th.is_alive()


def test_reset_and_step_through_a_real_router(node, sim_service):
    key = sim_service
    reply = node.rpc(key, "tasks")
    assert reply.ok and {t["name"] for t in reply.result["tasks"]} == set(TASKS)

    reply = node.rpc(key, "reset", {"task": "stack_cubes", "seed": 3}, timeout=20)
    assert reply.ok, reply.error
    assert reply.result["task"] == "stack_cubes" and reply.result["instruction"]

    bad = node.rpc(key, "reset", {"task": "juggle", "seed": 0})
    assert not bad.ok and "unknown task 'juggle'" in bad.error and "stack_cubes" in bad.error
    bad = node.rpc(key, "reset", {"task": "stack_cubes", "seed": -4})
    assert not bad.ok and "seed must be an integer" in bad.error

    # paused: step deterministically with explicit targets
    obs0 = node.rpc(key, "observe").result
    targets = np.array(obs0["target"])
    targets[0] += 0.2
    obs = node.rpc(key, "step", {"n": 50, "targets": targets.tolist()}).result
    assert obs["sim_time"] == pytest.approx(obs0["sim_time"] + 0.5, abs=1e-6)
    assert obs["position"][0] == pytest.approx(targets[0], abs=0.02)
    assert len(obs["state"]) == 48 and obs["task"]["task"] == "stack_cubes"
    info = node.rpc(key, "privileged").result
    assert info["roles"]["target"] in info["objects"]


def test_streams_commands_and_bad_input(node, sim_service):
    key = sim_service
    got: dict[str, list] = {"state": [], "task": [], "rgb": [], "depth": []}
    node.subscribe(node.topics.joint_state, schemas.JointState, got["state"].append)
    node.subscribe(node.topics.task_state, schemas.TaskState, got["task"].append)
    node.subscribe_frames(node.topics.camera_rgb("head"), lambda a, m, k: got["rgb"].append((a.copy(), m)))
    node.subscribe_frames(node.topics.camera_depth("chest"), lambda a, m, k: got["depth"].append((a.copy(), m)))
    assert node.rpc(key, "reset", {"task": "press_button", "seed": 1}, timeout=20).ok
    assert node.rpc(key, "resume").ok
    time.sleep(1.5)
    assert len(got["state"]) > 30 and len(got["task"]) > 3
    assert len(got["rgb"]) > 5 and len(got["depth"]) > 5
    rgb, meta = got["rgb"][-1]
    assert rgb.shape == (120, 160, 3) and meta.encoding == "rgb8" and meta.K.shape == (3, 3) and rgb.std() > 5
    depth, dmeta = got["depth"][-1]
    assert depth.dtype == np.float32 and dmeta.encoding == "depth32f" and (depth > 0).mean() > 0.5
    seqs = [m.seq for m in got["state"]]
    assert seqs == sorted(seqs)

    # a joint command moves the robot
    target = np.array(got["state"][-1].position)
    target[7] -= 0.25
    cmd = node.publisher(node.topics.joint_command, schemas.JointCommand)
    for _ in range(20):
        cmd.put(schemas.JointCommand(position=target))
        time.sleep(0.02)
    time.sleep(0.8)
    assert got["state"][-1].position[7] == pytest.approx(target[7], abs=0.03)

    # garbage on the command topic is dropped and counted; out-of-limit targets are clamped
    node.session.put(node.topics.joint_command, b"\x93garbage")
    big = target.copy()
    big[0] = 50.0
    cmd.put(schemas.JointCommand(position=big))
    time.sleep(0.5)
    status = node.rpc(key, "status").result
    assert status["rejects"].get("msgpack", 0) >= 1 or status["rejects"].get("schema_tag", 0) >= 1
    d = status["details"]
    assert d["sim"]["clamped_commands"] >= 1 and d["commands_applied"] >= 2
    assert d["mode"] == "realtime" and 0.3 < d["real_time_factor"] < 1.5
    assert d["joint_states"] > 30 and d["frames"] > 5
    assert len(got["state"][-1].position) == NUM_JOINTS


def test_streams_resume_at_once_after_a_reset_rewinds_the_clock(node, sim_service):
    """Episode after episode: a reset sets simulated time back to 0, and joint states, frames and
    task states must flow on the new clock immediately (not once it catches up with the old one)."""
    key = sim_service
    got: dict[str, list] = {"state": [], "task": [], "rgb": []}
    node.subscribe(node.topics.joint_state, schemas.JointState, got["state"].append)
    node.subscribe(node.topics.task_state, schemas.TaskState, got["task"].append)
    node.subscribe_frames(node.topics.camera_rgb("head"), lambda a, m, k: got["rgb"].append(m.sim_time))
    assert node.rpc(key, "resume").ok
    time.sleep(2.5)  # let the clock run ahead
    assert node.rpc(key, "pause").ok
    reply = node.rpc(key, "reset", {"task": "press_button", "seed": 2}, timeout=20)
    assert reply.ok, reply.error
    episode = reply.result["episode_id"]
    for v in got.values():
        v.clear()
    assert node.rpc(key, "resume").ok
    time.sleep(1.0)
    tasks = [m for m in got["task"] if m.episode_id == episode]
    assert len(tasks) >= 3 and tasks[-1].sim_time < 1.5, [m.sim_time for m in got["task"]][-5:]
    assert len(got["state"]) > 30 and min(m.sim_time for m in got["state"]) < 0.5
    assert len(got["rgb"]) > 5 and min(got["rgb"]) < 0.5


def test_set_rtf_changes_the_pace_while_it_runs(node, sim_service):
    """``set_rtf``: what a sim-clocked stack uses to slow physics to its slowest service's pace."""
    key = sim_service
    states = []
    node.subscribe(node.topics.joint_state, schemas.JointState, lambda m: states.append((time.monotonic(), m.sim_time)))
    reply = node.rpc(key, "set_rtf", {"rtf": 0.2})
    assert reply.ok and reply.result["rtf"] == 0.2 and reply.result["was"] == 1.0
    for bad in (0.0, -1, "fast", None, 50):
        r = node.rpc(key, "set_rtf", {"rtf": bad})
        assert not r.ok and "rtf must be" in r.error, (bad, r)
    assert node.rpc(key, "resume").ok
    time.sleep(0.5)
    states.clear()
    time.sleep(2.0)
    (w0, s0), (w1, s1) = states[0], states[-1]
    assert (s1 - s0) / (w1 - w0) == pytest.approx(0.2, abs=0.05)  # simulated seconds per wall second
    d = node.rpc(key, "status").result["details"]
    assert d["target_rtf"] == 0.2 and d["real_time_factor"] == pytest.approx(0.2, abs=0.05)
