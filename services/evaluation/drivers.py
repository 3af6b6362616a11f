"""Policy drivers for in-process evaluation: the real PolicyRuntime on simulated time.

:class:`InProcessPolicy` implements the arbiter's ``PolicyDriver`` protocol. Inference runs on the
observation at request time (as the asynchronous server does) and its chunk is delivered
``latency_steps`` action steps later on the simulation clock, so the RTC schedule is exercised
exactly as at deployment (d = 4) while the whole episode runs faster than real time and is
reproducible. The wall-clock time of every inference is recorded too.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from services.policy.protocol import InferenceRequest, RequestError
from services.teleop.rtc import ChunkRequest
from shared.schemas import ActionChunk


class InProcessPolicy:
    def __init__(self, runtime: Any, *, latency_steps: int = 4, action_dt: float = 1 / 30,
                 instruction: Callable[[], str] | None = None, robot_id: str | None = None):
        self.runtime = runtime
        self.latency_steps = int(latency_steps)
        self.action_dt = float(action_dt)
        self.instruction = instruction
        self.robot_id = robot_id or runtime.robot_id
        self._now = 0.0
        runtime.clock = lambda: self._now  # frame ages on the simulation clock
        self._due: list[tuple[float, ActionChunk]] = []
        self._instruction_set: str | None = None
        self.infer_wall_s: list[float] = []
        self.refusals: list[str] = []

    def reset(self) -> None:
        self.runtime.reset()
        self._due.clear()
        self._instruction_set = None

    def observe(self, frames: dict[str, Any], t: float) -> None:
        self._now = t
        for cam, f in frames.items():
            self.runtime.observe_frame(cam, f.rgb, f.K, t=t)

    def request(self, req: ChunkRequest, state: np.ndarray, t: float) -> None:
        self._now = t
        if self.instruction is not None:
            text = self.instruction()
            if text != self._instruction_set:
                self.runtime.set_instruction(text)
                self._instruction_set = text
        t0 = time.perf_counter()
        try:
            chunk = self.runtime.infer(InferenceRequest(self.robot_id, step=req.step, state=state, delay=req.delay,
                                                        prefix=req.prefix))
        except RequestError as e:
            self.refusals.append(e.cause)
            return
        self.infer_wall_s.append(time.perf_counter() - t0)
        self._due.append((t + self.latency_steps * self.action_dt - 1e-9, chunk))

    def poll(self, t: float) -> list[ActionChunk]:
        self._now = t
        ready = [c for due, c in self._due if due <= t]
        self._due = [(due, c) for due, c in self._due if due > t]
        return ready
