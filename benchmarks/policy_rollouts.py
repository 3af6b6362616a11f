"""Record the policy's own attempts, whole, as robot shards: the frames its perception meets when it drives.

A DAgger round (``egosteer dagger-round``) writes only the operator's correction segments: the right
*actions*. A point locator trained on demonstrations and fresh scenes sees the hand only where the
scripted operator puts it; on the states the policy's own attempts reach it drifts (session 40: 11-15 px
on the pick, confidently wrong). Its labels need no operator: every recorded frame carries the
simulator's act point, so every frame of an attempt, failed or not, is a labelled perception sample.
These shards are for ``locator_fit.py --extend --shards`` only: their actions are the policy's, never
training targets for the expert (each episode's ``source.driver`` is ``policy``, its key ends ``policy_rollout``).

Nobody intervenes; the stack, the seeds and the execution schedule are ``egosteer eval``'s. Use seeds
apart from the evaluation's (10000-10019) to keep it held out.

    MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python benchmarks/policy_rollouts.py --checkpoint CK \\
        --tasks pick_up_object,ball_in_bucket --episodes 10 --seed0 40000 --out ROLL
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--tasks", required=True)
    ap.add_argument("--episodes", type=int, default=10, help="attempts per task (seeds from --seed0)")
    ap.add_argument("--seed0", type=int, default=40000)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--noise-scale", type=float, default=0.0)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()

    import torch

    from services.evaluation.evaluate import check_checkpoint, check_tasks
    from services.policy.runtime import PolicyRuntime
    from services.teleop.policy_drivers import RuntimePolicy
    from services.teleop.recorder import EpisodeRecorder, RobotShardWriter
    from services.teleop.stack import RobotStack

    tasks = check_tasks([t for t in a.tasks.split(",") if t])
    check_checkpoint(a.checkpoint, 4)
    torch.set_num_threads(1)
    runtime = PolicyRuntime(a.checkpoint, device="cpu", max_frame_age_s=1.0, noise_scale=a.noise_scale)
    driver = RuntimePolicy(runtime, latency_steps=4)
    stack = RobotStack(image_size=(a.width, a.height), policy=driver)
    writer = RobotShardWriter(Path(a.out), prefix="rollouts", episodes_per_shard=64)
    t0, n, ok, frames = time.perf_counter(), 0, 0, 0
    try:
        for task in tasks:
            for seed in range(a.seed0, a.seed0 + a.episodes):
                # depth only for a locator that reads it (act_point.locator_depth): 24 KiB a frame at 128x96
                rec = EpisodeRecorder(cameras=tuple(runtime.cameras), depth=runtime.wants_depth, keep_failures=True,
                                      attempt_label="policy_rollout")
                driver.reset(seed=seed)
                res = stack.run_episode(task, seed, driver="policy", recorder=rec)
                n, ok = n + 1, ok + res.success
                if res.episode is not None:
                    frames += len(res.episode.intervention)
                    writer.write(res.episode)
                print(f"[{n}/{len(tasks) * a.episodes}] {task} seed {seed}: {res.reason} "
                      f"({ok} ok, {frames} frames, {time.perf_counter() - t0:.0f} s)", flush=True)
    except BaseException:
        writer.abort()
        raise
    writer.close()
    print(f"wrote {n} attempts ({ok} successes, {frames} frames) to {len(writer.shards)} shards in {a.out}")


if __name__ == "__main__":
    main()
