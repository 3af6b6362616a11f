"""How the arbiter gets action chunks in one process (evaluation, DAgger) rather than over the bus.

The arbiter calls ``request(req, state, t)`` when the RTC schedule asks for a chunk and ``poll(t)``
every tick. In process, inference runs at once (simulated time stands still while the model
thinks) and the chunk is *delivered* ``latency_steps`` action steps later, so the executor sees
exactly the deployment timing (the paper's d = 4) however fast or slow the CPU is.

- :class:`FunctionPolicy`: any ``fn(step, state, prefix) -> (h, 48)`` absolute chunk (tests, scripted
  baselines); :func:`replay_policy`: a recorded target series sent back as chunks (the ceiling of
  imitation, ``benchmarks/replay_ceiling.py``);
- :class:`RuntimePolicy`: a :class:`services.policy.runtime.PolicyRuntime` (the served model, no bus),
  fed the cameras at 30 Hz by the stack (``observe``) on simulated time.
- Over the bus: :class:`services.teleop.arbiter_service.BusPolicy` (PolicyClient).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np

from services.teleop.rtc import ChunkRequest
from shared.layout import CONTROL_HZ


class _Delayed:
    """Delivers a chunk requested at action step s once the clock reaches step s + latency.

    Steps are ``floor(t * action_hz)`` with ``t`` from the episode start, as the arbiter counts them
    in the in-process stack, so the arrival lands exactly on the first tick of the due step.
    """

    def __init__(self, latency_steps: int, action_hz: float) -> None:
        self.latency = int(latency_steps)
        self.hz = float(action_hz)
        self._queue: list[tuple[int, Any]] = []
        self.counts: Counter[str] = Counter()

    def _push(self, step: int, chunk: Any) -> None:
        self._queue.append((step + self.latency, chunk))

    def poll(self, t: float) -> list[Any]:
        now = int(np.floor(t * self.hz + 1e-6))
        due = [c for when, c in self._queue if when <= now]
        self._queue = [(when, c) for when, c in self._queue if when > now]
        return due

    def reset(self) -> None:
        self._queue.clear()


class FunctionPolicy(_Delayed):
    """Chunks from a plain function; delivered ``latency_steps`` action steps after the request."""

    def __init__(self, fn: Callable[[int, np.ndarray, np.ndarray], np.ndarray], latency_steps: int = 4,
                 action_hz: float = CONTROL_HZ) -> None:
        super().__init__(latency_steps, action_hz)
        self.fn = fn

    def request(self, req: ChunkRequest, state: np.ndarray, t: float) -> None:
        self.counts["requests"] += 1
        self._push(req.step, (req.step, np.asarray(self.fn(req.step, state, req.prefix), dtype=np.float64)))


def replay_policy(targets: np.ndarray, latency_steps: int = 4, horizon: int = 32) -> FunctionPolicy:
    """What a perfect imitation of ``targets`` ((T, 48) absolute, camera frame, one per action step)
    would send: ``targets[s:s+horizon]`` at a request for step s (the last repeats past the end), with
    the committed prefix kept as the robot is already executing it."""
    cam = np.asarray(targets, dtype=np.float64)

    def chunk(step: int, state: np.ndarray, prefix: np.ndarray) -> np.ndarray:
        a = cam[np.minimum(np.arange(step, step + horizon), len(cam) - 1)].copy()
        a[: len(prefix)] = prefix
        return a

    return FunctionPolicy(chunk, latency_steps=latency_steps)


class RuntimePolicy(_Delayed):
    """A :class:`~services.policy.runtime.PolicyRuntime` driven on simulated time."""

    def __init__(self, runtime: Any, latency_steps: int = 4, action_hz: float = CONTROL_HZ,
                 instruction: str | None = None) -> None:
        super().__init__(latency_steps, action_hz)
        self.runtime = runtime
        self._now = 0.0
        runtime.clock = lambda: self._now  # frame ages are judged on simulated time
        self.instruction = instruction
        self.last_chunk: Any = None  # the latest chunk inferred (evaluation diagnostics read its point)
        #: steer by pointing: called at each request for a normalised head-image point, or None (the
        #: policy's own act point); the evaluator's --oracle-point gives the simulator's true point
        self.point_source: Callable[[], tuple[float, float] | None] | None = None

    def set_instruction(self, text: str) -> None:
        if self.instruction is None:
            self.runtime.set_instruction(text)

    def observe(self, frames: dict[str, Any], t: float) -> None:
        self._now = t
        for cam, f in frames.items():
            self.runtime.observe_frame(cam, f.rgb, f.K, t=t, stamp_ns=int(t * 1e9))
            if cam == "head" and getattr(f, "depth", None) is not None and getattr(self.runtime, "wants_depth", False):
                self.runtime.observe_depth(cam, f.depth, t=t)

    def request(self, req: ChunkRequest, state: np.ndarray, t: float) -> None:
        from services.policy.protocol import InferenceRequest, RequestError

        self._now = t
        self.counts["requests"] += 1
        try:
            ir = InferenceRequest(robot_id=self.runtime.robot_id, step=req.step, state=state, delay=req.delay,
                                  prefix=req.prefix if req.delay else np.zeros((0, 48)), instruction=self.instruction,
                                  point=self.point_source() if self.point_source is not None else None)
            chunk = self.runtime.infer(ir)
            self.last_chunk = chunk
            self._push(req.step, chunk)
        except RequestError as e:
            self.counts[f"refused_{e.cause}"] += 1

    def reset(self, seed: int | None = None) -> None:
        super().reset()
        self.last_chunk = None
        self.runtime.reset(seed)
