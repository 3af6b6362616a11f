"""Where in a task the policy fails: replay a demonstration's own commands, then hand over to the policy.

    MUJOCO_GL=egl python benchmarks/handoff_probe.py --checkpoint CK --shards 'C/*.tar' \\
        --task pick_up_object --per-task 5 --at 0,0.5,0.8,1.0

Why: an evaluation scores whole episodes, so a policy at 0/20 says nothing about which phase it
cannot do. Here each trial runs a demonstration's seed through the evaluator's stack (cameras, RTC
executor at delay 4, fingertip retargeting): one the policy was trained on (the exact scene), or a
fresh one collected on held-out seeds (``egosteer teleop collect --seed 10000``).
Until the handoff step the chunks are the demonstration's own recorded commands
(:func:`~services.teleop.policy_drivers.replay_policy`'s, as ``benchmarks/replay_ceiling.py`` sends); from then on the policy answers every request, conditioned
on the prefix the replay committed. ``--at`` takes handoff points as fractions of the moment the
demonstrating hand starts to close (the grasp: its thumb-index fingertip distance first falls 1.5 cm
below its starting value) or, with ``--at-seconds``, as seconds. 0 is the plain evaluation; a
handoff after the grasp leaves the policy only the lift (or the carry). The policy observes the
cameras from the start, and the replayed requests' states enter its proprio history, as if it had
driven.
"""

from __future__ import annotations

import argparse
import glob
import itertools
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def grasp_step(action, side: str, drop_m: float = 0.015) -> int | None:
    """First recorded step where ``side``'s commanded thumb-index distance is ``drop_m`` below its start."""
    import numpy as np

    from shared.layout import HAND_SLICES

    tips = action[:, HAND_SLICES[side].fingertips].reshape(len(action), 5, 3)
    ap = np.linalg.norm(tips[:, 0] - tips[:, 1], axis=1)
    below = np.nonzero(ap < ap[0] - drop_m)[0]
    return int(below[0]) if len(below) else None


def trace_line(sim, chunk) -> str:
    """One policy request: where the palm is from the target and what the chunk plans for that hand."""
    import numpy as np

    from shared.layout import HAND_SLICES, to_absolute

    side = sim.privileged().get("hand")
    side = side if side in ("left", "right") else "left"
    hs = HAND_SLICES[side]
    st = np.asarray(chunk.reference_state, np.float64)
    ab = to_absolute(st, np.asarray(chunk.actions, np.float64))
    R = np.asarray(sim.camera_calibration("head")[1])[:3, :3]  # world-to-camera rotation
    dw = 100 * (ab[:, hs.wrist_pos] - st[hs.wrist_pos]) @ R  # planned wrist motion, world cm

    def aperture(x):
        tips = x[hs.fingertips].reshape(5, 3)
        return 100 * float(np.linalg.norm(tips[0] - tips[1]))

    target = sim.task.roles().get("target") if sim.task is not None else None
    where = ""
    if isinstance(target, str):
        o = 100 * (sim.world.palm(side) - sim.world.pos(target))
        where = f"palm-target ({o[0]:+5.1f}, {o[1]:+5.1f}, {o[2]:+5.1f})"
    return (f"t {sim.time:5.2f} {where} thumb-index {aperture(st):4.1f} -> {aperture(ab[11]):4.1f} cm@12"
            f" | plan dz@8 {dw[7, 2]:+5.1f} dz@16 {dw[15, 2]:+5.1f} |d|@16 {np.linalg.norm(dw[15]):4.1f} cm")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--shards", required=True, help="robot shards with demonstrations of the task (training ones, or fresh ones of held-out seeds)")
    ap.add_argument("--task", required=True)
    ap.add_argument("--per-task", type=int, default=5, help="successful demonstrations to probe")
    ap.add_argument("--at", default="0,0.5,0.8,1.0", help="handoffs, fractions of the demonstration's grasp step")
    ap.add_argument("--at-seconds", default="", help="handoffs in seconds instead (overrides --at)")
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--noise-scale", type=float, default=0.0)
    ap.add_argument("--oracle-point", action="store_true",
                    help="steer the policy by the simulator's true point (act-point checkpoints), as eval --oracle-point")
    ap.add_argument("--oracle-xyz", action="store_true",
                    help="with --oracle-point: the reach also gets the simulator's true 3-D point (head camera frame) "
                         "instead of back-projecting the true pixel at the predicted depth")
    ap.add_argument("--prior-only", action="store_true",
                    help="act_point.reach_prior checkpoints: serve the reach prior alone "
                         "(act_point.reach_prior_flow_scale = 0: no flow residual)")
    ap.add_argument("--flow-scale", type=float, default=None,
                    help="act_point.reach_prior checkpoints: serve prior + this x the flow's residual")
    ap.add_argument("--trace", action="store_true",
                    help="print, at every 2nd policy request: the palm from the target (world cm), the hand's "
                         "thumb-index distance, and the chunk's planned wrist height change and distance at steps 8 and 16")
    ap.add_argument("--out", default="", help="write the per-trial results here (JSON)")
    a = ap.parse_args()

    import numpy as np

    from services.evaluation.evaluate import EvalConfig, Evaluator
    from services.teleop.policy_drivers import replay_policy
    from shared.episode import _load_npy, iter_samples
    from shared.layout import CONTROL_HZ, change_frame

    shards = sorted(glob.glob(a.shards))
    if not shards:
        sys.exit(f"no shards match {a.shards}")
    demos = []
    for _key, m in itertools.chain.from_iterable(iter_samples(s) for s in shards):
        if "robot.json" not in m:
            continue
        meta = json.loads(m["robot.json"])
        if meta["task"] != a.task or not meta.get("success"):
            continue
        action, T_c_w = _load_npy(m["action.npy"]).astype(np.float64), _load_npy(m["t_c_w.npy"])
        demos.append((int(meta["seed"]), action, change_frame(action, T_c_w[0])))
        if len(demos) >= a.per_task:
            break
    if not demos:
        sys.exit(f"no successful {a.task} demonstration in {a.shards}")

    cfg = EvalConfig(tasks=[a.task], trials=1, seed0=demos[0][0], image_size=(a.width, a.height),
                     noise_scale=a.noise_scale, oracle_point=a.oracle_point)
    ev = Evaluator(a.checkpoint, cfg)
    driver, policy_request = ev.driver, ev.driver.request
    if a.oracle_xyz:
        if not a.oracle_point:
            sys.exit("--oracle-xyz needs --oracle-point")
        from perfect_perception_eval import install_true_xyz  # the locator's reach too, not only the pointer's

        install_true_xyz(driver.runtime.model, ev)
    if a.prior_only or a.flow_scale is not None:
        model = driver.runtime.model
        if model.reach_prior is None:
            sys.exit("--prior-only and --flow-scale need a checkpoint with act_point.reach_prior")
        model.config.act_point.reach_prior_flow_scale = 0.0 if a.prior_only else a.flow_scale
        model.config.validate()
    plan: dict[str, object] = {}
    horizon = driver.runtime.config.inputs.chunk_horizon

    def request(req, state, t):
        if req.step < plan["handoff"]:  # the demonstration's commands, prefix kept as executing
            chunk = plan["replay"].fn(req.step, state, req.prefix)
            driver.runtime.states.add(req.step, state)  # the proprio history sees the replayed states
            driver.counts["replayed"] += 1
            driver._push(req.step, (req.step, chunk))
        else:
            policy_request(req, state, t)
            driver.counts["policy"] += 1
            if a.trace and driver.counts["policy"] % 2 == 1 and driver.last_chunk is not None:
                print("    " + trace_line(ev.stack.sim, driver.last_chunk), flush=True)

    driver.request = request
    if a.at_seconds:
        points = [("s", float(x)) for x in a.at_seconds.split(",") if x]
    else:
        points = [("f", float(x)) for x in a.at.split(",") if x]
    rows = []
    t0 = time.perf_counter()
    for seed, action, cam in demos:
        ev.stack.sim.reset(a.task, seed)
        side = ev.stack.sim.privileged().get("hand") or "left"
        g = grasp_step(action, side if side in ("left", "right") else "left")
        for kind, x in points:
            if kind == "s":
                k = int(round(x * CONTROL_HZ))
            elif g is None:
                print(f"{a.task} seed {seed}: the hand never closes in this demonstration; use --at-seconds", flush=True)
                break
            else:
                k = int(round(x * g))
            plan.update(handoff=k, replay=replay_policy(cam, horizon=horizon))
            tr = ev.trial(a.task, seed)
            rows.append({"seed": seed, "handoff_step": k, "at": x, "grasp_step": g, "success": tr.success,
                         "reason": tr.reason, "progress": tr.progress,
                         "closest_m": tr.extra.get("closest_approach_m")})
            print(f"{a.task} seed {seed} handoff {x:g} (step {k}, grasp at {g}, demo {len(cam) / CONTROL_HZ:.1f} s): "
                  f"{'success' if tr.success else tr.reason} progress {100 * tr.progress:.0f} %"
                  + (f" closest {100 * rows[-1]['closest_m']:.1f} cm" if rows[-1]["closest_m"] is not None else ""),
                  flush=True)
    print(f"\n| handoff ({'s' if a.at_seconds else 'x grasp step'}) | success |\n|---|---|")
    for kind, x in points:
        v = [r["success"] for r in rows if r["at"] == x]
        print(f"| {x:g} | {sum(v)}/{len(v)} |")
    print(f"\n{time.perf_counter() - t0:.0f} s wall")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
