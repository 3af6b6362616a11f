"""Simulator benchmark: physics rate, render cost per camera, and the service's real-time factor.

    python benchmarks/sim.py            # ~1 minute on this 2-core machine
    python benchmarks/sim.py --quick    # fewer tasks, shorter runs

Everything runs pinned to one CPU core (``--cores``) so the numbers mean "one core". Reported:

1. physics: raw ``mj_step`` steps/s per task, and in-process control stepping (10 ms = 5 physics
   steps, task predicates updated) as a real-time factor, with the arms moving (a sinusoid on
   every joint, so nothing sleeps) and idle; target >= 20x without rendering.
2. rendering: ms per frame per camera (RGB + depth, one pass) at 320x240 and 640x480.
3. real-time factor with both cameras at 320x240 at 30 Hz: the in-process service loop, and the
   real Zenoh service on a local router (free-running, so its RTF is its capacity); target >= 1.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from services.simulator.core import Simulator  # noqa: E402
from services.simulator.tasks import TASKS  # noqa: E402


def pin(cores: list[int]) -> None:
    try:
        os.sched_setaffinity(0, set(cores))
    except (AttributeError, OSError):
        pass


def physics(tasks: list[str], seconds: float) -> list[tuple[str, float, float, float]]:
    """(task, raw steps/s, RTF moving, RTF idle) per task."""
    sim = Simulator(image_size=None)
    rows = []
    for name in tasks:
        sim.reset(name, 0)
        m, d = sim.model, sim.data
        n = int(seconds / m.opt.timestep)
        t = time.perf_counter()
        for _ in range(n):
            mujoco.mj_step(m, d)
        raw = n / (time.perf_counter() - t)
        sim.reset(name, 0)
        home = sim.home_targets()
        steps = int(seconds / sim.control_dt)
        phase = np.linspace(0, 2 * np.pi, 26, endpoint=False)
        t = time.perf_counter()
        for k in range(steps):
            q = home + 0.1 * np.sin(2 * np.pi * 0.5 * k * sim.control_dt + phase)
            q[14:] = 0.3 + 0.3 * np.sin(2 * np.pi * 0.5 * k * sim.control_dt + phase[14:])
            sim.step(q)
        moving = steps * sim.control_dt / (time.perf_counter() - t)
        sim.reset(name, 0)
        t = time.perf_counter()
        sim.step(n=steps)
        idle = steps * sim.control_dt / (time.perf_counter() - t)
        rows.append((name, raw, moving, idle))
    return rows


def rendering(reps: int) -> dict[tuple[int, int], dict[str, float]]:
    out = {}
    for size in ((320, 240), (640, 480)):
        sim = Simulator(image_size=size)
        sim.reset("place_in_bowl", 2)
        sim.render()  # build the GL context
        r = sim._renderer
        assert r is not None
        out[size] = {}
        for cam in ("head", "chest"):
            for depth in (True, False):
                t = time.perf_counter()
                for _ in range(reps):
                    r.render(sim.model, sim.data, cam, *size, depth=depth)
                out[size][f"{cam}{'' if depth else ' rgb-only'}"] = (time.perf_counter() - t) / reps * 1e3
        sim.close()
    return out


def loop_rtf(seconds: float, size: tuple[int, int] = (320, 240), camera_hz: float = 30.0) -> tuple[float, float]:
    """The service loop in-process (no bus): step at 100 Hz, render both cameras at 30 Hz. (RTF, render share)."""
    sim = Simulator(image_size=size)
    sim.reset("place_in_bowl", 2)
    home = sim.home_targets()
    next_frame, render_s = 0.0, 0.0
    t0 = time.perf_counter()
    while sim.time < seconds:
        sim.step(home + 0.05 * np.sin(sim.time))
        sim.joint_state()
        if sim.time >= next_frame:
            t = time.perf_counter()
            sim.render()
            render_s += time.perf_counter() - t
            next_frame += 1.0 / camera_hz
    wall = time.perf_counter() - t0
    sim.close()
    return sim.time / wall, render_s / wall


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def service_rtf(seconds: float, realtime: bool) -> dict | None:
    """The real SimulatorService (both cameras, 320x240, 30 Hz) on a local router; its status after ``seconds``."""
    from shared.bus.config import BusConfig
    from shared.bus.node import Node
    from shared.service import run_service
    from services.simulator.service import SimulatorService

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = dict(os.environ, EGOSTEER_ZENOH_MODE="router", EGOSTEER_ZENOH_LISTEN=ep, EGOSTEER_ROBOT_ID="bench")
    mine = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set()
    others = set(range(os.cpu_count() or 1)) - mine or mine  # the router runs beside, not on, our core

    def router_cores() -> None:
        if others:
            os.sched_setaffinity(0, others)

    router = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", ep], env=env, cwd=REPO,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, preexec_fn=router_cores)
    try:
        for _ in range(200):
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.05)
        cfg = BusConfig(connect=(ep,), robot_id="bench")
        stop = threading.Event()
        th = threading.Thread(target=run_service, args=(SimulatorService, cfg, stop), daemon=True,
                              kwargs=dict(install_signals=False, task="place_in_bowl", seed=2, width=320, height=240,
                                          realtime=realtime))
        th.start()
        with Node("bench", cfg) as node:
            if node.wait_for(["simulator"], timeout=30):
                return None
            frames = {"n": 0}
            node.subscribe_frames(node.topics.camera_rgb("head"), lambda a, m, k: frames.__setitem__("n", frames["n"] + 1))
            time.sleep(seconds)
            status = node.rpc(node.topics.rpc("simulator"), "status").result["details"]
            status["head_rgb_received_hz"] = frames["n"] / seconds
        stop.set()
        th.join(15)
        return status
    finally:
        router.terminate()
        router.wait(10)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--cores", default="0", help="CPU cores to pin to (comma-separated)")
    ap.add_argument("--no-bus", action="store_true", help="skip the router-backed service measurement")
    args = ap.parse_args()
    pin([int(c) for c in args.cores.split(",")])
    quick = args.quick
    tasks = ["pick_up_object", "place_in_bowl", "open_drawer", "handover", "wipe_stain"] if quick else sorted(TASKS)
    secs = 1.0 if quick else 2.0

    print(f"# EgoSteer simulator benchmark (MuJoCo {mujoco.__version__}, pinned to cores {args.cores}, "
          f"physics {1 / 0.002:.0f} Hz, control 100 Hz)\n")
    rows = physics(tasks, secs)
    print("## Physics (no rendering)\n")
    print("| task | mj_step steps/s | RTF arms moving | RTF idle |")
    print("|---|---:|---:|---:|")
    for name, raw, moving, idle in rows:
        print(f"| {name} | {raw:,.0f} | {moving:.1f}x | {idle:.1f}x |")
    mv = np.array([r[2] for r in rows])
    print(f"| **all (mean / min)** | {np.mean([r[1] for r in rows]):,.0f} | {mv.mean():.1f}x / {mv.min():.1f}x | "
          f"{np.mean([r[3] for r in rows]):.1f}x |")
    print(f"\ntarget: in-process stepping >= 20x real time -> {'PASS' if mv.mean() >= 20 else 'FAIL'} "
          f"(mean over tasks, arms moving)\n")

    print("## Rendering (ms per frame, one camera, RGB + depth in one pass)\n")
    rend = rendering(10 if quick else 30)
    print("| size | head | chest | head rgb-only | chest rgb-only |")
    print("|---|---:|---:|---:|---:|")
    for size, r in rend.items():
        print(f"| {size[0]}x{size[1]} | {r['head']:.1f} | {r['chest']:.1f} | {r['head rgb-only']:.1f} | "
              f"{r['chest rgb-only']:.1f} |")

    print("\n## Real-time factor, both cameras at 320x240, 30 Hz (RGB + depth)\n")
    rtf, share = loop_rtf(2.0 if quick else 5.0)
    budget = 30 * (rend[(320, 240)]["head"] + rend[(320, 240)]["chest"]) / 1e3
    print(f"- in-process service loop: RTF {rtf:.2f}x (rendering {share * 100:.0f} % of wall time; "
          f"rendering alone needs {budget * 100:.0f} % of one core at 30 Hz)")
    if not args.no_bus:
        st = service_rtf(3.0 if quick else 6.0, realtime=False)
        if st is None:
            print("- service over Zenoh: did not come up")
        else:
            print(f"- service over Zenoh, free-running (capacity): RTF {st['real_time_factor']:.2f}x, "
                  f"render {st['render_ms']:.1f} ms per frame set, step {st['step_ms']:.2f} ms, "
                  f"head RGB frames received at {st['head_rgb_received_hz']:.1f}/s of wall time")
            rt = service_rtf(3.0 if quick else 6.0, realtime=True)
            if rt is not None:
                print(f"- service over Zenoh, real-time pacing: RTF {rt['real_time_factor']:.2f}x, "
                      f"head RGB received at {rt['head_rgb_received_hz']:.1f} Hz, overruns {rt['overruns']}")
                ok = st["real_time_factor"] >= 1.0
                print(f"\ntarget: RTF >= 1.0 with both cameras at 320x240 on one core -> {'PASS' if ok else 'FAIL'}")


if __name__ == "__main__":
    main()
