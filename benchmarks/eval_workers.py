"""Wall time of one evaluation in 1 and in N worker processes (``egosteer eval --workers``), and a check
that both give the same trials.

    MUJOCO_GL=egl .venv/bin/python benchmarks/eval_workers.py --checkpoint models/egosteer-tiny-sim \
        --tasks press_button,lift_box --trials 4 --workers 2

Each trial keeps one core busy (simulator, renderer, a one-thread policy), so on a quiet machine the
ratio should approach the number of cores; the workers' start-up (torch, MuJoCo, the checkpoint) is
paid once per worker.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--tasks", default="press_button,lift_box")
    ap.add_argument("--trials", type=int, default=4)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--max-time-s", type=float, default=8.0)
    args = ap.parse_args()

    from services.evaluation.evaluate import EvalConfig
    from services.evaluation.parallel import evaluate

    cfg = EvalConfig(tasks=args.tasks.split(","), trials=args.trials, image_size=(args.width, args.height),
                     max_time_s=args.max_time_s, noise_scale=0.0)
    report = {"cpus": len(os.sched_getaffinity(0)), "load_average_before": round(os.getloadavg()[0], 2),
              "trials": len(cfg.tasks) * cfg.trials}
    keys = {}
    for w in (1, args.workers):
        t0 = time.perf_counter()
        trials, summary = evaluate(args.checkpoint, cfg, workers=w)
        report[f"wall_s_{w}"] = round(time.perf_counter() - t0, 1)
        report[f"trial_wall_s_sum_{w}"] = round(sum(t.wall_s for t in trials), 1)
        keys[w] = [(t.task, t.seed, t.success, round(t.progress, 6), t.extra.get("closest_approach_m")) for t in trials]
    report["speedup"] = round(report["wall_s_1"] / report[f"wall_s_{args.workers}"], 2)
    report["same_trials"] = keys[1] == keys[args.workers]
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
