"""Training loss on held-out demonstrations vs on training ones: does the policy generalise or memorise?

With an ``act_point`` checkpoint it also reports the pointer's accuracy (the labelled head-camera cell)
on both: a pointer that is right on the training scenes and wrong on new ones has learned the scenes.

Same checkpoint, same sampling (every ``--stride``-th frame, fixed noise and flow times, eval mode),
per task: the flow-matching loss on episodes the model was trained on against episodes from seeds it
never saw. A held-out loss far above the training loss says the model recognises training scenes
rather than reading where the objects are.

    .venv/bin/python benchmarks/heldout_loss.py --checkpoint CK --train 'runs/s15/demos_0/demos-00000.tar' \
        --heldout 'runs/s15/heldout/*.tar'
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np
import torch


def losses(model, tf, asm, pattern: str, per_task: int, stride: int, cameras) -> tuple[dict, dict]:
    """Per task: the CFM loss of every 16-sample batch, and its pointer accuracy (act_point only)."""
    from demo_episodes import demo_episodes

    out: dict[str, list[float]] = defaultdict(list)
    acc: dict[str, list[float]] = defaultdict(list)
    for task, le in demo_episodes(pattern, None, cameras, per_task):
        items = [tf(asm.assemble(le, t, 0, 4), train=False) for t in range(0, len(le), stride)]
        for i in range(0, len(items), 16):
            with torch.no_grad():
                g = torch.Generator().manual_seed(i)
                res = model.compute_loss(tf.collate(items[i:i + 16]), generator=g)
                out[task].append(float(res.cfm))
                if "act_point/acc" in res.metrics:
                    acc[task].append(float(res.metrics["act_point/acc"]))
    return out, acc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--train", required=True)
    ap.add_argument("--heldout", required=True)
    ap.add_argument("--per-task", type=int, default=2)
    ap.add_argument("--stride", type=int, default=8)
    args = ap.parse_args()

    from demo_episodes import load_policy

    model, tf, cfg, asm = load_policy(args.checkpoint)
    cams = tuple(cfg.inputs.cameras)
    tr, tr_acc = losses(model, tf, asm, args.train, args.per_task, args.stride, cams)
    ho, ho_acc = losses(model, tf, asm, args.heldout, args.per_task, args.stride, cams)
    point = bool(tr_acc and ho_acc)
    print(f"{'task':16s} {'train CFM':>10s} {'held-out CFM':>13s} {'ratio':>6s}"
          + (f" {'train pointer':>14s} {'held-out pointer':>17s}" if point else ""))
    for t in sorted(set(tr) & set(ho)):
        a, b = np.mean(tr[t]), np.mean(ho[t])
        row = f"{t:16s} {a:10.4f} {b:13.4f} {b / a:6.1f}"
        if point:
            row += f" {100 * np.mean(tr_acc[t]):13.0f}% {100 * np.mean(ho_acc[t]):16.0f}%"
        print(row)


if __name__ == "__main__":
    main()
