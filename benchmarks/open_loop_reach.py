"""Open-loop reach error: from demonstration states, how far is a chunk's end from the demonstration's?

For frames t = 0, 15, 30, 45 of each demonstration of the given tasks, sample one deterministic chunk
(zero initial noise) from the demonstration's own observation and compare the instructed wrist's
position at the chunk's end (t + 31) with the demonstration's command there. Reports per task the mean
error, how far the demonstration moved over the chunk and how far the chunk moved, and the same two
for the other (idle) hand: how far its commanded target is from its measured position (the scripted
operator holds it at a fixed target) and the chunk's error against that target. A closed-loop
failure with small open-loop errors is compounding drift; large ones say the chunks already miss.

    .venv/bin/python benchmarks/open_loop_reach.py --checkpoint CK --shards 'runs/s15/heldout/*.tar'
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np


def main() -> None:
    from demo_episodes import demo_parser

    ap = demo_parser(__doc__)
    ap.add_argument("--frames", default="0,15,30,45")
    args = ap.parse_args()

    from demo_episodes import demo_episodes, deterministic_chunk, instructed_wrist, load_policy, observation
    from shared.layout import HAND_SLICES, change_frame

    model, tf, cfg, asm = load_policy(args.checkpoint)
    tasks, frames = args.tasks.split(","), [int(x) for x in args.frames.split(",")]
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


if __name__ == "__main__":
    main()
