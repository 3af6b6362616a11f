"""Closed loop, chunk by chunk: what the policy plans for the instructed wrist, conditioned on its
committed prefix (training-time RTC, what the executor runs) and unconditioned on the same observation.

Why: an evaluation says a hand stalls above its target; this says why. At every ``--every``-th
inference of one in-process trial (``egosteer eval``'s own stack and schedule) the same request is
answered twice, once as the executor asks (delay 4, conditioned on the committed prefix) and once
with no prefix, and the instructed wrist's planned world-frame motion is printed: height change at
chunk steps 4, 8, 12, 16, 24 and 32 (cm, + is up) and the horizontal move at step 32, with the
hand's thumb-index fingertip distance now and as planned at step 12 (a closing hand shrinks it) and,
for tasks with one target, where the palm is from the target (world, cm). Only the
conditioned chunk is executed, so at ``--noise-scale 0`` (the default) the trial is the one
``egosteer eval`` runs; with noise the extra inference draws from the same generator and the trial
differs.

    MUJOCO_GL=egl .venv/bin/python benchmarks/chunk_probe.py --checkpoint CK --task press_button --seed 10000

Session 20 (``dt_a``, ``press_button`` seed 10000): hovering above the button, each conditioned chunk
first rises 0.5-1.2 cm and plans the press only after step 16, which the executor (8 new steps per
chunk) never reaches; the unconditioned chunk of the same observation goes down 4-6 cm.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

STEPS = (3, 7, 11, 15, 23, 31)  # chunk indices printed (steps 4, 8, ..., 32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--task", required=True)
    ap.add_argument("--seed", type=int, default=10_000)
    ap.add_argument("--every", type=int, default=3, help="probe every N-th inference")
    ap.add_argument("--noise-scale", type=float, default=0.0)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--prefix-mode", default="rtc", help="rtc | naive | guided (the executed chunk's)")
    ap.add_argument("--reach", action="store_true",
                    help="also print the act point, its predicted depth and reach against the simulator's, and "
                         "the expert's reach fraction lam per chunk step (act_point.reach checkpoints)")
    args = ap.parse_args()

    import torch

    from services.evaluation.evaluate import EvalConfig, Evaluator
    from services.policy.runtime import PolicyRuntime
    from shared.layout import HAND_SLICES, to_absolute

    torch.set_num_threads(args.threads)
    rt = PolicyRuntime(args.checkpoint, device="cpu", max_frame_age_s=1.0, noise_scale=args.noise_scale,
                       prefix_mode=args.prefix_mode)
    cfg = EvalConfig(tasks=[args.task], trials=1, seed0=args.seed, image_size=(args.width, args.height),
                     noise_scale=args.noise_scale, prefix_mode=args.prefix_mode)
    ev = Evaluator(args.checkpoint, cfg, runtime=rt)
    executed = rt.infer
    count = [0]
    seen: dict[str, object] = {}  # the reach taps of the executed chunk (--reach)

    def plan(chunk) -> tuple[np.ndarray, np.ndarray]:
        """(reference state (48,), absolute planned states (32, 48)) of a chunk."""
        st = np.asarray(chunk.reference_state, np.float64)
        return st, to_absolute(st, np.asarray(chunk.actions, np.float64))

    def world_motion(st: np.ndarray, ab: np.ndarray, side: str, R: np.ndarray) -> np.ndarray:
        """(32, 3) cm: the planned wrist position minus the current one, in the world frame."""
        hs = HAND_SLICES[side]
        return 100 * (ab[:, hs.wrist_pos] - st[hs.wrist_pos]) @ R  # T_c_w is world-to-camera: d_w = R^T d_c

    def aperture(state: np.ndarray, side: str) -> float:
        """Thumb-to-index fingertip distance (cm) of one hand in a 48-D state: a closing hand shrinks it."""
        tips = state[HAND_SLICES[side].fingertips].reshape(5, 3)
        return 100 * float(np.linalg.norm(tips[0] - tips[1]))

    def infer(req):
        chunk = executed(req)
        count[0] += 1
        if req.delay and count[0] % args.every == 0:
            taps, saved = dict(seen), rt._plan  # the executed chunk's taps; the probe must not become the plan
            free = executed(dataclasses.replace(req, delay=0, prefix=np.zeros((0, req.prefix.shape[1]))))
            seen.clear()
            seen.update(taps)
            rt._plan = saved
            sim = ev.stack.sim
            hand = sim.privileged().get("hand")
            sides = [hand] if hand in ("left", "right") else ["left", "right"]
            R = np.asarray(sim.camera_calibration("head")[1])[:3, :3]
            target = sim.task.roles().get("target") if sim.task is not None else None
            (st, ab), (st_free, ab_free) = plan(chunk), plan(free)
            for side in sides:
                a, b = world_motion(st, ab, side, R), world_motion(st_free, ab_free, side, R)
                off = f" thumb-index {aperture(st, side):4.1f} -> {aperture(ab[11], side):4.1f} cm"
                if isinstance(target, str):  # where the palm is, from the target (world, cm)
                    o = 100 * (sim.world.palm(side) - sim.world.pos(target))
                    off += f" palm-target ({o[0]:+5.1f}, {o[1]:+5.1f}, {o[2]:+5.1f})"
                dz = lambda m: " ".join(f"{m[j, 2]:+5.1f}" for j in STEPS)  # noqa: E731
                xy = lambda m: f"({m[31, 0]:+5.1f}, {m[31, 1]:+5.1f})"  # noqa: E731
                print(f"step {req.step:4d} {side:5s} dz rtc [{dz(a)}] xy@32 {xy(a)} | free [{dz(b)}] xy@32 {xy(b)}{off}",
                      flush=True)
        return chunk

    if args.reach:
        install_reach_taps(rt.model, seen)

    def reach_line(sim, side: str) -> str:
        """Predicted against true act point, depth and reach length; lam at the printed chunk steps."""
        from services.evaluation.evaluate import true_point, true_point_camera

        if "uv" not in seen:
            return ""
        uv, z = seen["uv"][0], float(seen["depth"][0])
        p_c, tp = true_point_camera(sim), true_point(sim)
        line = f"    point ({uv[0]:.3f}, {uv[1]:.3f}) depth {100 * z:5.1f} cm"
        if p_c is not None:
            where = f"({tp[0]:.3f}, {tp[1]:.3f}) " if tp else ""
            line += f" | true {where}depth {100 * p_c[2]:5.1f} cm"
        i = 0 if side == "left" else 1
        r = seen["reach_m"][0, i]
        line += f" | reach {100 * np.linalg.norm(r):5.1f} cm"
        if "lam" in seen:
            lam = seen["lam"][0, :, i]
            line += " lam [" + " ".join(f"{lam[j]:+.2f}" for j in STEPS) + "]"
        return line

    def infer_reach(req):
        chunk = infer(req)
        if args.reach and req.delay and count[0] % args.every == 0:
            sim = ev.stack.sim
            hand = sim.privileged().get("hand")
            for side in ([hand] if hand in ("left", "right") else ["left", "right"]):
                print(reach_line(sim, side), flush=True)
        return chunk

    rt.infer = infer_reach
    tr = ev.trial(args.task, args.seed)
    print(f"{args.task} seed {args.seed}: {tr.reason}, closest reach {100 * tr.extra.get('closest_approach_m', float('nan')):.1f} cm")


def install_reach_taps(model, seen: dict) -> None:
    """Record, on every policy pass, the act point and depth the reach used (``reach_of``) and the
    expert's reach fraction averaged over the denoising steps (a forward hook on its head): lam = 1
    there means the chunk's step carries the whole reach vector. The taps see every inference; the
    probe keeps the executed chunk's and discards the unconditioned one's."""
    import torch

    from services.policy.model.reach import reach_metres

    ap = model.config.act_point
    if not (ap.enabled and ap.reach):
        raise SystemExit("--reach needs an act_point.reach checkpoint")
    original = model.reach_of

    def reach_of(uv, log_depth, batch, xyz=None, slope=None):
        feats = original(uv, log_depth, batch, xyz, slope)
        seen["uv"] = uv.detach().float().cpu().numpy()
        seen["depth"] = model.point_log_depth(uv, log_depth.detach(), slope).exp().cpu().numpy()
        seen["reach_m"] = reach_metres(feats, ap.reach_scale_m).detach().float().cpu().numpy()
        seen["lam_steps"] = []
        return feats

    model.reach_of = reach_of
    head = model.action_expert.reach_fraction
    if head is not None:
        def hook(_m, _inp, out: torch.Tensor) -> None:
            # (B, h, 2) per Euler step; the chunk moves by their mean (dt = 1 / steps each)
            seen.setdefault("lam_steps", []).append(out.detach().float().cpu().numpy())
            seen["lam"] = np.mean(seen["lam_steps"], axis=0)

        head.register_forward_hook(hook)


if __name__ == "__main__":
    main()
