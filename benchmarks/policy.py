"""Time per action chunk, split by stage, against the chunk's execution window.

At deployment a chunk is conditioned on d = 4 committed steps and the robot executes 8 new steps
of it at 30 Hz before the next chunk must be there: inference has 8 / 30 s = 267 ms. The ratio
(time per chunk) / (execution window) must stay under 0.5 so the robot never pauses, with margin
for the bus and for a busy machine.

Stages: ``preprocess`` (raw 640x480 frames -> resize, patches, prompt, collate), ``backbone`` (one
Qwen3-VL pass filling the KV cache), ``denoise`` (all Euler steps of the action expert reusing that
cache). Measured in one run, median and p90 over ``--iters`` chunks after warm-up.

    python benchmarks/policy.py                       # egosteer-tiny on this CPU
    python benchmarks/policy.py --steps 5 --threads 2 --cameras head
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from services.policy.model import build_model, default_transform, get_config
from shared.layout import CONTROL_HZ


def raw_observation(cfg, rng: np.random.Generator, cameras: tuple[str, ...], hw=(480, 640)) -> dict:
    k = cfg.inputs.history_frames
    hand = np.r_[0.0, 0.0, 0.5, 1, 0, 0, 0, 1, 0, np.linspace(0.02, 0.1, 15)]
    return {
        "images": {c: rng.integers(0, 255, (k, *hw, 3), dtype=np.uint8) for c in cameras},
        "intrinsics": {c: np.array([[600.0, 0, hw[1] / 2], [0, 600.0, hw[0] / 2], [0, 0, 1]]) for c in cameras},
        "state_history": np.tile(hand, (k, 2)),
        "instruction": "stack the tableware on the plate with both hands",
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="egosteer-tiny")
    ap.add_argument("--steps", type=int, default=None, help="Euler steps (default: the config's)")
    ap.add_argument("--delay", type=int, default=4)
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cameras", default="head,chest")
    ap.add_argument("--execute-steps", type=int, default=8, help="new steps executed per chunk")
    ap.add_argument("--json", action="store_true", help="print one JSON line instead of a table")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    cfg = get_config(args.config)
    cfg.flow.train_max_delay = max(cfg.flow.train_max_delay, args.delay)  # a post-trained model
    cfg.world_model.enabled = False  # training only: never part of inference
    model = build_model(cfg, seed=0).eval()
    tf = default_transform(cfg)
    rng = np.random.default_rng(0)
    cams = tuple(c for c in args.cameras.split(",") if c)
    obs = raw_observation(cfg, rng, cams)
    prefix = torch.zeros(1, args.delay, cfg.inputs.action_dim)
    steps = args.steps or cfg.flow.num_inference_steps

    rows: dict[str, list[float]] = {"preprocess": [], "backbone": [], "denoise": [], "total": []}
    for it in range(args.warmup + args.iters):
        t0 = time.perf_counter()
        batch = tf.collate([tf(obs)])
        t1 = time.perf_counter()
        out = model.sample_actions(batch, prefix=prefix, delay=args.delay, num_steps=steps)
        t2 = time.perf_counter()
        if it >= args.warmup:
            rows["preprocess"].append(t1 - t0)
            rows["backbone"].append(out.timing_s["backbone"])
            rows["denoise"].append(out.timing_s["denoise"])
            rows["total"].append(t2 - t0)

    window = args.execute_steps / CONTROL_HZ
    med = {k: statistics.median(v) for k, v in rows.items()}
    p90 = {k: float(np.percentile(v, 90)) for k, v in rows.items()}
    ratio = med["total"] / window
    result = {
        "config": args.config,
        "device": "cpu",
        "threads": args.threads,
        "cameras": list(cams),
        "prompt_tokens": int(batch["input_ids"].shape[1]),
        "denoise_steps": steps,
        "delay": args.delay,
        "median_ms": {k: round(v * 1e3, 2) for k, v in med.items()},
        "p90_ms": {k: round(v * 1e3, 2) for k, v in p90.items()},
        "window_ms": round(window * 1e3, 1),
        "ratio": round(ratio, 3),
        "ratio_p90": round(p90["total"] / window, 3),
        "target_ratio": 0.5,
        "ok": ratio < 0.5,
    }
    if args.json:
        print(json.dumps(result))
        return
    print(f"{args.config} on CPU ({args.threads} thread(s)), cameras {','.join(cams)}, "
          f"{result['prompt_tokens']} prompt tokens, {steps} Euler steps, d = {args.delay}")
    print(f"{'stage':<11}{'median ms':>11}{'p90 ms':>10}")
    for k in ("preprocess", "backbone", "denoise", "total"):
        print(f"{k:<11}{result['median_ms'][k]:>11.2f}{result['p90_ms'][k]:>10.2f}")
    print(f"execution window: {args.execute_steps} steps at {CONTROL_HZ:g} Hz = {result['window_ms']:.0f} ms")
    print(f"ratio (median chunk / window) = {ratio:.3f}  (p90 {result['ratio_p90']:.3f}; target < 0.5: "
          f"{'OK' if result['ok'] else 'TOO SLOW'})")


if __name__ == "__main__":
    main()
