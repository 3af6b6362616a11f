"""Open-loop reach error: from demonstration states, how far is a chunk's end from the demonstration's?

For frames t = 0, 15, 30, 45 of each demonstration of the given tasks, sample one deterministic chunk
(zero initial noise) from the demonstration's own observation and compare the instructed wrist's
position at the chunk's end (t + 31) with the demonstration's command there. Reports per task the mean
error, how far the demonstration moved over the chunk and how far the chunk moved, and the same two
for the other (idle) hand: how far its commanded target is from its measured position (the scripted
operator holds it at a fixed target) and the chunk's error against that target. A closed-loop
failure with small open-loop errors is compounding drift; large ones say the chunks already miss.

``--noise-scales 0,0.5,1`` samples ``--samples`` chunks per frame from the same initial noise drawn
once per frame, scaled (0 is the deterministic chunk, 1 the training distribution), and adds the
error at chunk step 12 (the steps the executor runs from a chunk: 4 committed + 8 new), what
holding still would miss there (how far the demonstration moved by step 12), the best of the
``--samples`` chunks there and their spread about their mean (a demonstration inside a wide cloud
of samples: the model is unsure; outside a narrow one: it is wrong), and the roughness (mean norm of the wrist's second difference per step). Why: zero noise is not a typical
draw of a 1536-D Gaussian, and a chunk integrated from it can move less than any sampled one.

    .venv/bin/python benchmarks/open_loop_reach.py --checkpoint CK --shards 'runs/s15/heldout/*.tar'
    .venv/bin/python benchmarks/open_loop_reach.py --checkpoint CK --shards 'C/*.tar' --tasks pick_up_object \\
        --frames 30,50 --noise-scales 0,0.25,0.5,1
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np


def main() -> None:
    from demo_episodes import demo_parser

    ap = demo_parser(__doc__)
    ap.add_argument("--frames", default="0,15,30,45")
    ap.add_argument("--noise-scales", default="", help="e.g. 0,0.5,1: sampled chunks at each initial-noise scale")
    ap.add_argument("--samples", type=int, default=4, help="chunks per frame and scale (with --noise-scales)")
    args = ap.parse_args()

    from demo_episodes import demo_episodes, deterministic_chunk, instructed_wrist, load_policy, observation
    from shared.layout import HAND_SLICES, change_frame

    model, tf, cfg, asm = load_policy(args.checkpoint)
    tasks, frames = args.tasks.split(","), [int(x) for x in args.frames.split(",")]
    scales = [float(x) for x in args.noise_scales.split(",") if x]
    if scales:
        return by_noise_scale(model, tf, cfg, asm, args, tasks, frames, scales)
    rows: dict[str, list[tuple[float, float, float, float, float]]] = defaultdict(list)
    h = cfg.inputs.chunk_horizon
    for task, le in demo_episodes(args.shards, tasks, tuple(cfg.inputs.cameras)):
        ws = instructed_wrist(le)
        idle = HAND_SLICES["right" if ws == HAND_SLICES["left"].wrist_pos else "left"].wrist_pos
        for t in (t for t in frames if t + h <= len(le)):
            s = asm.assemble(le, t, 0, 0)
            item = observation(tf, s)
            pred, demo, now = deterministic_chunk(model, tf, item), change_frame(s["actions"], s["T_cam_ref"]), item["state_t"][ws]
            still = item["state_t"][idle]
            rows[task].append((float(np.linalg.norm(pred[-1, ws] - demo[-1, ws])),
                               float(np.linalg.norm(demo[-1, ws] - now)), float(np.linalg.norm(pred[-1, ws] - now)),
                               float(np.linalg.norm(demo[-1, idle] - still)), float(np.linalg.norm(pred[-1, idle] - demo[-1, idle]))))
    print(f"{'task':16s} {'chunks':>6s} {'end error cm':>12s} {'demo moved cm':>13s} {'chunk moved cm':>14s}"
          f" {'idle hand: target cm':>20s} {'error cm':>8s}")
    for t in tasks:
        if rows[t]:
            e, d, p, di, pi = (100 * np.mean(x) for x in zip(*rows[t]))
            print(f"{t:16s} {len(rows[t]):6d} {e:12.1f} {d:13.1f} {p:14.1f} {di:20.1f} {pi:8.1f}")


def by_noise_scale(model, tf, cfg, asm, args, tasks: list[str], frames: list[int], scales: list[float]) -> None:
    """The instructed wrist's errors and motion per task and initial-noise scale (one noise draw per frame)."""
    import torch

    from demo_episodes import demo_episodes, instructed_wrist, observation
    from shared.layout import change_frame

    h, n = cfg.inputs.chunk_horizon, args.samples
    gen = torch.Generator().manual_seed(0)
    rows: dict[tuple[str, float], list[tuple[float, ...]]] = defaultdict(list)
    for task, le in demo_episodes(args.shards, tasks, tuple(cfg.inputs.cameras)):
        ws = instructed_wrist(le)
        for t in (t for t in frames if t + h <= len(le)):
            s = asm.assemble(le, t, 0, 0)
            item = observation(tf, s)
            demo, now = change_frame(s["actions"], s["T_cam_ref"])[:, ws], item["state_t"][ws]
            eps, batch = torch.randn(n, h, 48, generator=gen), tf.collate([item] * n)
            for sc in scales:
                with torch.no_grad():
                    acts = model.sample_actions(batch, noise=sc * eps).actions
                w = np.stack([tf.decode_actions(a.numpy(), item["state_t"])[:, ws] for a in acts])  # (n, h, 3)
                rows[(task, sc)].append((
                    float(np.linalg.norm(demo[-1] - now)), float(np.mean(np.linalg.norm(w[:, -1] - now, axis=1))),
                    float(np.mean(np.linalg.norm(w[:, -1] - demo[-1], axis=1))),
                    float(np.mean(np.linalg.norm(w[:, 11] - demo[11], axis=1))),
                    float(np.mean(np.linalg.norm(np.diff(w, 2, axis=1), axis=2))),
                    float(np.linalg.norm(demo[11] - now)),  # holding still misses step 12 by this
                    float(np.min(np.linalg.norm(w[:, 11] - demo[11], axis=1))),
                    float(np.mean(np.linalg.norm(w[:, 11] - w[:, 11].mean(0), axis=1)))))
    print(f"{'task':16s} {'scale':>5s} {'chunks':>6s} {'demo moved cm':>13s} {'chunk moved cm':>14s} {'end error cm':>12s}"
          f" {'step-12 error cm':>16s} {'holding still cm':>16s} {'best of n cm':>12s} {'spread cm':>9s} {'roughness mm':>12s}")
    for task in tasks:
        for sc in scales:
            r = rows.get((task, sc))
            if r:
                d, p, e, e12, rough, still, best, spread = np.mean(r, axis=0)
                print(f"{task:16s} {sc:5.2f} {len(r) * n:6d} {100 * d:13.1f} {100 * p:14.1f} {100 * e:12.1f}"
                      f" {100 * e12:16.1f} {100 * still:16.1f} {100 * best:12.1f} {100 * spread:9.1f} {1000 * rough:12.2f}")


if __name__ == "__main__":
    main()
