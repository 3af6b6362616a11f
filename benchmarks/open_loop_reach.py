"""Open-loop reach error: from demonstration states, how far is a chunk's end from the demonstration's?

For frames t = 0, 15, 30, 45 of each demonstration of the given tasks, sample one deterministic chunk
(zero initial noise) from the demonstration's own observation and compare the instructed wrist's
position at the chunk's end (t + 31) with the demonstration's command there. Reports per task the mean
error, how far the demonstration moved over the chunk and how far the chunk moved. A closed-loop
failure with small open-loop errors is compounding drift; large ones say the chunks already miss.

    .venv/bin/python benchmarks/open_loop_reach.py --checkpoint CK --shards 'runs/s15/heldout/*.tar'
"""

from __future__ import annotations

import argparse
import glob
from collections import defaultdict

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--shards", required=True)
    ap.add_argument("--tasks", default="pick_up_object,ball_in_bucket,press_button")
    ap.add_argument("--frames", default="0,15,30,45")
    args = ap.parse_args()

    from services.policy.model import load_checkpoint
    from services.trainer.episodes import SampleAssembler, index_shard, load_episode
    from shared.layout import HAND_SLICES, change_frame

    ck = load_checkpoint(args.checkpoint, with_world_model=False)
    model, tf, cfg = ck.model.eval(), ck.transform, ck.config
    asm = SampleAssembler(cfg)
    tasks, frames = args.tasks.split(","), [int(x) for x in args.frames.split(",")]
    rows: dict[str, list[tuple[float, float, float]]] = defaultdict(list)
    h = cfg.inputs.chunk_horizon
    for shard in sorted(glob.glob(args.shards)):
        for entry in index_shard(shard).episodes:
            if entry.task not in tasks:
                continue
            le = load_episode(shard, entry, tuple(cfg.inputs.cameras))
            ws = HAND_SLICES["left" if "left hand" in le.ep.instructions[0].lower() else "right"].wrist_pos
            for t in frames:
                if t + h > len(le):
                    continue
                s = asm.assemble(le, t, 0, 0)
                item = tf({k: v for k, v in s.items() if k not in ("actions", "action_mask", "delay", "act_point")})
                with torch.no_grad():
                    a = model.sample_actions(tf.collate([item]), noise=torch.zeros(1, h, 48)).actions
                pred = tf.decode_actions(a[0].numpy(), item["state_t"])
                demo = change_frame(s["actions"], s["T_cam_ref"])
                now = item["state_t"][ws]
                rows[entry.task].append((float(np.linalg.norm(pred[-1, ws] - demo[-1, ws])),
                                         float(np.linalg.norm(demo[-1, ws] - now)), float(np.linalg.norm(pred[-1, ws] - now))))
    print(f"{'task':16s} {'chunks':>6s} {'end error cm':>12s} {'demo moved cm':>13s} {'chunk moved cm':>14s}")
    for t in tasks:
        if rows[t]:
            e, d, p = (100 * np.mean(x) for x in zip(*rows[t]))
            print(f"{t:16s} {len(rows[t]):6d} {e:12.1f} {d:13.1f} {p:14.1f}")


if __name__ == "__main__":
    main()
