"""Behaviour cloning with perfect perception: a state-and-point MLP in the evaluator's closed loop.

    MUJOCO_GL=egl .venv/bin/python benchmarks/lowdim_ceiling.py --checkpoint CK \\
        --shards 'runs/s32/[CD]_pick_up_object/*.tar' --tasks pick_up_object --steps 4000 --trials 20

Why: with the simulator's exact 3-D act point the action expert still picks 2-3 of 8 (session 36),
so either the expert cannot turn (state, point) into a landing, or these demonstrations, this action
layout and this executor (relative 32-step chunks, delay 4, 12 kept) do not allow one. Here a plain
MLP maps what a perfect perception would give it (the normalised state history, the reach features
of the *labelled* act point, the instructed hand, the task) to the normalised chunk, trained by L2
on the same demonstrations, and then drives the evaluator's own stack: the checkpoint's transform
and :class:`~services.policy.runtime.PolicyRuntime` prepare every request, and only the model's
``sample_actions`` is replaced (the committed prefix is pasted, as ``--prefix-mode naive`` does).
What it reaches is the ceiling of cloning these demonstrations without vision; what the expert
reaches with ``--oracle-xyz`` against it says how much the expert itself loses.

Privileged at inference, on purpose: the true act point in the head camera (as ``--oracle-xyz``),
the instructed hand (which the instruction names) and the task's index. Nothing else of the simulator
is read. ``--point locator`` replaces the true point by the checkpoint's own locator's (its pixel and
depth on the head image, with its track): the same MLP driven by vision, the hand and task still given.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import numpy as np
import torch
from torch import nn

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

HANDS = ("left", "right")


def instructed_hand(text: str) -> int:
    """The index in :data:`HANDS` of the hand an instruction names (its one-hot feature)."""
    from demo_episodes import instructed_side

    return HANDS.index(instructed_side(text))


def hand_shape(proprio: torch.Tensor) -> torch.Tensor:
    """(B, 2 x 15) the current normalised fingertips of both hands, in each wrist's own frame: how open
    each hand is (the phase: reaching or holding), nothing of where the wrists are."""
    from shared.layout import HAND_SLICES

    now = proprio[:, -1].float()
    return torch.cat([now[:, HAND_SLICES[h].fingertips] for h in HANDS], dim=1)


def features(proprio: torch.Tensor, state_t: torch.Tensor, xyz: torch.Tensor, hand: torch.Tensor,
             task: torch.Tensor, n_tasks: int, scale_m: float, site: str, state: bool = True,
             shape: bool = False) -> torch.Tensor:
    """(B, F): normalised state history (B, k, 48; zeros without ``state``: what the action expert
    is given directly), reach features of camera-frame points ``xyz`` (B, 3; NaN rows give zero
    reach), one-hot hand and task; with ``shape`` also :func:`hand_shape`."""
    from services.policy.model.reach import reach_features

    ok = torch.isfinite(xyz).all(1, keepdim=True)
    reach = reach_features(torch.where(ok, xyz, torch.zeros_like(xyz)), state_t, scale_m, site)
    reach = torch.where(ok, reach, torch.zeros_like(reach))
    hist = proprio.flatten(1).float()
    parts = [hist if state else torch.zeros_like(hist), reach.float(), nn.functional.one_hot(hand, 2).float(),
             nn.functional.one_hot(task, n_tasks).float()]
    return torch.cat(parts + ([hand_shape(proprio)] if shape else []), dim=1)


class ChunkMLP(nn.Module):
    """(B, F) -> (B, h, 48) normalised relative actions."""

    def __init__(self, in_dim: int, horizon: int, action_dim: int, hidden: int, layers: int, dropout: float = 0.0) -> None:
        from services.policy.model.reach_prior import mlp_body

        super().__init__()
        self.body = mlp_body(in_dim, hidden, layers, dropout)
        self.out = nn.Linear(hidden, horizon * action_dim)
        self.shape = (horizon, action_dim)

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        return self.out(self.body(f)).view(-1, *self.shape)


def build_dataset(args: Any, tf: Any, asm: Any, cfg: Any, tasks: list[str]) -> dict[str, torch.Tensor]:
    """Every ``stride``-th frame of the demonstrations: the MLP's inputs and the normalised chunk."""
    from demo_episodes import demo_episodes

    rows: dict[str, list] = {k: [] for k in ("proprio", "state_t", "xyz", "hand", "task", "actions", "mask", "episode")}
    n_ep, t0 = 0, time.perf_counter()
    for task, le in demo_episodes(args.shards, tasks, tuple(cfg.inputs.cameras)):
        n_ep += 1
        hand = instructed_hand(le.ep.instructions[0])
        for t in range(0, len(le), args.stride):
            it = tf(asm.assemble(le, t, 0, 0))
            rows["proprio"].append(torch.as_tensor(it["proprio"]))
            rows["state_t"].append(torch.as_tensor(it["state_t"]))
            xyz = torch.as_tensor(it["point_xyz"]).float()
            rows["xyz"].append(xyz if bool(it["point_valid"]) else torch.full((3,), float("nan")))
            rows["hand"].append(hand)
            rows["task"].append(tasks.index(task))
            rows["actions"].append(torch.as_tensor(it["actions"]))
            rows["mask"].append(torch.as_tensor(it["action_mask"]))
            rows["episode"].append(n_ep)
        if n_ep % 20 == 0:
            print(f"  {n_ep} episodes, {len(rows['task'])} frames, {time.perf_counter() - t0:.0f} s", flush=True)
    out = {k: (torch.tensor(v) if k in ("hand", "task", "episode") else torch.stack(v)) for k, v in rows.items()}
    print(f"data: {len(out['task'])} frames of {n_ep} episodes in {time.perf_counter() - t0:.0f} s")
    return out


def chunk_loss(net: ChunkMLP, f: torch.Tensor, actions: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Masked mean squared error over the normalised chunk (the reach prior's own loss)."""
    from services.policy.model.reach_prior import prior_loss

    return prior_loss(net(f), actions, mask)


def train(net: ChunkMLP, data: dict[str, torch.Tensor], f_all: torch.Tensor, args: Any) -> list[float]:
    """Masked L2 on the normalised chunk, AdamW with a cosine schedule; every ``--val-every``-th
    episode is held out and its loss printed (a memorised demonstration set is no ceiling)."""
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps, eta_min=args.lr * 0.05)
    gen = torch.Generator().manual_seed(0)
    val = (data["episode"] % args.val_every == 0) if args.val_every else torch.zeros(len(f_all), dtype=torch.bool)
    tr_idx, va_idx = torch.nonzero(~val).flatten(), torch.nonzero(val).flatten()
    losses, t0 = [], time.perf_counter()
    for step in range(args.steps):
        idx = tr_idx[torch.randint(0, len(tr_idx), (args.batch_size,), generator=gen)]
        f = f_all[idx]
        if args.feature_noise > 0:
            f = f + args.feature_noise * torch.randn(f.shape, generator=gen)
        net.train()
        loss = chunk_loss(net, f, data["actions"][idx], data["mask"][idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if (step + 1) % 500 == 0:
            vl = float("nan")
            if len(va_idx):
                net.eval()
                with torch.no_grad():
                    vl = float(chunk_loss(net, f_all[va_idx], data["actions"][va_idx], data["mask"][va_idx]))
            print(f"step {step + 1:5d}  loss {np.mean(losses[-500:]):.4f}  held-out {vl:.4f}  "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)
    return losses


def located_xyz(model: Any, batch: dict[str, torch.Tensor], point_hint: torch.Tensor | None
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """((1, 3) camera-frame point, (1, 2) its normalised pixel) where the checkpoint's own locator puts
    the act point on this request's head image, at the locator's depth, following its track (the
    runtime's ``point_hint``): what the served expert's reach reads, from vision alone."""
    from services.policy.model.reach import backproject

    if model.locator is None:
        raise SystemExit("--point locator needs a checkpoint with a locator (act_point.locator; benchmarks/locator_fit.py)")
    instr = model.instruction_features(batch)
    hint = None if point_hint is None else point_hint.to(model.device, torch.float32).reshape(-1, 2)
    with torch.no_grad():
        uv, depth, _ = model.located_point(batch, None, instr, hint)
        xyz = backproject(uv, depth, batch["head_k"].to(model.device).float())
    return xyz.float().cpu(), uv.float().cpu()


def install(runtime: Any, net: ChunkMLP, ev_ref: dict[str, Any], tasks: list[str], scale_m: float, site: str,
            state: bool = True, shape: bool = False, point_source: str = "true") -> None:
    """Replace the runtime model's ``sample_actions`` with the MLP on the act point: the simulator's
    true one (``point_source`` "true") or the checkpoint's locator's (``"locator"``)."""
    from services.evaluation.evaluate import true_point_camera
    from services.policy.model.policy import SampleOutput

    model = runtime.model

    def sample_actions(batch, *, prefix=None, delay=0, point=None, point_hint=None, **_: Any) -> SampleOutput:
        t0 = time.perf_counter()
        sim = ev_ref["ev"].stack.sim
        uv = None
        if point_source == "locator":
            xyz, uv = located_xyz(model, batch, point_hint)
        else:
            p = true_point_camera(sim)
            xyz = torch.full((1, 3), float("nan")) if p is None else torch.tensor(p, dtype=torch.float32)[None]
        hand = torch.tensor([instructed_hand(sim.instruction)])
        task = torch.tensor([tasks.index(sim.task.name)])
        f = features(batch["proprio"], batch["state_t"].float(), xyz, hand, task, len(tasks), scale_m, site, state, shape)
        with torch.no_grad():
            a = net(f)
        if prefix is not None and delay:
            a[:, :delay] = prefix.to(a).reshape(1, -1, a.shape[-1])[:, :delay]
        dt = time.perf_counter() - t0
        return SampleOutput(actions=a, delay=delay, timing_s={"backbone": 0.0, "denoise": dt}, point=uv)

    runtime.model.sample_actions = sample_actions


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="its transform, norm stats and layout prepare every sample")
    ap.add_argument("--shards", required=True)
    ap.add_argument("--tasks", required=True)
    ap.add_argument("--stride", type=int, default=2)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--hidden", type=int, default=512)
    ap.add_argument("--layers", type=int, default=3)
    ap.add_argument("--no-state", action="store_true",
                    help="zero the state history: the MLP sees only the reach, the hand and the task (what the expert gets directly)")
    ap.add_argument("--hand-shape", action="store_true",
                    help="also give the current fingertips in each wrist's frame (how open each hand is: the phase, not the pose)")
    ap.add_argument("--dropout", type=float, default=0.0)
    ap.add_argument("--weight-decay", type=float, default=1e-4)
    ap.add_argument("--feature-noise", type=float, default=0.0, help="Gaussian noise added to every input feature in training")
    ap.add_argument("--val-every", type=int, default=10, help="hold out every n-th episode (0: none)")
    ap.add_argument("--eval-tasks", default="", help="evaluate only these of --tasks (default: all; the MLP's task index stays --tasks')")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed0", type=int, default=10000)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--save", default="", help="save the trained MLP (and its inputs' layout) here")
    ap.add_argument("--load", default="", help="skip training: load an MLP saved with --save")
    ap.add_argument("--point", choices=("true", "locator"), default="true",
                    help="the act point the MLP reads in closed loop: the simulator's (privileged) or the checkpoint's locator's")
    ap.add_argument("--trace", action="store_true", help="print where the palm is and what each chunk plans (handoff_probe's line)")
    ap.add_argument("--out", default="", help="write the per-trial results (JSON)")
    args = ap.parse_args()
    torch.manual_seed(0)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    from demo_episodes import load_policy

    from services.evaluation.evaluate import EvalConfig, Evaluator
    from services.evaluation.report import summarize
    from services.policy.runtime import PolicyRuntime

    tasks = args.tasks.split(",")
    model, tf, cfg, asm = load_policy(args.checkpoint)
    ap_cfg, h = cfg.act_point, cfg.inputs.chunk_horizon
    if args.point == "locator" and not ap_cfg.locator:  # before training, not as every trial's crash
        raise SystemExit(f"--point locator needs a checkpoint with a locator; {args.checkpoint} has none "
                         "(act_point.locator; benchmarks/locator_fit.py fits one)")
    shape_dim = hand_shape(torch.zeros(1, 1, 48)).shape[1] if args.hand_shape else 0
    in_dim = cfg.inputs.history_frames * 48 + 14 + 2 + len(tasks) + shape_dim
    net = ChunkMLP(in_dim, h, 48, args.hidden, args.layers, args.dropout)
    if args.load:
        saved = torch.load(args.load, weights_only=True)
        want = (tasks, not args.no_state, args.hand_shape)
        got = (saved["tasks"], saved.get("state", True), saved.get("shape", False))
        if got != want:
            raise SystemExit(f"--load {args.load} was trained on (tasks, state history, hand shape) {got}, not {want}")
        net.load_state_dict(saved["weights"])
    else:
        data = build_dataset(args, tf, asm, cfg, tasks)
        f_all = features(data["proprio"], data["state_t"].float(), data["xyz"], data["hand"], data["task"],
                         len(tasks), ap_cfg.reach_scale_m, ap_cfg.reach_site, not args.no_state, args.hand_shape)
        t0 = time.perf_counter()
        losses = train(net, data, f_all, args)
        print(f"trained {args.steps} steps in {(time.perf_counter() - t0) / 60:.1f} min, loss {np.mean(losses[-200:]):.4f}")
        if args.save:
            torch.save({"tasks": tasks, "state": not args.no_state, "shape": args.hand_shape, "weights": net.state_dict()}, args.save)
    net.eval()
    del model
    runtime = PolicyRuntime(args.checkpoint, device="cpu", max_frame_age_s=1.0, prefix_mode="rtc", noise_scale=0.0)
    ev_ref: dict[str, Any] = {}
    install(runtime, net, ev_ref, tasks, ap_cfg.reach_scale_m, ap_cfg.reach_site, not args.no_state, args.hand_shape,
            args.point)
    eval_tasks = args.eval_tasks.split(",") if args.eval_tasks else tasks
    if set(eval_tasks) - set(tasks):
        raise SystemExit(f"--eval-tasks {sorted(set(eval_tasks) - set(tasks))} not in --tasks")
    ev = Evaluator(args.checkpoint, EvalConfig(tasks=eval_tasks, trials=args.trials, seed0=args.seed0,
                                               image_size=(args.width, args.height)), runtime=runtime)
    ev_ref["ev"] = ev
    if args.trace:
        from handoff_probe import trace_line

        infer = runtime.infer

        def traced(req):
            chunk = infer(req)
            print("   ", trace_line(ev.stack.sim, chunk), flush=True)
            return chunk

        runtime.infer = traced
    t0 = time.perf_counter()

    def progress(tr: Any) -> None:
        c = tr.extra.get("closest_approach_m")
        print(f"{tr.task} seed {tr.seed}: {'success' if tr.success else tr.reason} progress {100 * tr.progress:.0f} %"
              f"{'' if c is None else f' closest {100 * c:.1f} cm'}  {time.perf_counter() - t0:.0f} s", flush=True)

    trials, _ = ev.run(progress)
    summary = summarize(trials)
    for task in eval_tasks:
        ok = [t.success for t in trials if t.task == task]
        print(f"{task}: {sum(ok)}/{len(ok)}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"args": vars(args), "summary": summary, "trials": [t.__dict__ for t in trials]}, f, indent=1, default=str)


if __name__ == "__main__":
    main()
