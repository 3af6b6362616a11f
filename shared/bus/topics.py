"""Every key expression of the system, namespaced by robot id: ``egosteer/<robot>/<path>``.

One catalogue (:data:`CATALOGUE`) names each topic's path pattern, schema and kind, so publishers,
subscribers, the monitor and the docs agree by construction.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from shared import schemas as s

ROOT = "egosteer"
Kind = Literal["msg", "frame", "rpc", "alive"]


@dataclass(frozen=True)
class TopicSpec:
    pattern: str  # relative to egosteer/<robot>/, ``{x}`` is one chunk
    schema: type[s.Message] | None
    kind: Kind
    producer: str
    doc: str

    def regex(self) -> re.Pattern[str]:
        return re.compile("^" + re.sub(r"\\\{[a-z_]+\\\}", r"[^/]+", re.escape(self.pattern)) + "$")


CATALOGUE: tuple[TopicSpec, ...] = (
    TopicSpec("sim/joint_state", s.JointState, "msg", "simulator", "measured joints, 100 Hz"),
    TopicSpec("sim/joint_command", s.JointCommand, "msg", "controller", "joint targets into the simulator"),
    TopicSpec("sim/camera/{camera}/rgb", s.CameraFrameMeta, "frame", "simulator", "RGB frames, 30 Hz"),
    TopicSpec("sim/camera/{camera}/depth", s.CameraFrameMeta, "frame", "simulator", "depth frames (m), 30 Hz"),
    TopicSpec("sim/task_state", s.TaskState, "msg", "simulator", "task, step, success, progress"),
    TopicSpec("teleop/tracker/{side}", s.TrackerPose, "msg", "teleop", "operator wrist poses, 100 Hz"),
    TopicSpec("teleop/glove/{side}", s.GloveState, "msg", "teleop", "glove joint angles, 80 Hz"),
    TopicSpec("teleop/pedal", s.PedalEvent, "msg", "teleop", "foot pedal presses"),
    TopicSpec("control/wrist_target/{side}", s.WristTarget, "msg", "arbiter", "wrist targets into the IK"),
    TopicSpec("control/hand_target/{side}", s.HandTarget, "msg", "arbiter", "hand targets into the hand solver"),
    TopicSpec("arbiter/mode", s.ControlMode, "msg", "arbiter", "who drives the robot"),
    TopicSpec("arbiter/intervention", s.InterventionEvent, "msg", "arbiter", "intervention start/end"),
    TopicSpec("policy/instruction", None, "msg", "user", "current instruction (utf-8 text)"),
    TopicSpec("policy/chunk", s.ActionChunk, "msg", "policy", "action chunks"),
    TopicSpec("episode/event", s.EpisodeEvent, "msg", "recorder", "episode start/end"),
    TopicSpec("curation/progress", s.CurationProgress, "msg", "curation", "job and unit progress"),
    TopicSpec("trainer/metrics", s.TrainerMetrics, "msg", "trainer", "losses, lr, throughput"),
    TopicSpec("status/{service}/{instance}", s.ServiceStatus, "msg", "every service", "service status, 1 Hz"),
    TopicSpec("rpc/{service}", s.RpcRequest, "rpc", "every service", "queryable: status, reset, ..."),
    TopicSpec("alive/{service}/{instance}", None, "alive", "every service", "liveliness token"),
)


def spec_for(key: str) -> TopicSpec | None:
    """The catalogue entry of a full key ``egosteer/<robot>/...``, or None."""
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != ROOT:
        return None
    rel = parts[2]
    for spec in CATALOGUE:
        if spec.regex().match(rel):
            return spec
    return None


def _chunk(name: str, value: str) -> str:
    if not value or any(c in value for c in "/*$?#"):
        raise ValueError(f"invalid {name} {value!r} in key expression")
    return value


class Topics:
    """Key expressions for one robot id (namespace)."""

    def __init__(self, robot_id: str):
        self.robot_id = _chunk("robot id", robot_id)
        self.prefix = f"{ROOT}/{robot_id}"

    def _k(self, rel: str) -> str:
        return f"{self.prefix}/{rel}"

    # simulator / robot
    @property
    def joint_state(self) -> str: return self._k("sim/joint_state")
    @property
    def joint_command(self) -> str: return self._k("sim/joint_command")
    def camera_rgb(self, camera: str) -> str: return self._k(f"sim/camera/{_chunk('camera', camera)}/rgb")
    def camera_depth(self, camera: str) -> str: return self._k(f"sim/camera/{_chunk('camera', camera)}/depth")
    @property
    def cameras_all(self) -> str: return self._k("sim/camera/**")
    @property
    def task_state(self) -> str: return self._k("sim/task_state")
    # teleop
    def tracker(self, side: str) -> str: return self._k(f"teleop/tracker/{_chunk('side', side)}")
    def glove(self, side: str) -> str: return self._k(f"teleop/glove/{_chunk('side', side)}")
    @property
    def pedal(self) -> str: return self._k("teleop/pedal")
    # control
    def wrist_target(self, side: str) -> str: return self._k(f"control/wrist_target/{_chunk('side', side)}")
    def hand_target(self, side: str) -> str: return self._k(f"control/hand_target/{_chunk('side', side)}")
    @property
    def control_mode(self) -> str: return self._k("arbiter/mode")
    @property
    def intervention(self) -> str: return self._k("arbiter/intervention")
    # policy
    @property
    def instruction(self) -> str: return self._k("policy/instruction")
    @property
    def action_chunk(self) -> str: return self._k("policy/chunk")
    # data
    @property
    def episode_event(self) -> str: return self._k("episode/event")
    @property
    def curation_progress(self) -> str: return self._k("curation/progress")
    @property
    def trainer_metrics(self) -> str: return self._k("trainer/metrics")
    # services
    def status(self, service: str, instance: str) -> str: return self._k(f"status/{_chunk('service', service)}/{_chunk('instance', instance)}")
    @property
    def status_all(self) -> str: return self._k("status/**")
    def rpc(self, service: str) -> str: return self._k(f"rpc/{_chunk('service', service)}")
    def alive(self, service: str, instance: str) -> str: return self._k(f"alive/{_chunk('service', service)}/{_chunk('instance', instance)}")
    @property
    def alive_all(self) -> str: return self._k("alive/**")
    @property
    def everything(self) -> str: return self._k("**")

    @staticmethod
    def parse_alive(key: str) -> tuple[str, str, str] | None:
        """``egosteer/<robot>/alive/<service>/<instance>`` -> (robot, service, instance)."""
        p = key.split("/")
        if len(p) == 5 and p[0] == ROOT and p[2] == "alive":
            return p[1], p[3], p[4]
        return None
