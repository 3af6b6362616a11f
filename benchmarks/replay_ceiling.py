"""The ceiling of imitation: replay recorded demonstrations through the *policy* path.

    python benchmarks/replay_ceiling.py --shards 'runs/demos/*.tar' [--per-task 4] [--tasks a,b]
                                        [--target action|state|both]

A policy that predicted its training targets perfectly would send, at every request, the recorded
chunk ``target[s:s+32]`` (camera frame). This script does exactly that, on the demonstration's own
seed, through the arbiter's RTC executor at delay 4 (the committed prefix executed as sent), the
controller's fingertip retargeting and the simulator: what is lost here is lost to any policy
trained on these targets, however well it learns.

``--target action`` replays the episodes' ``action.npy`` (the training target); ``state`` replays
the next measured state (``state[t+1]``, the target the recorder wrote before robot episodes carried
their commands). No rendering: success does not depend on the cameras.
"""

from __future__ import annotations

import argparse
import glob
import itertools
import json
import os
import sys
import time
from collections import defaultdict

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def replay(task: str, seed: int, cam_targets, latency: int = 4):
    from services.teleop.policy_drivers import replay_policy
    from services.teleop.stack import RobotStack

    stack = RobotStack(image_size=None, policy=replay_policy(cam_targets, latency_steps=latency))
    return stack.run_episode(task, seed, driver="policy")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shards", required=True, help="robot shard glob (egosteer teleop collect --out)")
    ap.add_argument("--per-task", type=int, default=4, help="episodes per task")
    ap.add_argument("--tasks", default="", help="comma-separated tasks (default: every task in the shards)")
    ap.add_argument("--target", choices=("action", "state", "both"), default="both")
    a = ap.parse_args()

    import numpy as np

    from shared.episode import _load_npy, iter_samples
    from shared.layout import change_frame

    shards = sorted(glob.glob(a.shards))
    if not shards:
        sys.exit(f"no shards match {a.shards}")
    want = {t for t in a.tasks.split(",") if t}
    targets = ("action", "state") if a.target == "both" else (a.target,)
    taken: dict[str, int] = defaultdict(int)
    ok: dict[tuple[str, str], list[bool]] = defaultdict(list)
    t0 = time.perf_counter()
    for key, m in itertools.chain.from_iterable(iter_samples(s) for s in shards):
        if "robot.json" not in m:
            continue
        meta = json.loads(m["robot.json"])
        task, seed = meta["task"], int(meta["seed"])
        if (want and task not in want) or taken[task] >= a.per_task or not meta.get("success"):
            continue
        taken[task] += 1
        state, T_c_w = _load_npy(m["state.npy"]), _load_npy(m["t_c_w.npy"])
        series = {"action": _load_npy(m["action.npy"]), "state": np.concatenate([state[1:], state[-1:]])}
        for tg in targets:
            cam = change_frame(series[tg].astype(np.float64), T_c_w[0])  # the head camera is fixed in the sim
            r = replay(task, seed, cam)
            ok[(task, tg)].append(bool(r.success))
            print(f"{task} seed {seed} target={tg}: {'success' if r.success else r.reason} "
                  f"({r.sim_time:.1f} s; demonstration {len(cam) / 30:.1f} s)", flush=True)
    print(f"\n| task | {' | '.join(f'replayed {t}' for t in targets)} |")
    print("|---|" + "---|" * len(targets))
    tot = {t: [0, 0] for t in targets}
    for task in sorted(taken):
        cells = []
        for t in targets:
            v = ok[(task, t)]
            tot[t][0] += sum(v)
            tot[t][1] += len(v)
            cells.append(f"{sum(v)}/{len(v)}")
        print(f"| `{task}` | {' | '.join(cells)} |")
    print(f"| all | {' | '.join(f'{tot[t][0]}/{tot[t][1]}' for t in targets)} |")
    print(f"\n{time.perf_counter() - t0:.0f} s wall")


if __name__ == "__main__":
    main()
