"""How much does a policy's chunk move when its act point moves? (Is the action expert using the point?)

For the first frame of each demonstration of the given tasks, sample a chunk conditioned on the true
act point and on the same point shifted by ``--shift`` of the image width to the left and to the right
(everything else equal, deterministic sampling), and report how far the instructed wrist's position at
the chunk's end moves, against how far a point that far over lies on the table (the demonstrations'
geometry). A policy that reaches where it is pointed moves its chunk with the point.

    .venv/bin/python benchmarks/act_point_sensitivity.py --checkpoint CK --shards 'runs/s15/demos_0/*.tar'
"""

from __future__ import annotations

import argparse
import glob

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--shards", required=True)
    ap.add_argument("--tasks", default="pick_up_object,ball_in_bucket,press_button")
    ap.add_argument("--episodes", type=int, default=10, help="per task")
    ap.add_argument("--shift", type=float, default=0.1, help="of the image width")
    args = ap.parse_args()

    from services.policy.model import load_checkpoint
    from services.policy.model.preprocess import act_point_uv
    from services.trainer.episodes import SampleAssembler, index_shard, load_episode
    from shared.layout import HAND_SLICES

    ck = load_checkpoint(args.checkpoint, with_world_model=False)
    model, tf, cfg = ck.model.eval(), ck.transform, ck.config
    if not cfg.act_point.enabled:
        raise SystemExit(f"{args.checkpoint} has no act point")
    asm = SampleAssembler(cfg)
    tasks = args.tasks.split(",")
    seen = {t: 0 for t in tasks}
    out: dict[str, list[float]] = {t: [] for t in tasks}
    geo: dict[str, list[float]] = {t: [] for t in tasks}
    for shard in sorted(glob.glob(args.shards)):
        idx = index_shard(shard)
        for entry in idx.episodes:
            task = entry.task
            if task not in seen or seen[task] >= args.episodes:
                continue
            le = load_episode(shard, entry, tuple(cfg.inputs.cameras))
            if le.act_point is None:
                continue
            seen[task] += 1
            side = "left" if "left hand" in le.ep.instructions[0].lower() else "right"
            s = asm.assemble(le, 0, 0, 0)
            K = s["intrinsics"]["head"]
            uv, ok = act_point_uv(s["act_point"], s["T_cam_ref"], K, s["images"]["head"].shape[1:3])
            if not ok:
                continue
            item = tf({k: v for k, v in s.items() if k not in ("actions", "action_mask", "delay", "act_point")})
            batch = tf.collate([item])
            ends = []
            for du in (-args.shift, 0.0, args.shift):
                p = torch.tensor([[min(max(uv[0] + du, 0.0), 1.0), uv[1]]], dtype=torch.float32)
                a = model.sample_actions(batch, point=p, noise=torch.zeros(1, cfg.inputs.chunk_horizon, 48)).actions
                absolute = tf.decode_actions(a[0].numpy(), item["state_t"])
                ends.append(absolute[-1, HAND_SLICES[side].wrist_pos])
            out[task].append(float(np.linalg.norm(ends[2] - ends[0]) / 2))
            pc = s["T_cam_ref"][:3, :3] @ s["act_point"] + s["T_cam_ref"][:3, 3]
            geo[task].append(float(args.shift * s["images"]["head"].shape[2] / K[0, 0] * pc[2]))
        if all(v >= args.episodes for v in seen.values()):
            break
    for t in tasks:
        if out[t]:
            print(f"{t}: {len(out[t])} episodes; chunk-end wrist moves {100 * np.mean(out[t]):.2f} cm per "
                  f"{args.shift:.2f} image-width shift of the point; the point itself moves {100 * np.mean(geo[t]):.1f} cm")


if __name__ == "__main__":
    main()
