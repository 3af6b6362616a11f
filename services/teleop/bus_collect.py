"""Scripted demonstrations over the bus, in real time: every stage is a Zenoh service.

One process hosts (each on its own thread, each with its own Zenoh session): a router on a free
loopback port (unless ``connect`` names one), the simulator service (real-time paced), the
controller, the arbiter and the recorder services, and the glove-bridge loop driven by the scripted
operator. Tracker poses, glove angles, wrist/hand targets, joint commands and camera frames all
travel over Zenoh, exactly as with separate processes; only the operator looks at the simulator
object directly (its privileged view of the scene, as a person looks at the table).

Episode control is by RPC: ``simulator.reset`` -> ``arbiter.start`` -> ``recorder.begin`` -> the
operator acts until the task state reports success (or the operator gives up, or the time limit)
-> ``recorder.end``.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from services.teleop.collect import CollectSummary
from services.teleop.stack import EpisodeResult


class _Holder:
    """A service factory for :func:`run_service` that keeps the instance it built."""

    def __init__(self, cls: type, **defaults: Any) -> None:
        self.cls = cls
        self.name = cls.name
        self.instance: Any = None
        self.defaults = defaults

    def __call__(self, node: Any, **options: Any) -> Any:
        self.instance = self.cls(node, **{**self.defaults, **options})
        return self.instance


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def collect_bus(tasks: Iterable[str], episodes: int, *, seed0: int = 0, out_dir: str | Path | None = None,
                keep_failures: bool = False, image_size: tuple[int, int] = (320, 240),
                on_episode: Callable[[EpisodeResult], None] | None = None, connect: str | None = None,
                robot_id: str = "collect", give_up_after: float = 1.5) -> CollectSummary:
    from services.controller.service import ControllerService
    from services.simulator.service import SimulatorService
    from services.teleop.arbiter_service import ArbiterService
    from services.teleop.recorder_service import RecorderService
    from services.teleop.scripted.operator import ScriptedOperator
    from services.teleop.service import publish_signals, teleop_publishers
    from shared import schemas
    from shared.bus.config import BusConfig
    from shared.bus.node import Node
    from shared.service import run_service

    stop = threading.Event()
    threads: list[threading.Thread] = []
    endpoint = connect
    if endpoint is None:
        from services.router.router import RouterService

        endpoint = f"tcp/127.0.0.1:{_free_port()}"
        rcfg = BusConfig(mode="router", listen=(endpoint,), connect=(), robot_id=robot_id)
        threads.append(threading.Thread(target=run_service, args=(RouterService, rcfg, stop, False), daemon=True))
        threads[-1].start()
        time.sleep(0.5)
    cfg = BusConfig(connect=(endpoint,), robot_id=robot_id)
    sim_h = _Holder(SimulatorService, width=image_size[0], height=image_size[1], paused=True)
    holders = [sim_h, _Holder(ControllerService), _Holder(ArbiterService, policy=False),
               _Holder(RecorderService, out_dir=str(out_dir or "runs/bus_collect"), keep_failures=keep_failures)]
    for h in holders:
        t = threading.Thread(target=run_service, args=(h, cfg, stop, False), daemon=True)
        t.start()
        threads.append(t)
    node = Node("collect", cfg)
    summary = CollectSummary()
    t_start = time.perf_counter()
    try:
        missing = node.wait_for([h.name for h in holders], timeout=60)
        if missing:
            raise RuntimeError(f"services did not come up: {missing}")
        pubs = teleop_publishers(node)
        task_state: dict[str, schemas.TaskState] = {}
        node.subscribe(node.topics.task_state, schemas.TaskState, lambda m: task_state.__setitem__("s", m))
        rpc = node.topics.rpc
        for task in tasks:
            for seed in range(seed0, seed0 + episodes):
                wall0 = time.perf_counter()
                node.rpc(rpc("simulator"), "pause", timeout=20)
                info = node.rpc(rpc("simulator"), "reset", {"task": task, "seed": seed}, timeout=20).result
                sim = sim_h.instance.sim
                op = ScriptedOperator(sim, seed)
                node.rpc(rpc("arbiter"), "start", {"mode": "teleop"}, timeout=5)
                node.rpc(rpc("recorder"), "begin", {"task": task, "seed": seed, "driver": "teleop",
                                                    "instruction": info.get("instruction", ""),
                                                    "category": info.get("category", ""), "hand": info.get("hand", "")},
                         timeout=5)
                task_state.clear()
                node.rpc(rpc("simulator"), "resume", timeout=20)
                op.begin(driving=True)
                seq, finished_at, reason, success = 0, None, "timeout", False
                rejects: Counter[str] = Counter()
                period, nxt = 0.01, time.monotonic()
                limit = float(info.get("time_limit", 30.0))
                while True:
                    t = float(sim.time)
                    ts = task_state.get("s")
                    if ts is not None and ts.success:
                        success, reason = True, "success"
                        break
                    if t >= limit - 0.02:
                        break
                    wrists = {s: np.eye(4) for s in ("left", "right")}
                    sig = op.step(t, wrists, {s: np.zeros(6) for s in ("left", "right")})
                    seq = publish_signals(pubs, sig, seq, rejects)
                    if op.finished:
                        finished_at = t if finished_at is None else finished_at
                        if t - finished_at >= give_up_after:
                            reason = "gave_up"
                            break
                    nxt += period
                    time.sleep(max(0.0, nxt - time.monotonic()))
                node.rpc(rpc("simulator"), "pause", timeout=20)
                if not success:
                    success = bool(sim.success())
                    reason = "success" if success else reason
                node.rpc(rpc("recorder"), "end", {"success": success, "reason": reason}, timeout=30)
                res = EpisodeResult(task, seed, success, reason, float(sim.time), time.perf_counter() - wall0,
                                    int(sim.steps), 0, instruction=str(info.get("instruction", "")))
                summary.results.append(res)
                if on_episode is not None:
                    on_episode(res)
        rec = holders[-1].instance
        summary.shards = list(rec.writer.shards) if rec is not None else []
    finally:
        stop.set()
        node.close()
        for t in threads:
            t.join(timeout=10)
    summary.wall_s = time.perf_counter() - t_start
    return summary
