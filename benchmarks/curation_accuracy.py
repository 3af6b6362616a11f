"""4D motion accuracy on the EgoDex clips: reconstruction from the video alone vs the native ground truth.

Metrics of the paper's table (mm): RPE (1-frame relative translation, no alignment), ATE (Sim(3)),
WA-MPJPE (one Sim(3) per 100-frame segment), W-MPJPE (SE(3) on each segment's first frame), on the
wrists and fingertips of both hands, over frames where the hand was detected. The EgoDex
intrinsics are used (calibration, not annotation). A static-camera baseline puts RPE/ATE in
context: on these clips the head moves only a few centimetres.

    python benchmarks/curation_accuracy.py [--work-long-side 960] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from shared.geometry import invert_transform  # noqa: E402
from services.curation.egodex import load_egodex  # noqa: E402
from services.curation.metrics import ate_mm, rpe_mm, w_mpjpe_mm, wa_mpjpe_mm  # noqa: E402
from services.curation.pipeline import Components, PipelineConfig, reconstruct_video  # noqa: E402

CLIPS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "..", "shared", "data", "egocentric")
NAMES = ["egodex__add_remove_lid_0", "egodex__basic_pick_and_place_0", "egodex__open_close_1"]
JOINTS = [0, 4, 8, 12, 16, 20]  # wrist + five fingertips, MediaPipe order
PAPER = {"HaWoR": [5.17, 9.44, 38.7, 106.9], "EgoSmith (paper)": [2.42, 7.60, 25.9, 86.0]}


def evaluate(name: str, cfg: PipelineConfig, comps: Components) -> dict:
    base = os.path.join(CLIPS, name)
    gt = load_egodex(base + ".hdf5")
    t0 = time.perf_counter()
    res, scan, _ = reconstruct_video(base + ".mp4", cfg, comps, gt["K"])
    wall = time.perf_counter() - t0
    T = min(len(res.T_c_w), len(gt["T_w_c"]))
    g0 = gt["T_c_w"][0]  # express the ground truth in its first camera frame, as the estimate is
    gT = np.array([g0 @ x for x in gt["T_w_c"][:T]])
    eT = invert_transform(res.T_c_w[:T])
    gk = (gt["kp_world"][:T][:, :, JOINTS].reshape(T, -1, 3) @ g0[:3, :3].T) + g0[:3, 3]
    ek = res.kp_world[:T][:, :, JOINTS].reshape(T, -1, 3)
    mask = np.repeat(res.hand_valid[:T, :, None], len(JOINTS), axis=2).reshape(T, -1)
    gk_cam = np.einsum("tij,tkj->tki", gt["T_c_w"][:T, :3, :3], gt["kp_world"][:T][:, :, JOINTS].reshape(T, -1, 3)) + gt["T_c_w"][:T, None, :3, 3]
    ek_cam = res.kp_cam[:T][:, :, JOINTS].reshape(T, -1, 3)
    static = np.repeat(np.eye(4)[None], T, 0)
    return {
        "clip": name, "frames": T, "fps": round(T / wall, 1),
        "RPE": rpe_mm(eT, gT), "ATE": ate_mm(eT[:, :3, 3], gT[:, :3, 3]),
        "WA-MPJPE": wa_mpjpe_mm(ek, gk, 100, mask), "W-MPJPE": w_mpjpe_mm(ek, gk, 100, mask),
        "static_camera_RPE": rpe_mm(static, gT),
        "camera_frame_MPJPE": float(np.mean(np.linalg.norm(ek_cam - gk_cam, axis=-1)[mask]) * 1000),
        "depth_ratio_median": float(np.median((ek_cam[..., 2] / gk_cam[..., 2])[mask])),
        "gt_camera_path_mm": float(np.linalg.norm(np.diff(gT[:, :3, 3], axis=0), axis=1).sum() * 1000),
        "hand_detected_frac": res.hand_valid[:T].mean(axis=0).round(3).tolist(),
        "vo_initialized": bool(scan.traj.initialized), "scale": res.scale, "scale_points": res.scale_points,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work-long-side", type=int, default=960)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    if not os.path.isdir(CLIPS):
        print(f"EgoDex clips not found at {CLIPS}; nothing to measure")
        return
    cfg = PipelineConfig(work_long_side=a.work_long_side, use_native=False)
    comps = Components()
    rows = [evaluate(n, cfg, comps) for n in NAMES]
    keys = ["RPE", "ATE", "WA-MPJPE", "W-MPJPE"]
    mean = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    print(f"{'clip':34s} " + " ".join(f"{k:>9s}" for k in keys) + "  cam-MPJPE depth-ratio static-RPE  fps")
    for r in rows:
        print(f"{r['clip']:34s} " + " ".join(f"{r[k]:9.2f}" for k in keys)
              + f"  {r['camera_frame_MPJPE']:9.1f} {r['depth_ratio_median']:11.2f} {r['static_camera_RPE']:10.2f} {r['fps']:5.1f}")
    print(f"{'mean (this CPU pipeline)':34s} " + " ".join(f"{mean[k]:9.2f}" for k in keys))
    for name, v in PAPER.items():
        print(f"{name:34s} " + " ".join(f"{x:9.2f}" for x in v) + "   (paper, other datasets)")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"rows": rows, "mean": mean, "paper": PAPER, "work_long_side": a.work_long_side}, f, indent=1)


if __name__ == "__main__":
    main()
