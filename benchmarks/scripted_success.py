"""Scripted-operator success per task through the full in-process path (issue 4: >= 90 % per task).

    python benchmarks/scripted_success.py --seeds 50 [--tasks a,b] [--jobs 2] [--json out.json]

Every attempt goes operator (tracker poses, glove angles) -> arbiter (relative motion mapping) ->
controller (mink IK, hand mapping) -> simulator, exactly as a demonstration is collected, without
rendering (success does not depend on the cameras). Prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _run(args: tuple[str, list[int]]) -> list[dict]:
    task, seeds = args
    from services.teleop.stack import RobotStack

    st = RobotStack(image_size=None)
    out = []
    for s in seeds:
        r = st.run_episode(task, s)
        out.append({"task": task, "seed": s, "success": r.success, "reason": r.reason, "sim_s": r.sim_time,
                    "wall_s": r.wall_time, "progress": r.status.get("progress", 0.0)})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--seed0", type=int, default=0)
    ap.add_argument("--tasks", default="all")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    from services.simulator.tasks import TASKS

    tasks = sorted(TASKS) if a.tasks == "all" else a.tasks.split(",")
    seeds = list(range(a.seed0, a.seed0 + a.seeds))
    # split each task's seeds into chunks so jobs balance
    chunk = max(1, len(seeds) // max(1, a.jobs))
    work = [(t, seeds[i:i + chunk]) for t in tasks for i in range(0, len(seeds), chunk)]
    t0 = time.perf_counter()
    rows: list[dict] = []
    print("| task | category | success | rate | mean sim s | failed seeds |")
    print("|---|---|---|---|---|---|", flush=True)
    total_ok = 0

    def row(t: str, rs: list[dict]) -> int:
        ok = sum(r["success"] for r in rs)
        fails = ", ".join(f"{r['seed']} ({r['reason']})" for r in rs if not r["success"]) or "-"
        print(f"| `{t}` | {TASKS[t].category.value} | {ok}/{len(rs)} | {100 * ok / max(len(rs), 1):.0f} % | "
              f"{sum(r['sim_s'] for r in rs) / max(len(rs), 1):.1f} | {fails} |", flush=True)
        return ok

    if a.jobs > 1:
        with ProcessPoolExecutor(a.jobs) as ex:
            for part in ex.map(_run, work):
                rows += part
        for t in tasks:
            total_ok += row(t, [r for r in rows if r["task"] == t])
    else:
        for t in tasks:
            rs = _run((t, seeds))
            rows += rs
            total_ok += row(t, rs)
    wall = time.perf_counter() - t0
    n = len(rows)
    print(f"\n{total_ok}/{n} attempts succeeded ({100 * total_ok / max(n, 1):.1f} %); {wall:.0f} s wall, "
          f"{sum(r['sim_s'] for r in rows):.0f} s simulated, {60 * n / wall:.1f} attempts/min with {a.jobs} job(s)")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
