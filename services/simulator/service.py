"""The simulator as a bus service: a thin, real-time-paced wrapper over :class:`Simulator`.

Publishes (topics of ``shared.bus.topics``): joint state at 100 Hz, head and chest RGB and depth at
30 Hz (raw frames, shared memory where the peers share a host), task state at 10 Hz and on every
reset. Consumes joint commands (latest wins, applied at the next control step). The ``rpc/simulator``
queryable serves ``reset``, ``tasks``, ``privileged``, ``observe``, ``pause``, ``resume``, ``step``,
``set_rtf`` (the pace, while it runs) and the runner's ``status`` (with the measured real-time factor).

All simulator access happens on the service's own loop thread (MuJoCo data and the GL context are
not thread-safe); RPC handlers hand requests to that thread and wait for the answer.
"""

from __future__ import annotations

import queue
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

import numpy as np

from services.simulator.core import InvalidCommand, Simulator
from services.simulator.tasks import TASKS
from shared import schemas
from shared.service import Service

RPC_TIMEOUT_S = 20.0
#: the range ``rtf`` and ``set_rtf`` accept (x real time)
RTF_RANGE = (0.01, 10.0)


def parse_rtf(value: Any) -> float:
    """A real-time factor in :data:`RTF_RANGE`; ValueError with the range otherwise."""
    try:
        rtf = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"rtf must be a number, got {value!r}") from None
    if not RTF_RANGE[0] <= rtf <= RTF_RANGE[1]:
        raise ValueError(f"rtf must be in [{RTF_RANGE[0]:g}, {RTF_RANGE[1]:g}] x real time, got {value!r}")
    return rtf


def jsonable(x: Any) -> Any:
    """numpy scalars and arrays to plain Python (RPC replies are msgpack of plain data)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


class SimulatorService(Service):
    name = "simulator"

    def __init__(self, node: Any, *, task: str = "pick_up_object", seed: int = 0, width: int = 320, height: int = 240,
                 cameras: str | list[str] = "head,chest", depth: bool = True, render: bool = True,
                 state_hz: float = 100.0, camera_hz: float = 30.0, task_hz: float = 10.0, realtime: bool = True,
                 rtf: float = 1.0, paused: bool = False, **options: Any) -> None:
        super().__init__(node, **options)
        cams = cameras.split(",") if isinstance(cameras, str) else list(cameras)
        self.sim = Simulator(image_size=(int(width), int(height)) if render else None, cameras=cams, depth=bool(depth))
        self.task_name, self.seed = task, int(seed)
        self.state_period = 1.0 / float(state_hz)
        self.camera_period = 1.0 / float(camera_hz)
        self.task_period = 1.0 / float(task_hz)
        self.realtime, self.target_rtf = bool(realtime), parse_rtf(rtf)
        self.paused = bool(paused)
        self._requests: queue.Queue[tuple[Callable[[], Any], Future]] = queue.Queue()
        self._cmd_lock = threading.Lock()
        self._pending_cmd: np.ndarray | None = None
        self.counters = {"commands_received": 0, "commands_applied": 0, "commands_invalid": 0, "joint_states": 0,
                         "frames": 0, "task_states": 0, "overruns": 0}
        self.rtf_measured = 0.0
        self.render_ms = 0.0
        self.step_ms = 0.0
        self.episode_id = ""

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        t = self.node.topics
        self.pub_state = self.node.publisher(t.joint_state, schemas.JointState, express=True)
        self.pub_task = self.node.publisher(t.task_state, schemas.TaskState)
        self.pub_frames = {}
        if self.sim.image_size is not None:
            for cam in self.sim.cameras:
                self.pub_frames[cam] = (self.node.frame_publisher(t.camera_rgb(cam)),
                                        self.node.frame_publisher(t.camera_depth(cam)) if self.sim.depth else None)
        self.node.subscribe(t.joint_command, schemas.JointCommand, self._on_command)
        self._seq = {"state": 0, "task": 0, "frame": 0}

    def _on_command(self, msg: schemas.JointCommand) -> None:
        # Zenoh's thread: only store; the loop applies it (validated already: shape 26, finite).
        with self._cmd_lock:
            self._pending_cmd = msg.position
            self.counters["commands_received"] += 1

    def run(self, stop: threading.Event) -> None:
        self._do_reset(self.task_name, self.seed, None)
        dt = self.sim.control_dt
        wall_next = time.monotonic()
        window: deque[tuple[float, float]] = deque(maxlen=400)  # (wall, sim) over ~4 s
        next_state = next_frame = next_task = last_time = 0.0
        while not stop.is_set():
            self._serve_requests(timeout=0.05 if self.paused else 0.0)
            if self.paused:
                wall_next = time.monotonic()
                window.clear()
                continue
            if self.sim.time + 1e-9 < last_time:  # a reset rewound the clock: publish on the new one at once
                next_state = next_frame = next_task = 0.0
            self._apply_command()
            t0 = time.perf_counter()
            self.sim.step()
            self.step_ms = 0.98 * self.step_ms + 0.02 * (time.perf_counter() - t0) * 1e3
            now = last_time = self.sim.time
            if now + 1e-9 >= next_state:
                self._publish_state()
                next_state = now + self.state_period - 1e-9
            if self.pub_frames and now + 1e-9 >= next_frame:
                self._publish_frames()
                next_frame += self.camera_period
                if next_frame < now:  # fell behind by more than a frame: skip, do not burst
                    next_frame = now + self.camera_period
            if now + 1e-9 >= next_task:
                self._publish_task()
                next_task = now + self.task_period
            wall = time.monotonic()
            window.append((wall, now))
            if len(window) > 10 and window[-1][0] > window[0][0]:
                self.rtf_measured = (window[-1][1] - window[0][1]) / (window[-1][0] - window[0][0])
            if self.realtime:
                wall_next += dt / self.target_rtf
                delay = wall_next - time.monotonic()
                if delay > 0:
                    stop.wait(delay)
                elif delay < -0.25:  # a stall (e.g. a reset): resynchronise instead of racing to catch up
                    self.counters["overruns"] += 1
                    wall_next = time.monotonic()

    def close(self) -> None:
        # fail pending RPCs rather than leaving callers waiting for a dead loop
        while not self._requests.empty():
            _, fut = self._requests.get_nowait()
            fut.set_exception(RuntimeError("simulator stopping"))
        self.sim.close()

    # ------------------------------------------------------------------ loop helpers
    def _apply_command(self) -> None:
        with self._cmd_lock:
            cmd, self._pending_cmd = self._pending_cmd, None
        if cmd is None:
            return
        try:
            self.sim.set_targets(cmd)
            self.counters["commands_applied"] += 1
        except InvalidCommand as e:  # counted by cause in sim.stats; log once per cause
            self.counters["commands_invalid"] += 1
            if self.sim.stats.rejected[e.cause] == 1:
                self.log.warning("rejected joint command (%s): %s", e.cause, e)

    def _publish_state(self) -> None:
        js = self.sim.joint_state()
        self.pub_state.put(schemas.JointState(seq=self._seq["state"], position=js.position, velocity=js.velocity,
                                              sim_time=self.sim.time))
        self._seq["state"] += 1
        self.counters["joint_states"] += 1

    def _publish_frames(self) -> None:
        t0 = time.perf_counter()
        frames = self.sim.render()
        self.render_ms = 0.9 * self.render_ms + 0.1 * (time.perf_counter() - t0) * 1e3 if self.render_ms else \
            (time.perf_counter() - t0) * 1e3
        w, h = self.sim.image_size  # type: ignore[misc]
        seq = self._seq["frame"]
        for cam, f in frames.items():
            rgb_pub, depth_pub = self.pub_frames[cam]
            meta = dict(seq=seq, camera=cam, width=w, height=h, K=f.K, T_c_w=f.T_c_w, sim_time=self.sim.time)
            rgb_pub.put(f.rgb, schemas.CameraFrameMeta(encoding="rgb8", **meta))
            if depth_pub is not None and f.depth is not None:
                depth_pub.put(f.depth, schemas.CameraFrameMeta(encoding="depth32f", **meta))
        self._seq["frame"] += 1
        self.counters["frames"] += 1

    def _task_msg(self) -> schemas.TaskState:
        s = self.sim.task_state()
        return schemas.TaskState(task=s.name, seed=s.seed, episode_id=self.episode_id, step=self.sim.steps,
                                 sim_time=s.elapsed, instruction=s.instruction, success=s.success,
                                 progress=min(1.0, max(0.0, s.progress)), done=s.done, time_limit_s=s.time_limit)

    def _publish_task(self) -> None:
        self.pub_task.put(self._task_msg())
        self._seq["task"] += 1
        self.counters["task_states"] += 1

    def _serve_requests(self, timeout: float) -> None:
        try:
            fn, fut = self._requests.get(timeout=timeout) if timeout > 0 else self._requests.get_nowait()
        except queue.Empty:
            return
        while True:
            if fut.set_running_or_notify_cancel():
                try:
                    fut.set_result(fn())
                except Exception as e:  # noqa: BLE001 - the caller gets the error as its reply
                    # Drop this thread's frames: they hold ``fut``, and a cycle through the exception
                    # would keep Zenoh's Query alive (the caller's get then waits for its timeout).
                    fut.set_exception(e.with_traceback(None))
            fn = fut = None  # type: ignore[assignment]
            try:
                fn, fut = self._requests.get_nowait()
            except queue.Empty:
                return

    def _on_loop(self, fn: Callable[[], Any]) -> Any:
        """Run ``fn`` on the loop thread and return its result (or raise its error)."""
        fut: Future | None = Future()
        self._requests.put((fn, fut))
        try:
            return fut.result(timeout=RPC_TIMEOUT_S)
        finally:
            fut = None  # break the frame -> future -> exception -> traceback -> frame cycle (see above)

    def _do_reset(self, task: str, seed: int, level: int | None) -> dict[str, Any]:
        self.sim.reset(task, seed, instruction_level=level)
        self.task_name, self.seed = task, seed
        self.episode_id = f"{task}-{seed}-{uuid.uuid4().hex[:8]}"
        with self._cmd_lock:
            self._pending_cmd = None  # a command for the previous episode must not move this one
        self._publish_state()
        self._publish_task()
        if self.pub_frames:
            self._publish_frames()
        t = self.sim.task
        assert t is not None
        return {"task": t.name, "seed": seed, "episode_id": self.episode_id, "instruction": self.sim.instruction,
                "category": t.category.value, "hand": t.hand, "time_limit": t.time_limit}

    # ------------------------------------------------------------------ rpc
    def rpc_methods(self) -> dict[str, Callable[[dict[str, Any]], dict[str, Any]]]:
        return {"reset": self.rpc_reset, "tasks": self.rpc_tasks, "privileged": self.rpc_privileged,
                "observe": self.rpc_observe, "pause": self.rpc_pause, "resume": self.rpc_resume, "step": self.rpc_step,
                "set_rtf": self.rpc_set_rtf}

    def rpc_reset(self, params: dict[str, Any]) -> dict[str, Any]:
        """``{"task": name, "seed": int, "instruction_level": 1..3 (optional)}``; unknown names list the valid ones."""
        task = params.get("task", self.task_name)
        seed = params.get("seed", 0)
        level = params.get("instruction_level")
        return self._on_loop(lambda: self._do_reset(task, seed, level))

    def rpc_tasks(self, params: dict[str, Any]) -> dict[str, Any]:
        return {"tasks": [{"name": n, "category": c.category.value, "time_limit": c.time_limit, "summary": c.summary,
                           "success_rule": c.success_rule} for n, c in sorted(TASKS.items())]}

    def rpc_privileged(self, params: dict[str, Any]) -> dict[str, Any]:
        return self._on_loop(lambda: jsonable(self.sim.privileged()))

    def _observation(self) -> dict[str, Any]:
        js = self.sim.joint_state()
        return jsonable({"sim_time": self.sim.time, "step": self.sim.steps, "position": js.position,
                         "velocity": js.velocity, "target": js.target, "state": self.sim.hand_state(),
                         "task": self._task_msg().model_dump(mode="json")})

    def rpc_observe(self, params: dict[str, Any]) -> dict[str, Any]:
        return self._on_loop(self._observation)

    def rpc_set_rtf(self, params: dict[str, Any]) -> dict[str, Any]:
        """``{"rtf": x}``: pace the physics at ``x`` times real time from the next step on. Why: a
        stack whose control runs on simulated time slows the simulator until its slowest service (the
        policy on a small CPU) keeps its deadlines in simulated seconds (``egosteer demo``)."""
        rtf = parse_rtf(params.get("rtf"))
        if not self.realtime:
            raise ValueError("this simulator runs as fast as it can (realtime=false): it has no pace to set")

        def apply() -> dict[str, Any]:
            was, self.target_rtf = self.target_rtf, rtf
            return {"rtf": rtf, "was": was, "sim_time": self.sim.time}
        return self._on_loop(apply)

    def rpc_pause(self, params: dict[str, Any]) -> dict[str, Any]:
        def pause() -> dict[str, Any]:
            self.paused = True
            return {"paused": True, "sim_time": self.sim.time}
        return self._on_loop(pause)

    def rpc_resume(self, params: dict[str, Any]) -> dict[str, Any]:
        def resume() -> dict[str, Any]:
            self.paused = False
            return {"paused": False, "sim_time": self.sim.time}
        return self._on_loop(resume)

    def rpc_step(self, params: dict[str, Any]) -> dict[str, Any]:
        """While paused: ``{"n": control steps, "targets": 26 numbers (optional)}``; returns the observation."""
        n = int(params.get("n", 1))
        if not 1 <= n <= 10_000:
            raise ValueError(f"n must be in [1, 10000], got {n}")
        targets = params.get("targets")

        def step() -> dict[str, Any]:
            if not self.paused:
                raise RuntimeError("step is only available while paused (call pause first)")
            if targets is not None:
                self.sim.set_targets(targets)
            self.sim.step(n=n)
            self._publish_state()
            self._publish_task()
            return self._observation()
        return self._on_loop(step)

    def status_details(self) -> dict[str, Any]:
        return jsonable({
            "task": self.task_name, "seed": self.seed, "episode_id": self.episode_id,
            "sim_time": self.sim.data.time if self.sim.data is not None else 0.0,
            "mode": "paused" if self.paused else ("realtime" if self.realtime else "free-running"),
            "real_time_factor": round(self.rtf_measured, 3), "target_rtf": self.target_rtf,
            "image_size": list(self.sim.image_size) if self.sim.image_size else None,
            "cameras": list(self.sim.cameras), "render_ms": round(self.render_ms, 2), "step_ms": round(self.step_ms, 3),
            **self.counters, "sim": self.sim.stats.as_dict(),
        })
