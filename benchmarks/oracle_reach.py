"""Closed loop with the simulator's true act point: in the image only, or in 3-D as well.

Why: ``egosteer eval --oracle-point`` replaces the pointer's image point, but the reach the action
expert gets is still back-projected at the depth the policy predicts for that cell. With
``--xyz`` the reach is built from the simulator's own camera-frame point instead, so both the
pointer and the depth head are out of the loop. If the reach tasks then succeed, what is left is
perception (where and how deep); if they still fail, it is the expert.

    MUJOCO_GL=egl .venv/bin/python benchmarks/oracle_reach.py --checkpoint CK \\
        --tasks pick_up_object,press_button --seeds 10000-10009 --xyz

Prints one line per trial (outcome, closest palm-to-target reach, mean depth error of the policy's
own depth head at the true point, which is reported whether or not ``--xyz`` replaces it) and a
per-task summary.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def parse_seeds(text: str) -> list[int]:
    """'10000-10009' or '10000,10003' -> seeds."""
    if "-" in text:
        a, b = (int(x) for x in text.split("-"))
        return list(range(a, b + 1))
    return [int(x) for x in text.split(",")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--tasks", required=True)
    ap.add_argument("--seeds", default="10000-10009")
    ap.add_argument("--xyz", action="store_true", help="also give the reach the true 3-D point (camera frame)")
    ap.add_argument("--no-oracle-uv", action="store_true", help="keep the policy's own image point")
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    args = ap.parse_args()

    import torch

    from services.evaluation.evaluate import EvalConfig, Evaluator, true_point, true_point_camera
    from services.policy.runtime import PolicyRuntime

    torch.set_num_threads(1)
    rt = PolicyRuntime(args.checkpoint, device="cpu", max_frame_age_s=1.0, noise_scale=0.0)
    model = rt.model
    apc = model.config.act_point
    if not (apc.enabled and apc.reach):
        raise SystemExit(f"{args.checkpoint} has no act_point.reach: nothing to steer")
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    cfg = EvalConfig(tasks=tasks, trials=1, seed0=0, image_size=(args.width, args.height), noise_scale=0.0,
                     oracle_point=not args.no_oracle_uv)
    ev = Evaluator(args.checkpoint, cfg, runtime=rt)
    depth_err: list[float] = []
    original = model.reach_of

    def reach_of(uv, log_depth, batch, xyz=None, slope=None):
        sim = ev.stack.sim
        p_c, tuv = true_point_camera(sim), true_point(sim)
        if p_c is not None and tuv is not None:  # the policy's own depth at the true point, against the truth
            at = torch.tensor([tuv], dtype=torch.float32, device=log_depth.device)
            d = model.point_log_depth(at, log_depth.detach()[:1], None if slope is None else slope.detach()[:1])
            depth_err.append(float(d[0].exp()) - float(p_c[2]))
        if args.xyz and p_c is not None and xyz is None:
            xyz = torch.tensor(p_c, dtype=torch.float32, device=log_depth.device)[None].expand(uv.shape[0], 3)
        return original(uv, log_depth, batch, xyz, slope)

    model.reach_of = reach_of
    seeds = parse_seeds(args.seeds)
    for task in tasks:
        wins, closest, errs = 0, [], []
        for seed in seeds:
            depth_err.clear()
            t0 = time.perf_counter()
            tr = ev.trial(task, seed)
            wins += tr.success
            c = 100 * tr.extra.get("closest_approach_m", float("nan"))
            closest.append(c)
            de = 100 * float(np.mean(np.abs(depth_err))) if depth_err else float("nan")
            errs.append(de)
            print(f"{task} {seed}: {tr.reason:8s} closest {c:5.1f} cm  |depth err| {de:5.1f} cm  "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
        print(f"== {task}: {wins}/{len(seeds)}  closest median {np.nanmedian(closest):.1f} cm  "
              f"|depth err| mean {np.nanmean(errs):.1f} cm  (oracle uv {not args.no_oracle_uv}, xyz {args.xyz})",
              flush=True)


if __name__ == "__main__":
    main()
