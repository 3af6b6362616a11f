"""Does the policy server meet the RTC deadline in the running stack, at which simulator speed?

For each real-time factor, brings up the stack of compose.yaml as local processes (router,
simulator, controller, arbiter, policy server; below 1.0 the controller and arbiter tick on
simulated time), runs the same instructed episodes through it (services.evaluation.live) and
reports per episode: outcome, chunks, late chunks (arrived after their first new step was due),
pauses, and the wall time it took.

    .venv/bin/python benchmarks/live_deadlines.py --rtf 1 --rtf 0.5 --rtf 0.25
    .venv/bin/python benchmarks/live_deadlines.py --episodes lift_box:10000,close_laptop:10008 --max-episode-s 12
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def run(rtf: float, episodes: list[tuple[str, int]], max_episode_s: float, log_root: Path) -> list[dict]:
    from services.demo import clock_env
    from services.evaluation.live import LiveConfig, LiveEvaluator
    from services.launcher import make_stack
    from shared.bus.config import BusConfig
    from shared.bus.node import Node

    stack = make_stack(only=["simulator", "controller", "arbiter", "policy"], log_dir=log_root / f"rtf{rtf:g}",
                       extra_env=clock_env(rtf))
    rows = []
    with stack:
        stack.start(say=lambda *_: None)
        node = Node("bench-live", BusConfig(connect=(stack.endpoint,), robot_id=stack.robot_id))
        try:
            for task, seed in episodes:
                ev = LiveEvaluator(node, LiveConfig(tasks=[task], trials=1, seed0=seed, max_time_s=max_episode_s))
                t0 = time.monotonic()
                tr = ev.trial(task, seed)
                ex = tr.extra.get("executor", {})
                rows.append({"rtf": rtf, "task": task, "seed": seed, "outcome": tr.reason, "progress": tr.progress,
                             "time_to_success_s": tr.time_to_success_s, "chunks": ex.get("chunks", 0),
                             "late": ex.get("late_chunks", 0), "pauses": ex.get("idle_ticks", 0),
                             "wall_s": round(time.monotonic() - t0, 1), "error": tr.error})
                print(json.dumps(rows[-1]), flush=True)
        finally:
            node.close()
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rtf", type=float, action="append", help="simulator real-time factor (repeatable)")
    ap.add_argument("--episodes", default="lift_box:10000,close_laptop:10008,pick_up_object:10000")
    ap.add_argument("--max-episode-s", type=float, default=15.0)
    ap.add_argument("--logs", type=Path, default=Path("runs/bench-live"))
    a = ap.parse_args()
    eps = [(t.split(":")[0], int(t.split(":")[1])) for t in a.episodes.split(",") if t]
    rows = []
    for rtf in a.rtf or [1.0, 0.25]:
        rows += run(rtf, eps, a.max_episode_s, a.logs)
    print("\n| rtf | task | seed | outcome | progress | chunks | late | pauses | wall (s) |\n|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['rtf']:g} | `{r['task']}` | {r['seed']} | {r['outcome']} | {r['progress']:.0%} | {r['chunks']} | "
              f"{r['late']} | {r['pauses']} | {r['wall_s']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
