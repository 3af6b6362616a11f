"""The policy server's request protocol, shared by the server and the robot-side client.

Torch-free and model-free on purpose: the robot side imports this (and :mod:`client`) only.

A robot asks for a chunk with an :class:`InferenceRequest` sent as ``RpcRequest(method="infer",
params=request.to_params())`` on ``egosteer/<robot>/rpc/policy``. The request says *when* the chunk
starts (``step``, the control step whose state it carries), *what the robot is committed to*
(``prefix``: the ``delay`` absolute actions it will execute at steps ``step .. step+delay-1`` while
the policy thinks, in the camera frame), and the current 48-D state in the camera frame. The server
answers at once (queued or refused) and later publishes an :class:`~shared.schemas.ActionChunk` on
``egosteer/<robot>/policy/chunk`` with ``start_step = step``; its first ``delay`` actions are that
prefix, made relative to ``reference_state``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shared.layout import CHUNK_HORIZON, STATE_DIM

#: how a chunk meets the committed prefix (:class:`services.policy.runtime.PolicyRuntime`): "rtc"
#: conditions on it (training-time RTC), "naive" pastes it over an unconditioned chunk, "guided"
#: guides an unconditioned chunk toward it and the previous plan (inference-time RTC)
PREFIX_MODES = ("rtc", "naive", "guided")

SERVICE_NAME = "policy"
INFER_METHOD = "infer"
RESET_METHOD = "reset"
#: ``benchmark {"n": chunks}``: time chunks on the server's worker (result in ``status``)
BENCHMARK_METHOD = "benchmark"
#: the most chunks one benchmark times
MAX_BENCHMARK_CHUNKS = 32
MAX_INSTRUCTION_CHARS = 2048

#: Why a request or an input was refused; stable strings (they are status counters).
REJECT_CAUSES = (
    "bad_request",  # malformed params, non-finite numbers, wrong shapes
    "unknown_robot",  # robot_id is not the one this server serves
    "delay_too_large",  # more than the checkpoint was trained for
    "no_instruction",  # nothing valid to condition on
    "bad_instruction",  # empty or over the context budget
    "missing_frames",  # a required camera never delivered a frame
    "stale_frames",  # the newest frame of a required camera is too old
    "bad_frame",  # wrong encoding or shape for the model
    "superseded",  # a newer request replaced this one before it ran
    "inference_error",  # the model raised (logged with a traceback)
)


class RequestError(ValueError):
    """A refused request; ``cause`` is one of :data:`REJECT_CAUSES`."""

    def __init__(self, cause: str, msg: str) -> None:
        assert cause in REJECT_CAUSES, cause
        super().__init__(f"{cause}: {msg}")
        self.cause = cause


def _array(v: Any, shape: tuple[int | None, ...], name: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise RequestError("bad_request", f"{name} is not numeric: {e}") from None
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
        raise RequestError("bad_request", f"{name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise RequestError("bad_request", f"{name} contains NaN or Inf")
    return a


@dataclass
class InferenceRequest:
    robot_id: str
    step: int  # control step (30 Hz) of ``state``; the chunk's first action executes at this step
    state: np.ndarray  # (48,) current state in the camera frame c_t
    delay: int = 0
    prefix: np.ndarray = field(default_factory=lambda: np.zeros((0, STATE_DIM)))  # (delay, 48) absolute, c_t
    instruction: str | None = None  # overrides the instruction topic when given
    request_id: int = 0
    stamp_ns: int = 0
    #: steer by pointing: a normalised head-image (u, v) in [0, 1] used instead of the policy's own act
    #: point (checkpoints with ``act_point``; an operator's click, or the evaluator's ``--oracle-point``)
    point: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.robot_id, str) or not self.robot_id:
            raise RequestError("bad_request", "robot_id must be a non-empty string")
        for name in ("step", "delay", "request_id", "stamp_ns"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise RequestError("bad_request", f"{name} must be a non-negative integer, got {v!r}")
            setattr(self, name, int(v))
        if self.delay >= CHUNK_HORIZON:
            raise RequestError("delay_too_large", f"delay {self.delay} >= horizon {CHUNK_HORIZON}")
        self.state = _array(self.state, (STATE_DIM,), "state")
        self.prefix = _array(self.prefix, (None, STATE_DIM), "prefix") if len(self.prefix) else np.zeros((0, STATE_DIM))
        if len(self.prefix) != self.delay:
            raise RequestError("bad_request", f"prefix has {len(self.prefix)} actions but delay is {self.delay}")
        if self.instruction is not None and (
            not isinstance(self.instruction, str) or len(self.instruction) > MAX_INSTRUCTION_CHARS
        ):
            raise RequestError("bad_instruction", "instruction must be a string of at most 2048 characters")
        if self.point is not None:
            try:
                u, v = (float(x) for x in self.point)
            except (TypeError, ValueError):
                raise RequestError("bad_request", "point must be two numbers (u, v)") from None
            if not (0.0 <= u <= 1.0 and 0.0 <= v <= 1.0):
                raise RequestError("bad_request", f"point {self.point!r} outside the image ([0, 1] x [0, 1])")
            self.point = (u, v)

    def to_params(self) -> dict[str, Any]:
        """msgpack-able params of ``RpcRequest(method="infer")``."""
        out: dict[str, Any] = {
            "robot_id": self.robot_id,
            "step": self.step,
            "state": [float(x) for x in self.state],
            "delay": self.delay,
            "prefix": [[float(x) for x in row] for row in self.prefix],
            "request_id": self.request_id,
            "stamp_ns": self.stamp_ns,
        }
        if self.instruction is not None:
            out["instruction"] = self.instruction
        if self.point is not None:
            out["point"] = list(self.point)
        return out

    @classmethod
    def from_params(cls, params: Any) -> "InferenceRequest":
        if not isinstance(params, dict):
            raise RequestError("bad_request", "params must be a map")
        allowed = {"robot_id", "step", "state", "delay", "prefix", "instruction", "request_id", "stamp_ns", "point"}
        unknown = set(params) - allowed
        if unknown:
            raise RequestError("bad_request", f"unknown fields {sorted(unknown)[:5]}")
        for req in ("robot_id", "step", "state"):
            if req not in params:
                raise RequestError("bad_request", f"missing {req!r}")
        prefix = params.get("prefix") or []
        return cls(
            robot_id=params["robot_id"],
            step=params["step"],
            state=params["state"],
            delay=params.get("delay", 0),
            prefix=prefix if len(prefix) else np.zeros((0, STATE_DIM)),
            instruction=params.get("instruction"),
            request_id=params.get("request_id", 0),
            stamp_ns=params.get("stamp_ns", 0),
            point=params.get("point"),
        )
