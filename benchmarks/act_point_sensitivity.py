"""How much does a policy's chunk move when its act point moves? (Is the action expert using the point?)

For frames ``--frames`` of each demonstration of the given tasks, sample a chunk conditioned on the true
act point and on the same point shifted by ``--shift`` of the image width to the left and to the right
(everything else equal, deterministic sampling), and report how far the instructed wrist's position at
the chunk's end moves, against how far a point that far over lies on the table (the demonstrations'
geometry). A policy that reaches where it is pointed moves its chunk with the point. Frame 0 alone says
little: the scripted demonstrations hold still for their first chunk (the wrist moves 0.1 cm), so the
default is frames 30 and 45, where they move 10-16 cm.

    .venv/bin/python benchmarks/act_point_sensitivity.py --checkpoint CK --shards 'runs/s15/demos_0/*.tar'
"""

from __future__ import annotations


import numpy as np
import torch


def main() -> None:
    from demo_episodes import demo_parser

    ap = demo_parser(__doc__)
    ap.add_argument("--episodes", type=int, default=10, help="per task")
    ap.add_argument("--shift", type=float, default=0.1, help="of the image width")
    ap.add_argument("--frames", default="30,45", help="frames of each demonstration to sample at")
    args = ap.parse_args()

    from demo_episodes import demo_episodes, deterministic_chunk, instructed_wrist, load_policy, observation
    from services.policy.model.preprocess import act_point_uv

    model, tf, cfg, asm = load_policy(args.checkpoint)
    if not cfg.act_point.enabled:
        raise SystemExit(f"{args.checkpoint} has no act point")
    tasks = args.tasks.split(",")
    out: dict[str, list[float]] = {t: [] for t in tasks}
    geo: dict[str, list[float]] = {t: [] for t in tasks}
    for task, le in demo_episodes(args.shards, tasks, tuple(cfg.inputs.cameras), args.episodes):
        if le.act_point is None:
            continue
        for t in (int(x) for x in args.frames.split(",")):
            if t + cfg.inputs.chunk_horizon > len(le):
                continue
            s = asm.assemble(le, t, 0, 0)
            K, T = s["intrinsics"]["head"], s["T_cam_ref"]
            uv, ok = act_point_uv(s["act_point"], T, K, s["images"]["head"].shape[1:3])
            if not ok:
                continue
            item, ws = observation(tf, s), instructed_wrist(le)
            ends = [deterministic_chunk(model, tf, item, torch.tensor([[min(max(uv[0] + du, 0.0), 1.0), uv[1]]]))[-1, ws]
                    for du in (-args.shift, args.shift)]
            out[task].append(float(np.linalg.norm(ends[1] - ends[0]) / 2))
            depth = (T[:3, :3] @ s["act_point"] + T[:3, 3])[2]
            geo[task].append(float(args.shift * s["images"]["head"].shape[2] / K[0, 0] * depth))
    for t in tasks:
        if out[t]:
            print(f"{t}: {len(out[t])} chunks; chunk-end wrist moves {100 * np.mean(out[t]):.2f} cm per "
                  f"{args.shift:.2f} image-width shift of the point; the point itself moves {100 * np.mean(geo[t]):.1f} cm")


if __name__ == "__main__":
    main()
