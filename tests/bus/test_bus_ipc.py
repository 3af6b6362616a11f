"""Pub/sub, frames over shared memory, queryables and liveliness across real processes and a real router."""

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from shared.schemas import JointState

pytestmark = pytest.mark.bus
PEER = Path(__file__).with_name("peer.py")


def start_peer(role, router, robot_id, n=50):
    p = subprocess.Popen([sys.executable, str(PEER), role, router, robot_id, str(n)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "READY"
    return p


def test_pubsub_across_processes(node, router, robot_id):
    got, done = [], threading.Event()

    def cb(msg: JointState):
        got.append(msg)
        if len(got) == 50:
            done.set()

    node.subscribe(node.topics.joint_state, JointState, cb)
    p = start_peer("pub", router, robot_id)
    assert done.wait(10), f"received {len(got)} of 50"
    p.wait(10)
    assert [m.seq for m in got] == list(range(50))
    assert all(np.all(m.position == m.seq) for m in got)
    assert node.rejects.total == 0


def test_frames_across_processes(node, router, robot_id):
    got, done = [], threading.Event()

    def cb(arr, meta, key):
        got.append((meta.seq, int(arr[0, 0, 0]), arr.shape))
        if len(got) == 20:
            done.set()

    node.subscribe_frames(node.topics.camera_rgb("head"), cb)
    p = start_peer("frames", router, robot_id, 20)
    assert done.wait(10), f"received {len(got)} of 20"
    p.wait(10)
    assert got == [(i, i, (48, 64, 3)) for i in range(20)]


def test_queryable_across_processes(node, router, robot_id):
    p = start_peer("rpc", router, robot_id)
    try:
        reply = node.rpc(node.topics.rpc("peer"), "hello", {"x": 1})
        assert reply.ok and reply.result == {"method": "hello", "echo": {"x": 1}}
        with pytest.raises(TimeoutError):
            node.rpc(node.topics.rpc("nobody"), "status", timeout=0.5)
    finally:
        p.kill()
        p.wait()


def test_liveliness_appears_and_vanishes_on_kill(node, router, robot_id):
    assert node.alive_services(timeout=0.5) == []
    p = start_peer("alive", router, robot_id)
    assert node.wait_for(["peer"], timeout=5) == []
    assert ("peer", "peer-alive") in node.alive_services()
    p.send_signal(signal.SIGKILL)
    p.wait()
    t0 = time.monotonic()
    while ("peer", "peer-alive") in node.alive_services(timeout=0.3):
        assert time.monotonic() - t0 < 3.0, "token of a killed peer should vanish within the lease"
        time.sleep(0.05)


def test_monitor_once_and_rerun_recording(router, robot_id, tmp_path, repo_root):
    import os

    rrd = tmp_path / "frames.rrd"
    env = dict(os.environ, EGOSTEER_ZENOH_CONNECT=router, EGOSTEER_ROBOT_ID=robot_id)
    mon = subprocess.Popen([sys.executable, "-m", "services.cli", "monitor", "--once", "--window", "4", "--rerun", str(rrd)],
                           cwd=repo_root, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # wait until the monitor is subscribed (a fixed sleep lost the frames when the machine was busy)
    assert mon.stderr.readline().startswith("listening for 4 s"), "the monitor says when it listens"
    p = start_peer("frames", router, robot_id, 60)
    p.wait(20)
    out, err = mon.communicate(timeout=60)
    assert mon.returncode == 0, err
    assert "sim/camera/head/rgb" in out and "frame:rgb8" in out
    assert rrd.exists() and rrd.stat().st_size > 10_000, "frames were logged to the Rerun recording"


def test_echo_prints_decoded_messages(router, robot_id, repo_root):
    import os

    env = dict(os.environ, EGOSTEER_ZENOH_CONNECT=router, EGOSTEER_ROBOT_ID=robot_id)
    echo = subprocess.Popen([sys.executable, "-m", "services.cli", "echo", "sim/joint_state", "--count", "3"],
                            cwd=repo_root, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(1.5)
    p = start_peer("pub", router, robot_id, 200)
    out, err = echo.communicate(timeout=60)
    p.kill()
    lines = [line for line in out.splitlines() if "[JointState]" in line]
    assert echo.returncode == 0 and len(lines) == 3, (out, err)
    assert '"position"' in lines[0] and '"seq"' in lines[0]


def test_failing_rpc_answers_with_an_error_at_once(node):
    from shared.schemas import RpcReply

    def handler(req):
        if req.method == "boom":
            raise RuntimeError("kaput")
        return RpcReply(ok=True)

    node.queryable(node.topics.rpc("local"), handler)
    t0 = time.monotonic()
    reply = node.rpc(node.topics.rpc("local"), "boom", timeout=5)
    assert not reply.ok and "kaput" in reply.error
    assert time.monotonic() - t0 < 2.0
    assert node.handler_errors
