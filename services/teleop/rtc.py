"""Real-time chunking on the robot side: execute action chunks with no pauses (paper appendix C).

Deployment schedule (DESIGN.md section 5): the policy predicts h = 32 steps; the executor keeps the
first ``keep`` = 12; the first ``delay`` = 4 of those are the *committed prefix* (actions that were
already decided and execute while inference runs), so each cycle adds ``keep - delay`` = 8 new
steps. A request is issued at step s carrying the planned actions for s..s+d-1; its chunk must
arrive within d steps. The rest of each chunk (steps keep..h-1) is kept as a fallback, so a late
chunk costs accuracy, not a pause.

Seam blending (``blend`` > 0, off by default): a learned model's first new step is never exactly
where the previous chunk was heading, and a step of a few millimetres every ``keep - delay`` steps
is a jerk spike at every seam. With blending, the first ``blend`` new steps of a chunk cross-fade
from the previous chunk's plan (which continues its own prefix smoothly) to the new chunk on a
raised-cosine ramp, so the switch is spread over ``blend`` steps instead of one. The committed
prefix of the next request is read from the blended plan: the model is conditioned on what will
really execute.

This module is pure (no bus, no clock): the arbiter calls :meth:`ChunkExecutor.tick` once per
action step (30 Hz) and :meth:`ChunkExecutor.on_chunk` when a chunk arrives.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shared.layout import CHUNK_HORIZON, STATE_DIM


@dataclass(frozen=True)
class RtcSchedule:
    horizon: int = CHUNK_HORIZON
    keep: int = 12
    delay: int = 4
    blend: int = 0  # new steps cross-faded from the previous chunk's plan (0: switch at once)

    def __post_init__(self) -> None:
        if not 0 <= self.delay < self.keep <= self.horizon:
            raise ValueError(f"need 0 <= delay < keep <= horizon, got {self}")
        if not 0 <= self.blend <= self.horizon - self.delay:
            raise ValueError(f"need 0 <= blend <= horizon - delay, got {self}")

    def blend_weight(self, k: int) -> float:
        """Weight of the new chunk at its ``k``-th new step (raised cosine, 1 from ``blend`` on)."""
        if k >= self.blend:
            return 1.0
        return float(0.5 - 0.5 * np.cos(np.pi * (k + 1) / (self.blend + 1)))

    @property
    def execute(self) -> int:
        """New steps per inference cycle."""
        return self.keep - self.delay


@dataclass(frozen=True)
class ChunkRequest:
    """What the executor asks the policy for: a chunk starting at ``step`` honouring ``prefix``."""

    step: int
    delay: int
    prefix: np.ndarray  # (delay, 48) absolute committed actions for steps step..step+delay-1


@dataclass
class ExecutorStats:
    ticks: int = 0
    executed: int = 0  # ticks that executed a fresh chunk action
    idle_ticks: int = 0  # ticks with no planned action: an execution pause
    chunks: int = 0
    late_chunks: int = 0  # arrived after their first new step was due
    stale_chunks: int = 0  # answered no outstanding request (or an old one): dropped
    bad_chunks: int = 0  # wrong shape or prefix not honoured: dropped
    fallback_steps: int = 0  # steps executed from an older chunk's tail
    blended_steps: int = 0  # planned steps cross-faded from the previous plan (schedule.blend)
    startup_ticks: int = 0


STARTUP, HOLD = -1, -2  # chunk ids of planned steps that hold the start state / the last target


@dataclass
class _Planned:
    action: np.ndarray
    chunk_id: int
    fallback: bool


class ChunkExecutor:
    """Plans absolute 48-D targets per action step from a stream of chunks."""

    def __init__(self, schedule: RtcSchedule | None = None, prefix_atol: float = 1e-3):
        self.schedule = schedule or RtcSchedule()
        self.prefix_atol = prefix_atol
        self.stats = ExecutorStats()
        self._plan: dict[int, _Planned] = {}
        self._pending: dict[int, ChunkRequest] = {}
        self._next_request: int | None = None
        self._last: np.ndarray | None = None
        self._step = -1
        self._chunk_seq = 0
        self.last_chunk_id = -1
        self.last_fresh = False

    # ------------------------------------------------------------------ control
    def start(self, step: int, state: np.ndarray) -> ChunkRequest:
        """Begin at ``step`` holding ``state``: the first request's prefix is the current state, so the
        robot holds still for ``delay`` steps while the first chunk is computed."""
        s = np.asarray(state, dtype=np.float64).reshape(STATE_DIM)
        self._plan.clear()
        self._pending.clear()
        for i in range(self.schedule.delay):
            self._plan[step + i] = _Planned(s.copy(), STARTUP, fallback=False)
        self._last = s.copy()
        self._next_request = step + self.schedule.execute
        self._step = step - 1
        req = ChunkRequest(step, self.schedule.delay, np.stack([s] * self.schedule.delay) if self.schedule.delay else np.zeros((0, STATE_DIM)))
        self._pending[step] = req
        return req

    def stop(self) -> None:
        self._plan.clear()
        self._pending.clear()
        self._next_request = None

    @property
    def running(self) -> bool:
        return self._next_request is not None

    def tick(self, step: int) -> tuple[np.ndarray | None, ChunkRequest | None]:
        """Advance to ``step``: the absolute target to execute and a request to send now, if due.

        While running the target is never None: when nothing fresh is planned the executor holds
        the last target and counts the tick (``startup_ticks`` before the first chunk, else
        ``idle_ticks``, an execution pause). ``last_fresh`` says which it was.
        """
        if step <= self._step:
            raise ValueError(f"steps must increase: {step} after {self._step}")
        self._step = step
        self.stats.ticks += 1
        for old in [k for k in self._plan if k < step]:
            del self._plan[old]
        request = None
        if self._next_request is not None and step >= self._next_request:
            prefix = []
            for i in range(self.schedule.delay):
                p = self._plan.get(step + i)
                if p is None:  # the plan ran dry: promise to hold, and keep that promise
                    p = self._plan[step + i] = _Planned(self._last.copy(), HOLD, fallback=False)
                prefix.append(p.action)
            request = ChunkRequest(step, self.schedule.delay, np.stack(prefix) if prefix else np.zeros((0, STATE_DIM)))
            self._pending[step] = request
            self._next_request = step + self.schedule.execute
        planned = self._plan.pop(step, None)
        if planned is None:
            if not self.running or self._last is None:
                self.last_fresh = False
                return None, request
            planned = _Planned(self._last, HOLD, fallback=False)
        self.last_chunk_id = planned.chunk_id
        self.last_fresh = planned.chunk_id >= 0
        if planned.chunk_id == STARTUP or (planned.chunk_id == HOLD and self._chunk_seq == 0):
            self.stats.startup_ticks += 1
        elif planned.chunk_id == HOLD:
            self.stats.idle_ticks += 1
        else:
            self.stats.executed += 1
            if planned.fallback:
                self.stats.fallback_steps += 1
        self._last = planned.action
        return planned.action, request

    def on_chunk(self, start_step: int, absolute: np.ndarray) -> bool:
        """Merge a chunk (absolute targets (h, 48), first ``delay`` = the prefix). False if dropped."""
        req = self._pending.pop(start_step, None)
        if req is None:
            self.stats.stale_chunks += 1
            return False
        for k in [k for k in self._pending if k < start_step]:
            del self._pending[k]  # an older request can no longer be useful
        a = np.asarray(absolute, dtype=np.float64)
        sch = self.schedule
        if a.ndim != 2 or a.shape[1] != STATE_DIM or a.shape[0] < sch.keep or not np.all(np.isfinite(a)):
            self.stats.bad_chunks += 1
            return False
        if req.delay and not np.allclose(a[: req.delay], req.prefix, atol=self.prefix_atol):
            self.stats.bad_chunks += 1
            return False
        self._chunk_seq += 1
        self.stats.chunks += 1
        if start_step + req.delay <= self._step:
            self.stats.late_chunks += 1
        for i in range(req.delay, a.shape[0]):
            t = start_step + i
            if t <= self._step:
                continue  # already executed from the fallback: never repeat a step
            action = a[i]
            old = self._plan.get(t)
            w = sch.blend_weight(i - req.delay)
            if w < 1.0 and old is not None:
                # linear in all 48 dims: the 6-D rotations of two nearby plans stay close, and every
                # consumer re-orthonormalises a 6-D rotation (shared.geometry rot6d_to_matrix)
                action = old.action + w * (a[i] - old.action)
                self.stats.blended_steps += 1
            self._plan[t] = _Planned(action, self._chunk_seq, fallback=i >= sch.keep)
        return True

    @property
    def last_action(self) -> np.ndarray | None:
        return self._last

    def planned_steps(self) -> list[int]:
        return sorted(self._plan)


@dataclass
class ChunkBoundaryJerk:
    """Jerk at chunk boundaries vs inside chunks (the RTC ablation's smoothness measure)."""

    executed: list[np.ndarray] = field(default_factory=list)
    boundary: list[bool] = field(default_factory=list)

    def add(self, action: np.ndarray, is_first_of_chunk: bool) -> None:
        self.executed.append(np.asarray(action, dtype=np.float64))
        self.boundary.append(is_first_of_chunk)

    def _split(self, dims: slice | np.ndarray | None, dt: float) -> tuple[np.ndarray, np.ndarray]:
        x = np.stack(self.executed)
        if dims is not None:
            x = x[:, dims]
        jerk = np.linalg.norm(np.diff(x, n=3, axis=0), axis=1) / dt**3  # jerk[i] spans steps i..i+3
        b = np.array(self.boundary)
        at_boundary = np.array([b[i + 1 : i + 4].any() for i in range(len(jerk))], dtype=bool)
        return jerk, at_boundary

    def summary(self, dims: slice | np.ndarray | None = None, dt: float = 1 / 30) -> dict[str, float]:
        if len(self.executed) < 4:
            return {"boundary": 0.0, "inside": 0.0, "ratio": 0.0}
        jerk, at_boundary = self._split(dims, dt)
        jb = float(jerk[at_boundary].mean()) if at_boundary.any() else 0.0
        ji = float(jerk[~at_boundary].mean()) if (~at_boundary).any() else 0.0
        return {"boundary": jb, "inside": ji, "ratio": jb / ji if ji > 0 else float("inf")}

    def sums(self, dims: slice | np.ndarray | None = None, dt: float = 1 / 30) -> dict[str, float]:
        """Sums and counts, so that many episodes pool into one boundary/inside ratio."""
        jerk, at_boundary = self._split(dims, dt)
        return {"boundary_sum": float(jerk[at_boundary].sum()), "boundary_n": int(at_boundary.sum()),
                "inside_sum": float(jerk[~at_boundary].sum()), "inside_n": int((~at_boundary).sum())}
