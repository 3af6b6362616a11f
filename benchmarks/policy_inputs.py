"""Does a checkpoint use its inputs? Open-loop wrist error with the images, proprio or prompt shuffled.

    python benchmarks/policy_inputs.py --checkpoint DIR --shards 'runs/demos/demos-0000[0-1].tar' [--batches 3]

Draws training samples from robot shards through the trainer's own data path (the checkpoint's
norm stats), samples a chunk per sample from eps = 0 (deterministic), and reports the mean wrist
position error over the 32-step chunk against the demonstrated future, for the real batch and for
the batch with one input shuffled across samples. A policy that conditions on what it sees loses
much more than a few millimetres when its images belong to another sample. "holding still" is the
error of predicting no motion at all.

With ``--probe-shards`` (other episodes than ``--shards``) it also asks whether the policy learned
more than a linear function of its own proprio: in normalised action units (the model's loss space),
the mean squared error on the wrist positions of the model's conditional mean E[a | obs] (one Euler
step from zero noise: at eta = 0 the optimal velocity is E[a | obs] - eps), of the probe episodes'
mean chunk, and of a ridge regression from the normalised proprio history to the chunk, both fitted
on the probe episodes and scored on the ``--shards`` samples.

    python benchmarks/policy_inputs.py --checkpoint DIR --shards 'runs/demos/demos-0001[7-8].tar' \
        --probe-shards 'runs/demos/demos-0000[0-9].tar' --probe-batches 40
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
    ap.add_argument("--probe-shards", default=None, help="episodes to fit the mean and ridge baselines on")
    ap.add_argument("--probe-batches", type=int, default=40)
    a = ap.parse_args()

    import numpy as np
    import torch

    from services.policy.model.checkpoint import load_checkpoint
    from services.trainer.loop import Trainer, as_config

    torch.set_num_threads(1)
    shards = sorted(glob.glob(a.shards))
    if not shards:
        sys.exit(f"no shards match {a.shards}")

    def draw(paths: list[str], n: int) -> list[dict]:
        with tempfile.TemporaryDirectory() as run_dir:
            cfg = as_config({
                "recipe": "posttrain", "run_dir": run_dir, "model": {"name": "egosteer-tiny"},
                "init": {"checkpoint": a.checkpoint},
                "data": {"datasets": [{"name": "robot", "shards": paths}], "buffer_size": 256, "window": 8,
                         "streams": min(2, len(paths)), "num_workers": 0, "norm_stats": "checkpoint"},
                "optim": {"steps": 1, "batch_size": a.batch_size}, "checkpoint": {"resume": False},
            })
            t = Trainer(cfg)
            out = [{k: v for k, v in t.feed.next()["batch"].items() if isinstance(v, torch.Tensor)} for _ in range(n)]
            t.close()
        return out

    batches = draw(shards, a.batches)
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
    if a.probe_shards:
        probe(model, batches, draw, a)


def probe(model, batches: list[dict], draw, a) -> None:
    """Normalised wrist MSE: the model's E[a | obs] against a mean chunk and a ridge probe on proprio."""
    import numpy as np
    import torch

    paths = sorted(glob.glob(a.probe_shards))
    if not paths:
        sys.exit(f"no shards match {a.probe_shards}")
    fit = draw(paths, a.probe_batches)
    dims = np.r_[0:3, 24:27]

    def xy(bs: list[dict]) -> tuple:
        x = np.concatenate([b["proprio"].reshape(len(b["proprio"]), -1).numpy() for b in bs])
        y = np.concatenate([b["actions"][..., dims].reshape(len(b["actions"]), -1).numpy() for b in bs])
        return np.c_[x, np.ones(len(x))], y

    xf, yf = xy(fit)
    xt, yt = xy(batches)
    w = np.linalg.solve(xf.T @ xf + np.eye(xf.shape[1]), xf.T @ yf)
    with torch.no_grad():
        cond = np.concatenate([model.sample_actions(b, delay=0, noise=torch.zeros_like(b["actions"]), num_steps=1)
                               .actions[..., dims].reshape(len(b["actions"]), -1).numpy() for b in batches])
    mse = lambda p: float(((p - yt) ** 2).mean())  # noqa: E731
    print(f"wrist positions, normalised MSE on {len(yt)} samples (probe fitted on {len(yf)} from {len(paths)} shards)")
    print(f"  policy E[a|obs]   {mse(cond):7.4f}")
    print(f"  probe mean chunk  {mse(yf.mean(0)):7.4f}")
    print(f"  ridge on proprio  {mse(xt @ w):7.4f}")


if __name__ == "__main__":
    main()
