"""Trainer throughput on this CPU, and the paper configuration's FLOPs per sample for GPU planning.

Measured in one run (these shared 2-core machines are noisy, so every ratio has its baseline here):

1. ``matmul peak``: the best sustained fp32 matmul FLOP/s with the trainer's thread count: the MFU
   denominator.
2. ``trainer``: ``egosteer-tiny`` optimizer steps on batches taken from the real pipeline beforehand
   (compute only): samples/s, tokens/s, model FLOP/s and MFU against (1).
3. ``loader``: the data pipeline alone (shard reads, H.264 decode, assembly, transform, collation) in
   worker processes: samples/s, and its ratio to the trainer's consumption in (2). Target >= 3x, so
   training never waits on data.
4. ``end to end``: the real loop with loader workers running beside the trainer: samples/s and the
   fraction of time spent waiting for data.
5. ``egosteer-2b``: FLOPs per training sample from the model on the meta device, and the samples/s
   they predict for a node of 8 A800s at the paper's 44.5 % MFU (the paper measured 97 samples/s).

    python benchmarks/train.py                  # two to three minutes here
    python benchmarks/train.py --steps 20 --workers 2 --batch 16
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import tempfile
import time
from pathlib import Path

import torch


def _config(run_dir: Path, shards: list[str], args, workers: int) -> dict:
    return {
        "recipe": "posttrain", "run_dir": str(run_dir), "seed": 0, "model": {"name": "egosteer-tiny"},
        "data": {"datasets": [{"name": "synthetic", "shards": shards}], "buffer_size": 64, "window": 8,
                 "streams": max(1, workers), "num_workers": workers, "norm_stats_samples": 512},
        "optim": {"steps": args.steps, "batch_size": args.batch, "warmup_steps": 1, "backbone_warmup_steps": 1},
        "parallel": {"precision": "fp32", "gc_interval": 50, "cpu_threads": args.threads},
        "checkpoint": {"every": 10_000, "keep": 1}, "log": {"every": 1, "progress": False, "peak_flops": args.peak},
    }


class _Replay:
    """A feed that replays batches prepared beforehand: the trainer's consumption without data cost."""

    def __init__(self, items: list[dict]) -> None:
        self.items, self.i, self.wait_s = items, 0, 0.0

    def next(self) -> dict:
        it = self.items[self.i % len(self.items)]
        self.i += 1
        return {k: v for k, v in it.items() if k != "state"}

    def skipped(self) -> dict:
        return {}

    def state_dict(self) -> dict:
        return {}

    def close(self) -> None:
        pass


def _aggregate(recs: list[dict], batch: int, peak: float) -> dict:
    """Totals over the steady steps (a mean of per-step rates would overweight the fast steps)."""
    t = sum(r["step_time_s"] for r in recs)
    flops = sum(r["tflops_per_s"] * 1e12 * r["step_time_s"] for r in recs)
    wait = sum(r["data_wait_s"] for r in recs)
    return {"steps": len(recs), "step_s": round(t / len(recs), 3), "samples_per_s": round(batch * len(recs) / t, 2),
            "tokens_per_s": round(sum(r["tokens_per_s"] * r["step_time_s"] for r in recs) / t, 1),
            "model_gflops_per_s": round(flops / t / 1e9, 2), "mfu": round(flops / t / peak, 4),
            "data_wait_frac": round(wait / t, 4)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--workers", type=int, default=1, help="loader worker processes")
    ap.add_argument("--threads", type=int, default=2, help="torch threads of the trainer")
    ap.add_argument("--loader-batches", type=int, default=16)
    ap.add_argument("--peak", type=float, default=None, help="override the measured peak")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(args.threads)

    from services.trainer.data import DataFeed
    from services.trainer.flops import flops_table, measure_matmul_peak
    from services.trainer.loop import Trainer, as_config, train
    from services.trainer.synthetic import write_synthetic_shards

    tmp = Path(tempfile.mkdtemp(prefix="bench-train-"))
    shards = write_synthetic_shards(tmp / "shards", shards=8, episodes_per_shard=3, frames=120, size=(128, 96), seed=0)
    report: dict = {"machine": {"cpus": os.cpu_count(), "threads": args.threads,
                                "load_average": round(os.getloadavg()[0], 2)}}

    # 1. the matmul peak
    peak = args.peak or measure_matmul_peak(torch.device("cpu"), torch.float32, seconds=2.0)
    report["matmul_peak_gflops"] = round(peak / 1e9, 2)
    args.peak = peak

    # 2. the trainer on replayed batches
    t = Trainer(as_config(_config(tmp / "compute", shards, args, 0)))
    try:
        items = [t.feed.next() for _ in range(4)]
        t.feed.close()
        t.feed = _Replay(items)
        t.run()
    finally:
        t.close()

    recs = [json.loads(x) for x in (tmp / "compute" / "metrics.jsonl").read_text().splitlines()]
    agg = _aggregate(recs[2:] or recs, args.batch, peak)
    sps = agg["samples_per_s"]
    report["trainer"] = {"batch": args.batch, **agg}

    # 3. the loader alone, in worker processes
    cfgd = as_config(_config(tmp / "loader", shards, args, args.workers))
    tl = Trainer(cfgd)
    try:
        feed: DataFeed = tl.feed
        feed.next()  # worker start-up and buffer fill are not throughput
        for _ in range(2):
            feed.next()
        t0 = time.perf_counter()
        n = 0
        for _ in range(args.loader_batches):
            n += len(feed.next()["batch"]["input_ids"])
        dt = time.perf_counter() - t0
    finally:
        tl.close()
    report["loader"] = {"workers": args.workers, "samples_per_s": round(n / dt, 2),
                        "ratio_to_trainer": round(n / dt / sps, 2), "target": ">= 3"}

    # 4. end to end with workers beside the trainer
    train(_config(tmp / "e2e", shards, args, args.workers))
    recs = [json.loads(x) for x in (tmp / "e2e" / "metrics.jsonl").read_text().splitlines()]
    report["end_to_end"] = _aggregate(recs[2:] or recs, args.batch, peak)

    # 5. the paper configuration on the meta device
    a800, mfu_paper, gpus = 312e12, 0.445, 8
    for cams, label in ((1, "pretrain_head_384"), (2, "posttrain_head_chest_384")):
        ft = flops_table("egosteer-2b", n_cams=cams)
        f = ft["flops"]
        report[f"egosteer_2b_{label}"] = {
            "prompt_tokens": ft["prompt_tokens"],
            "tflops_per_sample": {k: round(v / 1e12, 3) for k, v in f.items()},
            "predicted_samples_per_s_8xA800_at_44.5pct": round(gpus * a800 * mfu_paper / f["model"], 1),
            "mfu_implied_by_paper_97_samples_per_s": round(97 * f["model"] / (gpus * a800), 3),
        }
    report["egosteer_2b_params"] = flops_table("egosteer-2b")["params"]
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
