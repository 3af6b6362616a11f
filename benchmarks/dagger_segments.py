"""What a DAgger round's intervention segments teach, per task, before a refinement learns it.

Why: refinements on the scripted operator's segments cost the tasks that worked, sessions 8-24. The
segments are the only new labels, so look at them: how long the instructed hand stays still after
the takeover (a still hand mid-task is a stall to imitate), how far the idle hand moves meanwhile,
when the operator took over, and whether its correction ended in a success.

    .venv/bin/python benchmarks/dagger_segments.py 'runs/dagger/*.tar'

Session 24 (the served ``h10``, 6 tasks x 12 attempts): before the takeover fix each one-handed
segment opened with a median 1.23-1.30 s of a still working hand while the idle hand was parked;
after it, 0.22-0.27 s. Most takeovers came at 3.03 s (the stall timer starts with the episode),
and 11 of 57 corrections failed (all 4 ``lift_box`` ones).
"""

from __future__ import annotations

import argparse
import glob
from collections import defaultdict

import numpy as np

MOVED_M = 0.01  # the instructed hand has started once its wrist is this far from the takeover pose
STALL_S = (2.95, 3.10)  # a takeover in this window came the moment dagger-round's default 3 s stall timer ran out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("shards", help="glob of DAgger shards (egosteer dagger-round --out DIR: DIR/*.tar)")
    args = ap.parse_args()

    from services.teleop.recorder import read_robot_shard
    from shared.layout import HAND_SLICES

    rows: dict[str, list[tuple[float, float, float, float, bool]]] = defaultdict(list)
    paths = sorted(glob.glob(args.shards))
    if not paths:
        raise SystemExit(f"no shards match {args.shards!r}")
    for p in paths:
        for ep in read_robot_shard(p):
            info = ep.robot
            st = np.asarray(ep.episode.state, np.float64)
            iv = np.flatnonzero(np.asarray(ep.intervention, bool))
            if len(iv) == 0:
                continue
            seg = st[iv[0]: iv[-1] + 1]
            hand = info.get("hand")
            working = [hand] if hand in ("left", "right") else ["left", "right"]
            idle = [s for s in ("left", "right") if s not in working]
            d = np.max([np.linalg.norm(seg[:, HAND_SLICES[s].wrist_pos] - seg[0, HAND_SLICES[s].wrist_pos], axis=1)
                        for s in working], axis=0)
            moved = np.flatnonzero(d > MOVED_M)
            k = int(moved[0]) if len(moved) else len(seg)
            idle_m = 0.0
            if idle:
                s = idle[0]
                idle_m = float(np.linalg.norm(seg[min(k, len(seg) - 1), HAND_SLICES[s].wrist_pos] - seg[0, HAND_SLICES[s].wrist_pos]))
            fps = float(info.get("fps", 30.0))
            start = info.get("dagger_segment", [0, 0])[0] / fps
            rows[str(info.get("task"))].append((k / fps, idle_m, len(seg) / fps, start, bool(info.get("success"))))
    print(f"{'task':16s} {'n':>3s} {'still (s) med/max':>18s} {'idle hand moved (cm)':>21s} {'segment (s)':>11s} "
          f"{'takeover (s) med':>16s} {'at 3.0-3.1 s':>12s} {'failed':>6s}")
    for task in sorted(rows):
        a = np.array([r[:4] for r in rows[task]])
        ok = [r[4] for r in rows[task]]
        at3 = int(np.sum((a[:, 3] > STALL_S[0]) & (a[:, 3] < STALL_S[1])))
        print(f"{task:16s} {len(a):3d} {np.median(a[:, 0]):9.2f} / {a[:, 0].max():5.2f} {100 * np.median(a[:, 1]):21.1f} "
              f"{np.median(a[:, 2]):11.1f} {np.median(a[:, 3]):16.2f} {at3:12d} {len(ok) - sum(ok):6d}")


if __name__ == "__main__":
    main()
