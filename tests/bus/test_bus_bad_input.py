"""A peer publishing garbage on every topic never takes a running service down (issue 2, bad input)."""

import time

import msgpack
import numpy as np
import pytest
import zenoh

from shared import codec
from shared.bus.topics import CATALOGUE
from shared.schemas import CameraFrameMeta, JointCommand, TrackerPose

pytestmark = pytest.mark.bus


def concrete(pattern: str) -> str:
    return (pattern.replace("{camera}", "head").replace("{side}", "left").replace("{service}", "x")
            .replace("{instance}", "y"))


def garbage_payloads():
    good = codec.encode(JointCommand(position=np.zeros(26)))
    pose = TrackerPose(side="left", position=np.zeros(3), quat_wxyz=np.array([1.0, 0, 0, 0])).model_dump()
    pose["position"] = {"nd": ["<f8", [3]], "b": np.array([np.nan, 0, 0]).tobytes()}
    cmd = JointCommand(position=np.zeros(26)).model_dump()
    cmd["position"] = {"nd": ["<f8", [7]], "b": np.zeros(7).tobytes()}
    return {
        "garbage": b"\xc1\x00\xffnot msgpack at all",
        "truncated": good[:-9],
        "wrong_shape": msgpack.packb(["JointCommand", cmd]),
        "nan_pose": msgpack.packb(["TrackerPose", pose]),
        "oversize": b"\x92" + b"\x00" * (1024 * 1024 + 16),  # above every msg topic's limit
    }


def test_monitor_service_survives_garbage_on_every_topic(spawn, node):
    with spawn("monitor") as (proc, log_path):
        msg_topics = [s for s in CATALOGUE if s.kind == "msg"]
        payloads = garbage_payloads()
        for _ in range(3):  # repeated: counted every time, logged once
            for spec in msg_topics:
                key = f"{node.topics.prefix}/{concrete(spec.pattern)}"
                for data in payloads.values():
                    node.session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
        # frames with a lying header and with no attachment
        meta = CameraFrameMeta(camera="head", width=64, height=48, encoding="rgb8", K=np.eye(3))
        key = node.topics.camera_rgb("head")
        node.session.put(key, b"\x00" * 100, encoding=codec.frame_encoding(meta), attachment=codec.encode(meta))
        node.session.put(key, b"\x00" * meta.nbytes, encoding=codec.frame_encoding(meta))
        # then a good message must still get through
        good = node.publisher(node.topics.joint_command, JointCommand)
        deadline = time.monotonic() + 10
        while True:
            good.put(JointCommand(position=np.zeros(26)))
            snap = node.rpc(node.topics.rpc("monitor"), "snapshot").result
            cmd = next(t for t in snap["topics"] if t["topic"].endswith("sim/joint_command"))
            if cmd["schema"] == "JointCommand" or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        assert proc.poll() is None, "the service died on bad input"
        status = node.rpc(node.topics.rpc("monitor"), "status").result
        rejects = status["rejects"]
        n_topics = len(msg_topics)
        assert rejects.get("oversize", 0) >= 3 * n_topics
        n_text = sum(1 for s in msg_topics if s.schema is None)
        assert rejects.get("msgpack", 0) >= 2 * 3 * (n_topics - n_text)  # garbage + truncated
        assert rejects.get("encoding", 0) >= 3 * n_text  # garbage on the utf-8 instruction topic
        assert rejects.get("frame_size", 0) >= 1
        assert rejects.get("shape", 0) + rejects.get("schema_tag", 0) >= 3  # shape on the command topic, tag elsewhere
        assert rejects.get("nonfinite", 0) >= 3
        assert cmd["schema"] == "JointCommand" and cmd["errors"] > 0
    log = log_path.read_text()
    drops = [line for line in log.splitlines() if "dropping message" in line]
    # logged once per (topic, cause), not once per message
    assert len(drops) == len(set(line.split("dropping message on ", 1)[1].split(")")[0] for line in drops))


def test_simulator_survives_garbage_joint_commands(spawn, node):
    """The robot's command input: garbage and NaN never reach the physics; a good command still does."""
    with spawn("simulator", {"render": "false", "task": "pick_up_object"}) as (proc, _):
        key = node.topics.joint_command
        for data in garbage_payloads().values():
            for _ in range(3):
                node.session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
        good = node.publisher(key, JointCommand)
        before = node.rpc(node.topics.rpc("simulator"), "status").result["details"]
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            good.put(JointCommand(position=np.zeros(26)))
            status = node.rpc(node.topics.rpc("simulator"), "status").result
            if status["details"].get("commands_received", 0) > before.get("commands_received", 0):
                break
            time.sleep(0.1)
        assert proc.poll() is None
        assert status["state"] == "running"
        rejects = status["rejects"]
        assert rejects.get("msgpack", 0) >= 6 and rejects.get("shape", 0) >= 3 and rejects.get("oversize", 0) >= 3
        assert status["details"]["commands_received"] > before.get("commands_received", 0)
