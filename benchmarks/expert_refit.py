"""Refit only the action expert on a frozen backbone's cached prefix: can the expert fit its data?

Session 31 found the reach tasks fail on the action expert's precision (its chunks miss their own
training targets by 3-5 cm at step 12). Full training runs at ~20 samples/s here, almost all of it
in the backbone, so the expert has seen few updates. This script runs the backbone once per
demonstration frame (eval mode: no proprio masking, no colour jitter), keeps what the expert reads
(the KV of the layers it attends to, the act point and its reach, the normalised chunk), and then
trains the expert alone on that cache with the trainer's flow-matching loss (fresh noise, eta and
RTC delay per step), at a rate the backbone never allowed. It writes a checkpoint with the refitted
expert next to the unchanged backbone, ready for ``open_loop_reach.py`` and ``egosteer eval``.

    .venv/bin/python benchmarks/expert_refit.py --checkpoint CK --shards 'runs/s32/C_pick/*.tar' \\
        --tasks pick_up_object --steps 3000 --out runs/s32/refit
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch


def build_cache(model, tf, asm, episodes, stride: int, batch_size: int = 32, teacher: bool = False
                ) -> tuple[dict[str, torch.Tensor], list[int]]:
    """The expert's inputs for every ``stride``-th frame of the episodes, padded to one prompt length;
    the act point and its reach are the policy's own estimates, or with ``teacher`` the labels (the
    simulator's pixel and 3-D point) where a frame has them. Also returns the backbone layers cached."""
    layers = sorted(set(model.action_expert.layer_map))
    h = model.config.inputs.chunk_horizon
    rows: list[dict[str, torch.Tensor]] = []
    pending: list[tuple[dict, np.ndarray, np.ndarray]] = []

    def flush() -> None:
        if not pending:
            return
        batch = tf.collate([p[0] for p in pending])
        with torch.no_grad():
            kv = model.encode(batch)
            _, est, log_depth, keys = model._pointer_keys(kv, batch)
            xyz = None
            if teacher:
                if "point_valid" not in batch:
                    raise KeyError("--teacher needs act point labels: these demonstrations have none")
                valid = batch["point_valid"].bool()
                est = torch.where(valid[:, None], batch["point_uv"].float(), est)
                xyz = torch.where(valid[:, None], batch["point_xyz"].float(), float("nan"))
            reach = (model.reach_of(est, log_depth, batch, xyz, slope=model.depth_slopes(keys))
                     if log_depth is not None else None)
        pos_scale = model._pos_scale(batch)
        for j, (_, act, mask) in enumerate(pending):
            rows.append({
                "keys": torch.stack([kv.keys[l][j] for l in layers]).half(),
                "values": torch.stack([kv.values[l][j] for l in layers]).half(),
                "key_mask": kv.key_mask[j], "next_position": kv.next_position[j],
                "point": est[j], "reach": None if reach is None else reach[j],
                "pos_scale": None if pos_scale is None else pos_scale[j],
                "actions": torch.as_tensor(act, dtype=torch.float32), "action_mask": torch.as_tensor(mask),
            })
        pending.clear()

    n_ep = 0
    for _task, le in episodes:
        n_ep += 1
        for t in range(0, len(le), stride):
            s = asm.assemble(le, t, 0, 0)
            item = tf(s)  # eval mode; with the targets: normalised relative actions in the camera frame of t
            pending.append((item, np.asarray(item["actions"]), np.asarray(item["action_mask"])))
            if len(pending) == batch_size:
                flush()
    flush()
    L = max(r["keys"].shape[2] for r in rows)

    def pad(t: torch.Tensor, dim: int, value=0) -> torch.Tensor:
        n = L - t.shape[dim]
        if n == 0:
            return t
        shape = list(t.shape)
        shape[dim] = n
        return torch.cat([t, torch.full(shape, value, dtype=t.dtype)], dim=dim)

    out = {
        "keys": torch.stack([pad(r["keys"], 2) for r in rows]),
        "values": torch.stack([pad(r["values"], 2) for r in rows]),
        "key_mask": torch.stack([pad(r["key_mask"], 0, False) for r in rows]),
        "next_position": torch.stack([r["next_position"] for r in rows]),
        "point": torch.stack([r["point"] for r in rows]),
        "actions": torch.stack([r["actions"] for r in rows]),
        "action_mask": torch.stack([r["action_mask"] for r in rows]),
    }
    if rows[0]["reach"] is not None:
        out["reach"] = torch.stack([r["reach"] for r in rows])
    if rows[0]["pos_scale"] is not None:
        out["pos_scale"] = torch.stack([r["pos_scale"] for r in rows])
    assert out["actions"].shape[1] == h
    print(f"cache: {len(rows)} frames of {n_ep} episodes, prompt {L} tokens, "
          f"{sum(v.numel() * v.element_size() for v in out.values()) / 2**20:.0f} MiB")
    return out, layers


def expert_loss(model, cache: dict[str, torch.Tensor], layers: list[int], idx: torch.Tensor,
                gen: torch.Generator) -> torch.Tensor:
    """The trainer's L_CFM (``num_noise_samples`` draws, RTC prefix out of the loss) on cached rows."""
    from services.policy.model.backbone import BackboneOutput
    from services.policy.model.flow import cfm_loss, rtc_noisy_inputs, sample_delay, sample_eta

    fcfg = model.config.flow
    n = fcfg.num_noise_samples
    rep = lambda t: None if t is None else t[idx].repeat_interleave(n, dim=0)  # noqa: E731
    ks, vs = cache["keys"][idx].float(), cache["values"][idx].float()
    full_k = [None] * (max(layers) + 1)
    full_v = [None] * (max(layers) + 1)
    for i, l in enumerate(layers):
        full_k[l] = ks[:, i].repeat_interleave(n, dim=0)
        full_v[l] = vs[:, i].repeat_interleave(n, dim=0)
    kv = BackboneOutput(keys=full_k, values=full_v, key_mask=rep(cache["key_mask"]),
                        next_position=rep(cache["next_position"]))
    a_n = rep(cache["actions"])
    Bn = a_n.shape[0]
    d_n = sample_delay(Bn, fcfg.train_max_delay, generator=gen)
    noise = torch.randn(a_n.shape, generator=gen)
    eta = sample_eta((Bn,), fcfg, generator=gen)
    x, eta_tok, suffix = rtc_noisy_inputs(a_n, noise, eta, d_n)
    v = model.action_expert(x, eta_tok, kv, rep(cache["point"]), rep(cache.get("reach")), rep(cache.get("pos_scale")))
    return cfm_loss(v, a_n, noise, suffix, rep(cache["action_mask"]), model._cfm_dim_weights())


def main() -> None:
    from demo_episodes import demo_episodes, demo_parser, load_policy

    ap = demo_parser(__doc__)
    ap.add_argument("--stride", type=int, default=1, help="cache every stride-th frame")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--teacher", action="store_true",
                    help="condition on the labelled act point and 3-D reach (evaluate with --oracle-point --oracle-xyz)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    torch.manual_seed(0)
    model, tf, cfg, asm = load_policy(args.checkpoint)
    t0 = time.perf_counter()
    cache, layers = build_cache(model, tf, asm, demo_episodes(args.shards, args.tasks.split(","),
                                                              tuple(cfg.inputs.cameras)), args.stride,
                                teacher=args.teacher)
    print(f"cache built in {time.perf_counter() - t0:.0f} s")
    N = cache["actions"].shape[0]
    expert = model.action_expert
    expert.train()
    opt = torch.optim.AdamW(expert.parameters(), lr=args.lr, betas=(0.9, 0.95), weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / 100) * (0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * min(s, args.steps) / args.steps))))
    gen = torch.Generator().manual_seed(0)
    t0, run = time.perf_counter(), []
    for step in range(args.steps):
        idx = torch.randint(0, N, (args.batch_size,), generator=gen)
        loss = expert_loss(model, cache, layers, idx, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(expert.parameters(), 1.0)
        opt.step()
        sched.step()
        run.append(float(loss.detach()))
        if (step + 1) % 100 == 0:
            dt = time.perf_counter() - t0
            print(f"step {step + 1:5d}  loss {np.mean(run[-100:]):.4f}  {(step + 1) * args.batch_size / dt:.0f} samples/s"
                  f"  {dt / 60:.1f} min", flush=True)
    expert.eval()
    from services.policy.model.checkpoint import save_checkpoint

    out = save_checkpoint(Path(args.out), model, tf, include_world_model=False, overwrite=True,
                          metadata={"expert_refit": {"from": args.checkpoint, "shards": args.shards, "steps": args.steps,
                                                     "batch_size": args.batch_size, "lr": args.lr, "frames": N,
                                                     "teacher": args.teacher}})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
