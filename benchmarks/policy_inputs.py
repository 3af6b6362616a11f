"""Does a checkpoint use its inputs? Open-loop wrist error with the images, proprio or prompt shuffled.

    python benchmarks/policy_inputs.py --checkpoint DIR --shards 'runs/demos/demos-0000[0-1].tar' [--batches 3]

Draws training samples from robot shards through the trainer's own data path (the checkpoint's
norm stats), samples a chunk per sample from eps = 0 (deterministic), and reports the mean wrist
position error over the 32-step chunk against the demonstrated future, for the real batch and for
the batch with one input shuffled across samples. A policy that conditions on what it sees loses
much more than a few millimetres when its images belong to another sample. "holding still" is the
error of predicting no motion at all.
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

PROMPT_KEYS = ("input_ids", "attention_mask", "mm_token_type_ids")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="policy checkpoint directory")
    ap.add_argument("--shards", required=True, help="robot shard glob")
    ap.add_argument("--batches", type=int, default=3)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()

    import numpy as np
    import torch

    from services.policy.model.checkpoint import load_checkpoint
    from services.trainer.loop import Trainer, as_config

    torch.set_num_threads(1)
    shards = sorted(glob.glob(a.shards))
    if not shards:
        sys.exit(f"no shards match {a.shards}")
    with tempfile.TemporaryDirectory() as run_dir:
        cfg = as_config({
            "recipe": "posttrain", "run_dir": run_dir, "model": {"name": "egosteer-tiny"},
            "init": {"checkpoint": a.checkpoint},
            "data": {"datasets": [{"name": "robot", "shards": shards}], "buffer_size": 256, "window": 8,
                     "streams": min(2, len(shards)), "num_workers": 0, "norm_stats": "checkpoint"},
            "optim": {"steps": 1, "batch_size": a.batch_size}, "checkpoint": {"resume": False},
        })
        t = Trainer(cfg)
        batches = [{k: v for k, v in t.feed.next()["batch"].items() if isinstance(v, torch.Tensor)}
                   for _ in range(a.batches)]
        t.close()
    ck = load_checkpoint(a.checkpoint, device="cpu", dtype=torch.float32)
    model, ns = ck.model.eval(), ck.transform.norm_stats
    wrists = (0, 24)  # left and right wrist positions in the 48-D layout

    def errors(shuffle: tuple[str, ...]) -> tuple[float, float]:
        model_err, hold_err = [], []
        for b in batches:
            b = dict(b)
            B = b["actions"].shape[0]
            perm = torch.randperm(B, generator=torch.Generator().manual_seed(a.seed))
            for k in shuffle:
                b[k] = b[k][perm]
            with torch.no_grad():
                out = model.sample_actions(b, delay=0, noise=torch.zeros(B, *b["actions"].shape[1:])).actions
            for i in range(B):
                pred = ns.unnormalize_action(out[i].numpy().astype(np.float64))
                true = ns.unnormalize_action(b["actions"][i].numpy().astype(np.float64))
                for o in wrists:
                    model_err.append(np.linalg.norm(pred[:, o:o + 3] - true[:, o:o + 3], axis=1).mean())
                    hold_err.append(np.linalg.norm(true[:, o:o + 3], axis=1).mean())
        return 1e3 * float(np.mean(model_err)), 1e3 * float(np.mean(hold_err))

    real, hold = errors(())
    print(f"{a.checkpoint}: {a.batches * a.batch_size} samples, wrist error over the chunk (mm)")
    print(f"  real inputs       {real:6.1f}")
    for label, keys in (("images shuffled", ("pixel_values",)), ("proprio shuffled", ("proprio",)),
                        ("prompt shuffled", PROMPT_KEYS)):
        print(f"  {label:<17} {errors(keys)[0]:6.1f}")
    print(f"  holding still     {hold:6.1f}")


if __name__ == "__main__":
    main()
