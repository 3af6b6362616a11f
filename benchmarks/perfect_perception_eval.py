"""``egosteer eval``'s trials with perfect perception: every chunk reaches for the simulator's true act point.

``egosteer eval --oracle-point`` gives an act-point checkpoint the simulator's true *pixel*; the reach
features are still built at the depth the checkpoint estimates there (its locator's or its depth head's).
This goes one step further, as ``handoff_probe.py --oracle-xyz`` does for a handoff: the reach (and so
the reach prior and the expert) gets the true 3-D point in the head camera's frame, the point training
teaches on with ``--teacher``. What is left between this and 100 % is the policy's control, not its
perception; what is left between this and ``egosteer eval`` on its own point is perception.

The trials, seeds, stack and output files (``trials.jsonl``, ``results.json``, ``results.md``) are
``egosteer eval``'s, so ``egosteer eval-compare`` reads them. One process; run one per task group
to use several cores (each its own ``--out``).

``--depth-offset M`` moves the true point M metres along its camera ray (negative: toward the camera),
so the same trials measure how much depth error a grasp tolerates.

    MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python benchmarks/perfect_perception_eval.py --checkpoint CK \\
        --tasks press_button,pick_up_object --trials 20 --out EV_CK_XYZ [--prior-only] [--depth-offset -0.02]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def install_true_xyz(model, ev, depth_offset_m: float = 0.0) -> dict[str, int]:
    """Every reach the policy builds at inference is of the simulator's true act point (head camera frame),
    whether the point came from a locator (``_reach_at``) or the backbone's pointer (``reach_of``),
    moved ``depth_offset_m`` along its ray (its depth changes by that much, its pixel not at all).
    Returns counts of the reaches given the true point and of those left as they were (no act point)."""
    import torch

    from services.evaluation.evaluate import true_point_camera

    at, of = model._reach_at, model.reach_of
    counts = {"true": 0, "none": 0}

    def truth(uv: torch.Tensor) -> torch.Tensor | None:
        p = true_point_camera(ev.stack.sim)
        counts["true" if p is not None else "none"] += 1
        if p is not None and depth_offset_m:
            p = p * (p[2] + depth_offset_m) / p[2]
        return None if p is None else torch.tensor(p, dtype=torch.float32, device=uv.device).reshape(1, 3).expand(uv.shape[0], 3)

    def reach_at(uv, depth, batch, xyz=None):
        return at(uv, depth, batch, truth(uv) if xyz is None else xyz)

    def reach_of(uv, log_depth, batch, xyz=None, slope=None):
        return of(uv, log_depth, batch, truth(uv) if xyz is None else xyz, slope)

    model._reach_at, model.reach_of = reach_at, reach_of
    return counts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--tasks", required=True)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed0", type=int, default=10000)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--noise-scale", type=float, default=0.0)
    ap.add_argument("--prior-only", action="store_true",
                    help="act_point.reach_prior checkpoints: the reach prior alone (no flow residual)")
    ap.add_argument("--depth-offset", type=float, default=0.0,
                    help="move the true point this many metres along its camera ray (negative: nearer the camera)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()

    from services.evaluation.evaluate import EvalConfig, EvalError, Evaluator
    from services.evaluation.report import trial_line, write

    cfg = EvalConfig(tasks=[t for t in a.tasks.split(",") if t], trials=a.trials, seed0=a.seed0,
                     image_size=(a.width, a.height), noise_scale=a.noise_scale, oracle_point=True)
    try:
        ev = Evaluator(a.checkpoint, cfg)
    except EvalError as e:
        sys.exit(f"error: {e}")
    model = ev.driver.runtime.model
    if not model.config.act_point.reach:
        sys.exit(f"{a.checkpoint} has no act_point.reach: there is no 3-D point to give it")
    if a.prior_only:
        if model.reach_prior is None:
            sys.exit("--prior-only needs a checkpoint with act_point.reach_prior")
        model.config.act_point.reach_prior_flow_scale = 0.0
        model.config.validate()
    given = install_true_xyz(model, ev, a.depth_offset)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "run.json").write_text(json.dumps({"checkpoint": a.checkpoint, "tasks": cfg.tasks, "trials": a.trials,
                                              "seed0": a.seed0, "image_size": [a.width, a.height],
                                              "noise_scale": a.noise_scale, "oracle_point": True, "oracle_xyz": True,
                                              "prior_only": a.prior_only, "depth_offset_m": a.depth_offset}, indent=1))
    log = out / "trials.jsonl"
    log.write_text("")
    t0, n = time.perf_counter(), {"done": 0, "ok": 0}

    def tick(tr) -> None:
        n["done"] += 1
        n["ok"] += tr.success
        with log.open("a") as f:
            f.write(trial_line(tr))
        print(f"[{n['done']}/{len(cfg.tasks) * a.trials}] {tr.task} seed {tr.seed}: {tr.reason} ({n['ok']} ok, "
              f"{time.perf_counter() - t0:.0f} s)", flush=True)

    results, summary = ev.run(progress=tick)
    write(out, results, summary, title=f"Perfect perception: {a.checkpoint}")
    for task, row in summary["tasks"].items():
        print(f"  {task:<18} {row['successes']}/{row['trials']}")
    print(f"  all                {summary['overall']['successes']}/{summary['overall']['trials']}")
    print(f"reaches given the true 3-D point: {given['true']}, without one (none on the image): {given['none']}")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
