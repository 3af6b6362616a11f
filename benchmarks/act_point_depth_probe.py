"""Where a locator checkpoint's 3-D act point error comes from on first frames: the pixel or the depth.

Per task, on ``egosteer eval``'s scenes at reset (seeds from ``--seed0``), the median 3-D error (cm) of
the act point built four ways against the simulator's true point (head camera frame):
the locator's pixel at the locator's depth (what the policy reaches for), the locator's pixel at the
rendered depth there, the true pixel at the locator's depth, and the true pixel at the rendered depth
(what an RGB-D head camera would give a perfect pixel); and the rendered depth minus the true depth at
the true pixel. A sensor only helps where the act point lies on the visible surface.

    MUJOCO_GL=egl .venv/bin/python benchmarks/act_point_depth_probe.py --checkpoint CK [--seeds 20]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

TASKS = "pick_up_object,ball_in_bucket,press_button,open_drawer,close_laptop,lift_box"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="a checkpoint with act_point.locator")
    ap.add_argument("--tasks", default=TASKS)
    ap.add_argument("--seed0", type=int, default=10000)
    ap.add_argument("--seeds", type=int, default=20)
    a = ap.parse_args()

    from demo_episodes import load_policy
    from pointer_refit import scene_sample

    from services.evaluation.evaluate import true_point, true_point_camera
    from services.policy.model.reach import backproject
    from services.simulator.core import Simulator

    torch.set_num_threads(1)
    model, tf, cfg, _ = load_policy(a.checkpoint)
    if model.locator is None:
        sys.exit(f"{a.checkpoint} has no act_point.locator")
    model.eval()
    i = cfg.inputs
    k, h, W, H = i.history_frames, i.chunk_horizon, i.image_width, i.image_height
    sim = Simulator(image_size=(W, H), cameras=tuple(i.cameras), depth=True)
    print("| task | n | locator px | locator pixel, own depth | locator pixel, rendered depth | true pixel, "
          "locator depth | true pixel, rendered depth | rendered - true depth |\n|---|---|---|---|---|---|---|---|")
    for task in a.tasks.split(","):
        rows = []
        for seed in range(a.seed0, a.seed0 + a.seeds):
            sim.reset(task, seed)
            frames = sim.render()
            uv, xyz = true_point(sim), true_point_camera(sim)
            if uv is None:
                continue
            depth = frames["head"].depth
            batch = tf.collate([tf(scene_sample(sim, frames, k, h, sim.instruction))])
            with torch.no_grad():
                est, own_depth, out = model.located_point(batch)
                true_uv = torch.tensor([uv], dtype=torch.float32)
                loc_depth_at_true = float(model.locator.log_depth_at(out, true_uv).exp()[0])
            K = batch["head_k"].float()

            def rendered(p: np.ndarray) -> float:
                x, y = int(np.clip(p[0] * W, 0, W - 1)), int(np.clip(p[1] * H, 0, H - 1))
                return float(depth[y, x])

            def err_cm(p: np.ndarray, d: float) -> float:
                q = backproject(torch.as_tensor(np.asarray(p, np.float32)[None]), torch.tensor([d]), K)[0].numpy()
                return float(np.linalg.norm(q - xyz) * 100)

            lu = est[0].numpy()
            rows.append((np.hypot((lu[0] - uv[0]) * W, (lu[1] - uv[1]) * H), err_cm(lu, float(own_depth[0])),
                         err_cm(lu, rendered(lu)), err_cm(np.asarray(uv), loc_depth_at_true),
                         err_cm(np.asarray(uv), rendered(np.asarray(uv))), (rendered(np.asarray(uv)) - xyz[2]) * 100))
        r = np.asarray(rows)
        med = np.median(r, axis=0)
        print(f"| {task} | {len(r)} | {r[:, 0].mean():.1f} | {med[1]:.2f} | {med[2]:.2f} | {med[3]:.2f} | {med[4]:.2f} "
              f"| {med[5]:+.2f} |", flush=True)


if __name__ == "__main__":
    main()
