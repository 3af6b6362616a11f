"""Pydantic v2 schemas for every message on the bus (DESIGN.md section 2).

Each message carries ``stamp_ns`` (wall clock, integer nanoseconds: the monitor measures latency
from it) and most carry ``seq`` so a subscriber can see drops. Arrays are validated for shape, dtype
and finiteness by :mod:`shared.arrays`; poses are (position xyz, quaternion wxyz) or 4x4 transforms
that must be rigid. Extra fields are forbidden so a peer speaking another version fails loudly.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from shared.arrays import Array
from shared.geometry import is_rigid_transform
from shared.layout import CHUNK_HORIZON, STATE_DIM
from shared.robot import HAND_DOF, NUM_JOINTS

Side = Literal["left", "right"]
JSONValue = Any  # msgpack-able scalars, lists and dicts


def now_ns() -> int:
    return time.time_ns()


class Message(BaseModel):
    """Base of every bus message."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True, validate_assignment=False)
    #: Upper bound of an encoded message; the codec refuses larger payloads before parsing them.
    MAX_BYTES: ClassVar[int] = 256 * 1024

    stamp_ns: int = Field(default_factory=now_ns, ge=0)

    def __eq__(self, other: object) -> bool:  # arrays make the default __eq__ ambiguous
        if type(other) is not type(self):
            return NotImplemented
        a, b = self.__dict__, other.__dict__  # type: ignore[union-attr]
        if a.keys() != b.keys():
            return False
        for k in a:
            x, y = a[k], b[k]
            if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
                if not (isinstance(x, np.ndarray) and isinstance(y, np.ndarray)):
                    return False
                if x.shape != y.shape or x.dtype != y.dtype or not np.array_equal(x, y, equal_nan=True):
                    return False
            elif x != y:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


def _unit_quat(q: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(q))
    if not 0.9 < n < 1.1:
        raise ValueError(f"quaternion must be unit norm (w, x, y, z), got norm {n:.3f}")
    return q / n


# ------------------------------------------------------------------------------- robot
class JointState(Message):
    """Measured joint positions/velocities in shared.robot.JOINT_NAMES order."""

    seq: int = Field(0, ge=0)
    position: Array(NUM_JOINTS)
    velocity: Array(NUM_JOINTS)
    sim_time: float = 0.0


class JointCommand(Message):
    """Joint position targets (26) for the simulator or robot driver."""

    seq: int = Field(0, ge=0)
    position: Array(NUM_JOINTS)
    source: str = Field("controller", max_length=64)


class CameraFrameMeta(Message):
    """Metadata of a raw frame; travels as the attachment, the pixels are the payload."""

    MAX_BYTES: ClassVar[int] = 8 * 1024
    seq: int = Field(0, ge=0)
    camera: str = Field(max_length=32)
    width: int = Field(gt=0, le=8192)
    height: int = Field(gt=0, le=8192)
    encoding: Literal["rgb8", "bgr8", "mono8", "depth32f", "depth16mm"]
    K: Array(3, 3)
    T_c_w: Array(4, 4) | None = None
    sim_time: float | None = None

    @field_validator("T_c_w")
    @classmethod
    def _rigid(cls, v: np.ndarray | None) -> np.ndarray | None:
        if v is not None and not is_rigid_transform(v, atol=1e-4):
            raise ValueError("T_c_w is not a rigid transform")
        return v

    @property
    def channels(self) -> int:
        return 3 if self.encoding in ("rgb8", "bgr8") else 1

    @property
    def dtype(self) -> np.dtype:
        return np.dtype({"rgb8": "uint8", "bgr8": "uint8", "mono8": "uint8", "depth32f": "float32", "depth16mm": "uint16"}[self.encoding])

    @property
    def nbytes(self) -> int:
        return self.width * self.height * self.channels * self.dtype.itemsize


class TrackerPose(Message):
    """Operator wrist pose from a tracker, in the tracker's world frame."""

    seq: int = Field(0, ge=0)
    side: Side
    position: Array(3)
    quat_wxyz: Array(4)
    valid: bool = True

    _q = field_validator("quat_wxyz")(classmethod(lambda cls, v: _unit_quat(v)))


class GloveState(Message):
    """Six glove joint angles per hand (radians), RY-H2 order of shared.robot.HAND_JOINTS."""

    seq: int = Field(0, ge=0)
    side: Side
    angles: Array(HAND_DOF)


class PedalEvent(Message):
    pedal: str = Field("intervene", max_length=32)
    pressed: bool
    seq: int = Field(0, ge=0)


class WristTarget(Message):
    """Desired wrist pose; ``frame='camera'`` targets are mapped to the base by the controller."""

    seq: int = Field(0, ge=0)
    side: Side
    frame: Literal["camera", "base"] = "camera"
    position: Array(3)
    quat_wxyz: Array(4)
    source: str = Field("arbiter", max_length=64)

    _q = field_validator("quat_wxyz")(classmethod(lambda cls, v: _unit_quat(v)))


class HandTarget(Message):
    """Hand target: either 6 joint angles (from a glove) or fingertips (5, 3) in the wrist frame."""

    seq: int = Field(0, ge=0)
    side: Side
    joints: Array(HAND_DOF) | None = None
    fingertips: Array(5, 3) | None = None
    source: str = Field("arbiter", max_length=64)

    @model_validator(mode="after")
    def _one_of(self) -> "HandTarget":
        if (self.joints is None) == (self.fingertips is None):
            raise ValueError("exactly one of joints or fingertips must be set")
        return self


class StageTiming(BaseModel):
    model_config = ConfigDict(extra="forbid")
    preprocess_ms: float = Field(0.0, ge=0)
    backbone_ms: float = Field(0.0, ge=0)
    denoise_ms: float = Field(0.0, ge=0)
    total_ms: float = Field(0.0, ge=0)


class ActionChunk(Message):
    """A chunk of h relative 48-D actions from the policy.

    ``actions[k]`` is relative to ``reference_state`` (the state at ``start_step``, in the camera
    frame) per shared.layout.to_relative. The first ``delay`` actions equal the committed prefix the
    request carried (``prefix``), so the executor can check the policy honoured it.
    """

    MAX_BYTES: ClassVar[int] = 1024 * 1024
    chunk_id: int = Field(ge=0)
    start_step: int = Field(ge=0)
    delay: int = Field(ge=0, le=CHUNK_HORIZON)
    horizon: int = Field(CHUNK_HORIZON, gt=0, le=256)
    actions: Array(None, STATE_DIM, dtype="float32")
    reference_state: Array(STATE_DIM, dtype="float32")
    prefix: Array(None, STATE_DIM, dtype="float32")
    instruction: str = Field("", max_length=2048)
    model_id: str = Field("", max_length=128)
    obs_stamp_ns: int = Field(0, ge=0)
    timing: StageTiming = Field(default_factory=StageTiming)
    #: where the policy's pointer put the instructed hand's act point, normalised head-camera (u, v)
    #: in [0, 1] (x right, y down); None for checkpoints without one (``act_point``)
    point: tuple[float, float] | None = None

    @model_validator(mode="after")
    def _shapes(self) -> "ActionChunk":
        if self.actions.shape[0] != self.horizon:
            raise ValueError(f"actions has {self.actions.shape[0]} steps, horizon is {self.horizon}")
        if self.prefix.shape[0] != self.delay:
            raise ValueError(f"prefix has {self.prefix.shape[0]} steps, delay is {self.delay}")
        if self.delay > self.horizon:
            raise ValueError("delay exceeds horizon")
        return self


class ControlMode(Message):
    mode: Literal["idle", "teleop", "policy", "intervention"]
    step: int = Field(0, ge=0)
    episode_id: str = Field("", max_length=128)


class InterventionEvent(Message):
    kind: Literal["start", "end"]
    step: int = Field(ge=0)
    episode_id: str = Field("", max_length=128)


class TaskState(Message):
    task: str = Field(max_length=128)
    seed: int
    episode_id: str = Field("", max_length=128)
    step: int = Field(0, ge=0)
    sim_time: float = Field(0.0, ge=0)
    instruction: str = Field("", max_length=2048)
    success: bool = False
    progress: float = Field(0.0, ge=0, le=1)
    done: bool = False
    time_limit_s: float = Field(0.0, ge=0)


class EpisodeEvent(Message):
    kind: Literal["start", "end"]
    episode_id: str = Field(max_length=128)
    task: str = Field("", max_length=128)
    seed: int = 0
    instruction: str = Field("", max_length=2048)
    success: bool | None = None
    reason: str = Field("", max_length=512)
    num_frames: int = Field(0, ge=0)
    path: str = Field("", max_length=1024)


# ------------------------------------------------------------------------------- curation
class CurationJob(Message):
    job_id: str = Field(max_length=64)
    dataset: str = Field(max_length=128)
    sources: list[str] = Field(max_length=100_000)
    quality: float = Field(5.0, ge=1, le=10)
    state: Literal["queued", "running", "succeeded", "failed", "cancelled"] = "queued"
    options: dict[str, JSONValue] = Field(default_factory=dict)


class CurationProgress(Message):
    job_id: str = Field(max_length=64)
    unit_id: str = Field("", max_length=128)
    worker_id: str = Field("", max_length=128)
    stage: Literal["queued", "prefilter", "motion", "labelling", "postfilter", "writing", "done", "failed"]
    frames_done: int = Field(0, ge=0)
    frames_total: int = Field(0, ge=0)
    episodes_kept: int = Field(0, ge=0)
    episodes_dropped: int = Field(0, ge=0)
    message: str = Field("", max_length=1024)


# ------------------------------------------------------------------------------- trainer
class TrainerMetrics(Message):
    step: int = Field(ge=0)
    losses: dict[str, float] = Field(default_factory=dict)
    lr: dict[str, float] = Field(default_factory=dict)
    samples_per_s: float = Field(0.0, ge=0)
    tokens_per_s: float = Field(0.0, ge=0)
    mfu: float = Field(0.0, ge=0)
    data_wait_s: float = Field(0.0, ge=0)

    @field_validator("losses", "lr")
    @classmethod
    def _finite(cls, v: dict[str, float]) -> dict[str, float]:
        if not all(np.isfinite(x) for x in v.values()):
            raise ValueError("non-finite metric")
        return v


# ------------------------------------------------------------------------------- services
class ServiceStatus(Message):
    """Published about once a second by every service and answered on its status queryable."""

    MAX_BYTES: ClassVar[int] = 64 * 1024
    service: str = Field(max_length=64)
    instance: str = Field(max_length=128)
    state: Literal["starting", "running", "degraded", "stopping", "error"] = "running"
    pid: int = Field(0, ge=0)
    host: str = Field("", max_length=256)
    version: str = Field("", max_length=32)
    started_ns: int = Field(0, ge=0)
    rejects: dict[str, int] = Field(default_factory=dict)
    details: dict[str, JSONValue] = Field(default_factory=dict)


class RpcRequest(Message):
    """Request on a service's ``rpc`` queryable: a method name and its parameters."""

    method: str = Field(max_length=64)
    params: dict[str, JSONValue] = Field(default_factory=dict)


class RpcReply(Message):
    MAX_BYTES: ClassVar[int] = 4 * 1024 * 1024
    ok: bool
    result: dict[str, JSONValue] = Field(default_factory=dict)
    error: str = Field("", max_length=4096)


#: Every message class by name: the codec tags payloads with it and the monitor resolves it.
SCHEMAS: dict[str, type[Message]] = {
    cls.__name__: cls
    for cls in (
        JointState, JointCommand, CameraFrameMeta, TrackerPose, GloveState, PedalEvent, WristTarget,
        HandTarget, ActionChunk, ControlMode, InterventionEvent, TaskState, EpisodeEvent, CurationJob,
        CurationProgress, TrainerMetrics, ServiceStatus, RpcRequest, RpcReply,
    )
}
