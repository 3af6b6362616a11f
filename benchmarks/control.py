"""Control-path benchmark (issue 4): IK step time against the 10 ms period, deadline misses at
100 Hz with the simulator and cameras running, and demonstrations per minute.

    python benchmarks/control.py [--ticks 10000] [--episodes 6] [--skip-realtime]

1. Step times, in process: the controller tick (mink IK for both arms + hand solver on its 80 Hz
   schedule) and the whole control tick (operator -> arbiter -> controller) over scripted episodes;
   p50/p99 and their ratio to the 10 ms period.
2. Real time: the controller loop paced at 100 Hz on a monotonic clock, as the controller service
   runs it (targets replay the arbiter output of scripted demonstrations), while a second process
   runs the simulator as its service does: physics at 100 Hz in real time and both cameras (RGB +
   depth, 320x240) at 30 Hz. A deadline miss is a tick whose work ends after its 10 ms slot.
   Reported per 10,000 ticks (target < 10).
3. Demonstrations per minute, in process: with recording (both cameras at 30 Hz, shards written)
   and without (success benchmark mode).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import tempfile
import threading
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

TASKS = ("pick_up_object", "press_button", "stack_cubes", "lift_box", "open_drawer", "close_laptop")


def _pct(x: list[float]) -> tuple[float, float]:
    a = np.asarray(x) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def step_times(episodes: int) -> dict:
    from services.teleop.stack import RobotStack

    st = RobotStack(image_size=None)
    ctrl_t: list[float] = []
    ctrl = st.controller
    orig = ctrl.tick

    def timed(now: float):
        t0 = time.perf_counter()
        out = orig(now)
        ctrl_t.append(time.perf_counter() - t0)
        return out

    ctrl.tick = timed  # type: ignore[method-assign]
    tick_t: list[float] = []
    last = [time.perf_counter()]

    def on_tick(_s, _o):
        now = time.perf_counter()
        tick_t.append(now - last[0])
        last[0] = now

    for k in range(episodes):
        last[0] = time.perf_counter()
        st.run_episode(TASKS[k % len(TASKS)], k, on_tick=on_tick)
    return {"controller": _pct(ctrl_t), "full_tick": _pct(tick_t[1:]), "n": len(ctrl_t)}


def _simulator_load(task: str, seed: int, stop: mp.Event) -> None:
    """What the simulator service does on its own process: physics paced at 100 Hz in real time,
    both cameras (RGB + depth, 320x240) rendered at 30 Hz."""
    from services.simulator.core import Simulator

    sim = Simulator(image_size=(320, 240))
    sim.reset(task, seed)
    nxt = time.monotonic()
    next_frame = 0.0
    while not stop.is_set():
        sim.step()
        if sim.time + 1e-9 >= next_frame:
            sim.render()
            next_frame += 1 / 30
        if sim.time > 20.0:
            sim.reset(task, seed)
            next_frame = 0.0
        nxt += 0.01
        time.sleep(max(0.0, nxt - time.monotonic()))


def _target_stream(ticks: int) -> list:
    """Arbiter outputs (camera-frame wrist targets, hand joints) of scripted demonstrations, to replay."""
    from services.teleop.stack import RobotStack

    st = RobotStack(image_size=None)
    out: list = []
    k = 0
    while len(out) < min(ticks, 6000):
        st.run_episode(TASKS[k % len(TASKS)], k,
                       on_tick=lambda _s, o: out.append(({s: T.copy() for s, T in o.wrist.items()},
                                                         {s: h.joints for s, h in o.hand.items()})))
        k += 1
    return out


def realtime(ticks: int, pacing: str = "service") -> dict:
    """The controller loop at 100 Hz in real time while another process runs the simulator with
    both cameras; targets replay a scripted demonstration.

    ``pacing="service"``: exactly the controller service's loop (:class:`shared.realtime.RateLoop`,
    sleep then spin to the slot, on a thread with raised priority); ``"sleep"``: the plain
    sleep-until-the-slot loop it replaced, for comparison."""
    from services.controller.calibration import HandEyeCalibration
    from services.controller.core import Controller
    from shared.realtime import RateLoop, raise_priority

    stream = _target_stream(ticks)
    stop = mp.Event()
    sim = mp.Process(target=_simulator_load, args=("stack_cubes", 0, stop), daemon=True)
    sim.start()
    time.sleep(2.0)
    ctrl = Controller(HandEyeCalibration.factory())
    work: list[float] = []
    result: dict = {}

    def loop() -> None:
        sched = raise_priority() if pacing == "service" else "normal"
        rl = RateLoop(0.01, spin_s=0.002 if pacing == "service" else 0.0)
        rl.start()
        for k in range(ticks):
            t0 = time.monotonic()
            rl.tick_started(t0)
            wr, hands = stream[k % len(stream)]
            for s, T in wr.items():
                ctrl.set_wrist_target(s, T, t0)
            for s, q in hands.items():
                if q is not None:
                    ctrl.set_hand_joints(s, q, t0)
            ctrl.tick(t0)
            work.append(time.monotonic() - t0)
            rl.wait()
        result.update(rl.stats(), scheduling=sched)

    try:
        th = threading.Thread(target=loop, name="control-loop")  # its own thread, as in the service
        th.start()
        th.join()
    finally:
        stop.set()
        sim.join(5)
    p50, p99 = _pct(work)
    return {"ticks": ticks, "misses": result["deadline_misses"], "late_starts": result["late_starts"],
            "per_10k": result["misses_per_10k"], "scheduling": result["scheduling"], "pacing": pacing,
            "work_p50_ms": p50, "work_p99_ms": p99}


def demos_per_minute(episodes: int) -> dict:
    from services.teleop.collect import collect

    out = {}
    with tempfile.TemporaryDirectory() as d:
        for label, rec in (("recorded (2 cameras, 320x240)", True), ("not recorded", False)):
            tasks = list(TASKS[: max(1, episodes // 2)])
            s = collect(tasks, 2, out_dir=d if rec else None, record=rec)
            n = len(s.results)
            sim_s = sum(r.sim_time for r in s.results)
            out[label] = {"episodes": n, "success": sum(r.success for r in s.results), "wall_s": s.wall_s,
                          "per_min": 60 * n / s.wall_s, "real_time_factor": sim_s / s.wall_s}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ticks", type=int, default=10_000)
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--skip-realtime", action="store_true")
    ap.add_argument("--pacing", default="service", choices=("service", "sleep", "both"),
                    help="service: the controller service's RateLoop with raised priority; sleep: plain sleep loop")
    ap.add_argument("--only-realtime", action="store_true", help="skip the step-time and demos/min parts")
    a = ap.parse_args()
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}")
    if not a.only_realtime:
        s = step_times(a.episodes)
        c50, c99 = s["controller"]
        f50, f99 = s["full_tick"]
        print(f"controller tick (IK both arms + hands @80 Hz): p50 {c50:.2f} ms, p99 {c99:.2f} ms over {s['n']} ticks "
              f"= {c50 / 10:.1%} / {c99 / 10:.1%} of the 10 ms period")
        print(f"whole in-process tick (operator, arbiter, controller, physics): p50 {f50:.2f} ms, p99 {f99:.2f} ms")
    if not a.skip_realtime:
        for pacing in (("service", "sleep") if a.pacing == "both" else (a.pacing,)):
            r = realtime(a.ticks, pacing)
            print(f"controller at 100 Hz in real time beside the simulator (physics 100 Hz, 2 cameras 30 Hz), "
                  f"pacing {pacing} ({r['scheduling']} scheduling): {r['misses']} deadline misses in "
                  f"{r['ticks']} ticks = {r['per_10k']:.1f} per 10,000 (target < 10); late starts {r['late_starts']}; "
                  f"tick work p50 {r['work_p50_ms']:.2f} ms, p99 {r['work_p99_ms']:.2f} ms; load {os.getloadavg()[0]:.2f}",
                  flush=True)
    if a.only_realtime:
        return
    for label, d in demos_per_minute(a.episodes).items():
        print(f"demonstrations/min, {label}: {d['per_min']:.1f} ({d['episodes']} episodes, {d['success']} ok, "
              f"{d['real_time_factor']:.1f}x real time)")


if __name__ == "__main__":
    main()
