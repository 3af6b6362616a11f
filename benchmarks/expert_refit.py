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

With ``--dagger-shards`` a DAgger round's intervention segments join the demonstrations (the
backbone stays frozen, so they cannot cost the pointer or the tasks the round never touched, as
whole-model refinements did); ``--cache FILE`` keeps the cache for the next refit of the same data.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch


def build_cache(model, tf, asm, episodes: Iterable[tuple[str, Any, int]], batch_size: int = 32, teacher: bool = False,
                tasks: list[str] | None = None) -> tuple[dict[str, torch.Tensor], list[int]]:
    """The expert's inputs for every ``stride``-th frame of each (task, episode, stride), padded to one prompt length;
    the act point and its reach are the policy's own estimates, or with ``teacher`` the labels (the
    simulator's pixel and 3-D point) where a frame has them; ``task`` is each row's index in ``tasks``
    (-1 when not listed). Also returns the backbone layers cached."""
    layers = sorted(set(model.action_expert.layer_map))
    parts: list[dict[str, torch.Tensor]] = []
    pending: list[dict] = []

    def flush() -> None:
        if not pending:
            return
        batch = tf.collate(pending)  # eval mode, with the targets (normalised relative actions)
        pending.clear()
        with torch.no_grad():
            kv = model.encode(batch)
            _, point, log_depth, keys = model._pointer_keys(kv, batch)
            xyz = None
            if teacher:
                if "point_valid" not in batch:
                    raise KeyError("--teacher needs act point labels: these demonstrations have none")
                valid = batch["point_valid"].bool()
                point = torch.where(valid[:, None], batch["point_uv"].float(), point)
                xyz = torch.where(valid[:, None], batch["point_xyz"].float(), float("nan"))
            reach = (model.reach_of(point, log_depth, batch, xyz, slope=model.depth_slopes(keys))
                     if log_depth is not None else None)
        part = {"keys": torch.stack([kv.keys[l] for l in layers], 1).half(),  # (B, layers, H_kv, L, d)
                "values": torch.stack([kv.values[l] for l in layers], 1).half(),
                "key_mask": kv.key_mask, "next_position": kv.next_position, "point": point,
                "reach": reach, "pos_scale": model._pos_scale(batch),
                "actions": batch["actions"].float(), "action_mask": batch["action_mask"],
                "instruction": model.instruction_features(batch).half()}
        parts.append({k: v for k, v in part.items() if v is not None})

    n_ep, row_task = 0, []
    for task, le, stride in episodes:
        n_ep += 1
        for t in range(0, len(le), stride):
            pending.append(tf(asm.assemble(le, t, 0, 0)))
            row_task.append(tasks.index(task) if tasks and task in tasks else -1)
            if len(pending) == batch_size:
                flush()
    flush()
    out = concat_caches(parts)
    out["task"] = torch.tensor(row_task, dtype=torch.int16)
    print(f"cache: {len(out['actions'])} frames of {n_ep} episodes, prompt {out['key_mask'].shape[1]} tokens, "
          f"{sum(v.numel() * v.element_size() for v in out.values()) / 2**20:.0f} MiB")
    return out, layers


def concat_caches(parts: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Rows of several caches (or cache batches) as one, every prompt right-padded to the longest;
    keys that not every part has are dropped."""
    L = max(p["key_mask"].shape[1] for p in parts)
    common = [k for k in parts[0] if all(k in p for p in parts)]

    def padded(p: dict[str, torch.Tensor], k: str) -> torch.Tensor:  # prompts are right-padded per batch
        v, dim = p[k], {"keys": 3, "values": 3, "key_mask": 1}.get(k)
        if dim is None or v.shape[dim] == L:
            return v
        return torch.nn.functional.pad(v, (0, 0) * (v.ndim - 1 - dim) + (0, L - v.shape[dim]))

    return {k: torch.cat([padded(p, k) for p in parts]) for k in common}


#: parameters a cache does not depend on (with ``--teacher``: the point and reach come from the labels)
REFIT_ONLY = ("action_expert.", "reach_prior.", "locator.")


def same_cached_inputs(checkpoint: str, cache_from: str) -> None:
    """Refuse ``--cache-from`` unless its weights equal ``checkpoint``'s everywhere a cache reads them
    (all but the expert, the reach prior and the locator)."""
    from safetensors.torch import load_file

    a = load_file(str(Path(checkpoint) / "model.safetensors"))
    b = load_file(str(Path(cache_from) / "model.safetensors"))
    shared = lambda w: {k for k in w if not k.startswith(REFIT_ONLY)}  # noqa: E731
    if shared(a) != shared(b):
        raise SystemExit(f"--cache-from {cache_from}: other backbone or pointer tensors than {checkpoint}")
    diff = [k for k in sorted(shared(a)) if not torch.equal(a[k], b[k])]
    if diff:
        raise SystemExit(f"--cache-from {cache_from}: {len(diff)} tensors differ from {checkpoint} "
                         f"(e.g. {diff[0]}): its cache is not this checkpoint's")


def stamp(f: str | Path) -> list:
    """(path, size, mtime) of a file: a file rewritten under the same name is not served an old cache."""
    st = Path(f).stat()
    return [str(Path(f).resolve()), st.st_size, st.st_mtime_ns]


def cache_key(args: Any) -> dict[str, Any]:
    """What a saved cache was built from: the weights (``--cache-from``'s where given) and every shard
    file stamped; the DAgger segments unless they have a ``--dagger-cache`` of their own."""
    from demo_episodes import shard_files

    dagger = args.dagger_shards if not getattr(args, "dagger_cache", None) else None  # cached on their own
    source = getattr(args, "cache_from", None) or args.checkpoint
    return {"checkpoint": stamp(Path(source) / "model.safetensors"),
            "shards": [stamp(f) for f in shard_files(args.shards)], "tasks": args.tasks, "stride": args.stride,
            "teacher": args.teacher, "dagger_shards": [stamp(f) for f in shard_files(dagger)],
            "dagger_stride": args.dagger_stride if dagger else None,
            **({"mask_proprio": True} if getattr(args, "mask_proprio", False) else {})}  # older caches keep their key


def dagger_cache_key(args: Any) -> dict[str, Any]:
    """What ``--dagger-cache`` was built from: this checkpoint, the segments, their stride, ``--teacher``."""
    from demo_episodes import shard_files

    return {"checkpoint": stamp(Path(args.checkpoint) / "model.safetensors"), "tasks": args.tasks,
            "dagger_shards": [stamp(f) for f in shard_files(args.dagger_shards)],
            "dagger_stride": args.dagger_stride, "teacher": args.teacher}


def load_or_build(path: str | None, key: dict[str, Any], build: Callable[[], tuple[dict, list[int]]]
                  ) -> tuple[dict[str, torch.Tensor], list[int]]:
    """The cache saved at ``path`` for the same ``key`` (memory-mapped), else ``build()``, saved there."""
    t0 = time.perf_counter()
    if path and Path(path).exists():
        saved = torch.load(path, weights_only=True, mmap=True)
        if saved["key"] != key:
            diff = sorted(k for k in key if saved["key"].get(k) != key[k])
            raise SystemExit(f"--cache {path} was built with other {', '.join(diff)} "
                             f"({ {k: saved['key'].get(k) for k in diff} }): give another path")
        print(f"cache: {len(saved['cache']['actions'])} frames loaded from {path} in {time.perf_counter() - t0:.0f} s")
        return saved["cache"], list(saved["layers"])
    cache, layers = build()
    print(f"cache built in {time.perf_counter() - t0:.0f} s")
    if path:
        torch.save({"key": key, "cache": cache, "layers": layers}, path)
        print(f"cache saved to {path}")
    return cache, layers


def noisy_reach(feats: torch.Tensor, scale_m: float, sigma_m: float, p: float, gen: torch.Generator) -> torch.Tensor:
    """(B, 14) reach features (:func:`~services.policy.model.reach.reach_features`) of a point ``sigma_m``
    off (isotropic Gaussian, per row and hand) on a share ``p`` of the rows; rows without a head camera
    (all zero) stay zero. Why: the reach is taught on the labelled point, served on an estimate 1-2 cm
    off, and 2 cm toward the camera halves the picks (session 43)."""
    from services.policy.model.reach import reach_metres, vector_features

    if sigma_m <= 0 or p <= 0:
        return feats
    r = reach_metres(feats.float(), scale_m)
    hit = (torch.rand(feats.shape[0], 1, 1, generator=gen) < p) & (feats.abs().sum(1) > 0)[:, None, None]
    r = r + hit * sigma_m * torch.randn(r.shape, generator=gen)
    return vector_features(r, scale_m).to(feats.dtype)


def expert_loss(model, cache: dict[str, torch.Tensor], layers: list[int], idx: torch.Tensor,
                gen: torch.Generator, reach_noise: tuple[float, float] = (0.0, 0.0)) -> torch.Tensor:
    """The trainer's L_CFM (:meth:`EgoSteerPolicy.expert_cfm_loss`) on cached rows, RTC delay drawn;
    ``reach_noise`` (sigma m, share of rows): the reach the expert and the prior read is :func:`noisy_reach`."""
    from services.policy.model.backbone import BackboneOutput
    from services.policy.model.flow import sample_delay

    keys, values = [None] * (max(layers) + 1), [None] * (max(layers) + 1)
    for i, l in enumerate(layers):
        keys[l], values[l] = cache["keys"][idx, i].float(), cache["values"][idx, i].float()
    kv = BackboneOutput(keys=keys, values=values, key_mask=cache["key_mask"][idx],
                        next_position=cache["next_position"][idx])
    get = lambda k: cache[k][idx] if k in cache else None  # noqa: E731
    delay = sample_delay(len(idx), model.config.flow.train_max_delay, generator=gen)
    reach = get("reach")
    if reach is not None:
        reach = noisy_reach(reach, model.config.act_point.reach_scale_m, *reach_noise, gen)
    prior = None
    if model.reach_prior is not None:
        with torch.no_grad():
            prior = model.prior_of(reach, cache["instruction"][idx].float())
    return model.expert_cfm_loss(kv, cache["actions"][idx], delay, get("point"), reach, get("pos_scale"),
                                 cache["action_mask"][idx], generator=gen, prior=prior)


def fit_prior(model, cache: dict[str, torch.Tensor], steps: int, batch_size: int, lr: float,
              weights: torch.Tensor | None, gen: torch.Generator, reach_noise: tuple[float, float] = (0.0, 0.0)) -> None:
    """Train the reach prior alone on the cached reach, instruction and chunk (masked L2), before the
    expert refits on its residual. Cheap: no backbone, no expert; every tenth block of 256 rows is held out."""
    from services.policy.model.reach_prior import prior_loss

    if "instruction" not in cache or "reach" not in cache:
        raise SystemExit("--reach-prior: this cache has no instruction features or no reach (an older "
                         "expert_refit.py, or a checkpoint without act_point.reach); give another --cache path")
    prior = model.reach_prior
    N = cache["actions"].shape[0]
    held = (torch.arange(N) // 256) % 10 == 0  # rows run episode by episode: blocks of ~4 episodes held out
    if bool(held.all()):  # under 257 rows: hold out every tenth row instead
        held = torch.arange(N) % 10 == 0
    tr, va = torch.nonzero(~held).flatten(), torch.nonzero(held).flatten()
    w = None if weights is None else weights[tr]
    opt = torch.optim.AdamW(prior.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=lr * 0.05)

    def loss_of(idx: torch.Tensor, noise: tuple[float, float] = (0.0, 0.0)) -> torch.Tensor:
        reach = noisy_reach(cache["reach"][idx], model.config.act_point.reach_scale_m, *noise, gen)
        return prior_loss(model.prior_of(reach, cache["instruction"][idx].float()),
                          cache["actions"][idx], cache["action_mask"][idx])

    t0, run = time.perf_counter(), []
    for step in range(steps):
        pick = (torch.randint(0, len(tr), (batch_size,), generator=gen) if w is None
                else torch.multinomial(w, batch_size, replacement=True, generator=gen))
        prior.train()
        loss = loss_of(tr[pick], reach_noise)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        run.append(float(loss.detach()))
        if (step + 1) % 500 == 0 or step + 1 == steps:
            prior.eval()
            with torch.no_grad():
                held_loss = float(np.mean([float(loss_of(va[i:i + 1024])) for i in range(0, len(va), 1024)]))
            print(f"prior step {step + 1:5d}  loss {np.mean(run[-500:]):.4f}  held-out {held_loss:.4f}"
                  f"  {time.perf_counter() - t0:.0f} s", flush=True)
    prior.eval()


def row_weights(cache: dict[str, torch.Tensor], tasks: list[str], spec: str) -> torch.Tensor | None:
    """(N,) sampling weight of every cached row from ``--task-weights`` ('task=w,...'), or None (uniform)."""
    if not spec:
        return None
    if "task" not in cache:
        raise SystemExit("--task-weights: this cache has no per-row task (built by an older expert_refit.py); rebuild it")
    w = torch.ones(len(tasks))
    for item in spec.split(","):
        name, _, value = item.partition("=")
        if name not in tasks:
            raise SystemExit(f"--task-weights: {name!r} is not one of --tasks {tasks}")
        try:
            w[tasks.index(name)] = float(value)
        except ValueError:
            raise SystemExit(f"--task-weights: {item!r} is not task=weight") from None
    if not bool(torch.isfinite(w).all()) or bool((w < 0).any()) or float(w.sum()) == 0:
        raise SystemExit(f"--task-weights {spec!r}: weights must be finite and >= 0, and not all 0")
    task = cache["task"].long()
    out = torch.where(task >= 0, w[task.clamp_min(0)], torch.ones(()))
    share = {t: float(out[task == i].sum() / out.sum()) for i, t in enumerate(tasks)}
    print("draws per task: " + ", ".join(f"{t} {100 * v:.0f} %" for t, v in share.items()))
    return out


def main() -> None:
    from demo_episodes import demo_episodes, demo_parser, load_policy, warmup_cosine

    ap = demo_parser(__doc__)
    ap.add_argument("--stride", type=int, default=1, help="cache every stride-th frame")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--teacher", action="store_true",
                    help="condition on the labelled act point and 3-D reach (evaluate with --oracle-point --oracle-xyz)")
    ap.add_argument("--dagger-shards", default=None,
                    help="also cache these shards (DAgger intervention segments: one episode per segment) at --dagger-stride")
    ap.add_argument("--dagger-stride", type=int, default=1,
                    help="cache every n-th frame of the --dagger-shards episodes (1: every frame, so the few corrections weigh more)")
    ap.add_argument("--cache", default=None,
                    help="a .pt file: reuse the cache saved there by a run with the same checkpoint, shards, tasks, "
                         "strides and --teacher (a mismatch is refused); else build it and save it there")
    ap.add_argument("--cache-from", default=None,
                    help="--cache was built from this checkpoint, whose backbone and pointer this one shares "
                         "(checked tensor by tensor; the expert, the reach prior and the locator may differ)")
    ap.add_argument("--dagger-cache", default=None,
                    help="a .pt file: cache the --dagger-shards on their own there (or reuse it), joined to --cache's rows")
    ap.add_argument("--dagger-weight", type=float, default=1.0,
                    help="with --dagger-cache: draw a segment row this many times as often as a demonstration row")
    ap.add_argument("--task-weights", default="",
                    help="draw rows of these tasks this many times as often, e.g. 'pick_up_object=3,ball_in_bucket=3'")
    ap.add_argument("--mask-proprio", action="store_true",
                    help="set backbone.proprio_mask_p = 1: the cache (and the written checkpoint, at inference) "
                         "has every proprio frame masked, so the expert cannot copy the state history")
    ap.add_argument("--reach-prior", action="store_true",
                    help="give the expert a reach prior (act_point.reach_prior: an MLP from the reach and the "
                         "instruction to the chunk), fit it first, then refit the expert on the residual")
    ap.add_argument("--prior-steps", type=int, default=3000, help="steps of the reach prior's own fit (batch 256)")
    ap.add_argument("--prior-lr", type=float, default=1e-3)
    ap.add_argument("--reach-noise", type=float, default=0.0,
                    help="train the expert and the reach prior on reach vectors this many metres off (Gaussian std, "
                         "per hand) on --reach-noise-p of the rows: robustness to the served point's error")
    ap.add_argument("--reach-noise-p", type=float, default=0.5)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    if args.reach_noise < 0 or not 0.0 <= args.reach_noise_p <= 1.0:
        raise SystemExit("--reach-noise must be >= 0 and --reach-noise-p in [0, 1]")
    reach_noise = (args.reach_noise, args.reach_noise_p)
    torch.manual_seed(0)
    model, tf, cfg, asm = load_policy(args.checkpoint)
    if args.mask_proprio:
        model.config.backbone.proprio_mask_p = 1.0
    fl = model.config.flow
    if fl.slow_prefix_p > 0 or fl.prefix_drift_p > 0:  # train-mode augmentations the cache cannot replay
        raise SystemExit(f"{args.checkpoint}: flow.slow_prefix_p={fl.slow_prefix_p} / prefix_drift_p={fl.prefix_drift_p}: "
                         "the refit trains with the model in eval mode and caches no action_hold; set them to 0")
    if (args.dagger_cache or args.dagger_weight != 1.0) and not args.dagger_shards:
        raise SystemExit("--dagger-cache and --dagger-weight need --dagger-shards")
    if args.dagger_weight != 1.0 and not args.dagger_cache:
        raise SystemExit("--dagger-weight needs --dagger-cache (it tells the segments' rows from the demonstrations')")
    if args.dagger_weight <= 0:
        raise SystemExit("--dagger-weight must be > 0")
    if args.cache_from:
        same_cached_inputs(args.checkpoint, args.cache_from)
    tasks, cams = args.tasks.split(","), tuple(cfg.inputs.cameras)
    episodes = ((task, le, args.stride) for task, le in demo_episodes(args.shards, tasks, cams))
    seg = None
    if args.dagger_shards:  # counted from the shard indexes first: an empty glob fails now, not after the build
        n_seg = sum(1 for _ in demo_episodes(args.dagger_shards, tasks, cams, index_only=True))
        if n_seg == 0:
            raise SystemExit(f"--dagger-shards {args.dagger_shards!r}: no episodes of {args.tasks} there")
        print(f"{n_seg} DAgger segments from {args.dagger_shards} at stride {args.dagger_stride}")
        seg = ((task, le, args.dagger_stride) for task, le in demo_episodes(args.dagger_shards, tasks, cams))
        if not args.dagger_cache:
            episodes = itertools.chain(episodes, seg)
    cache, layers = load_or_build(args.cache, cache_key(args),
                                  lambda: build_cache(model, tf, asm, episodes, teacher=args.teacher, tasks=tasks))
    is_segment = None
    if args.dagger_cache:
        segs, seg_layers = load_or_build(args.dagger_cache, dagger_cache_key(args),
                                         lambda: build_cache(model, tf, asm, seg, teacher=args.teacher, tasks=tasks))
        if seg_layers != layers:
            raise SystemExit(f"--dagger-cache {args.dagger_cache} holds layers {seg_layers}, --cache {layers}")
        n_demo = cache["actions"].shape[0]
        cache = concat_caches([cache, segs])
        is_segment = torch.arange(cache["actions"].shape[0]) >= n_demo
        print(f"{n_demo} demonstration rows + {int(is_segment.sum())} DAgger segment rows")
    N = cache["actions"].shape[0]
    weights = row_weights(cache, tasks, args.task_weights)
    if is_segment is not None and args.dagger_weight != 1.0:
        weights = (torch.ones(N) if weights is None else weights) * torch.where(is_segment, args.dagger_weight, 1.0)
        print(f"DAgger segments: {100 * float(weights[is_segment].sum() / weights.sum()):.1f} % of the draws")
    gen = torch.Generator().manual_seed(0)
    if args.reach_prior:
        model.enable_reach_prior()
        fit_prior(model, cache, args.prior_steps, 256, args.prior_lr, weights, gen, reach_noise)
    expert = model.action_expert
    expert.train()
    opt = torch.optim.AdamW(expert.parameters(), lr=args.lr, betas=(0.9, 0.95), weight_decay=1e-4)
    sched = warmup_cosine(opt, args.steps)
    t0, run = time.perf_counter(), []
    for step in range(args.steps):
        idx = (torch.randint(0, N, (args.batch_size,), generator=gen) if weights is None
               else torch.multinomial(weights, args.batch_size, replacement=True, generator=gen))
        loss = expert_loss(model, cache, layers, idx, gen, reach_noise)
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
                                                     "teacher": args.teacher, "stride": args.stride,
                                                     "reach_noise": {"sigma_m": args.reach_noise, "p": args.reach_noise_p},
                                                     "task_weights": args.task_weights,
                                                     "mask_proprio": args.mask_proprio,
                                                     "reach_prior": ({"steps": args.prior_steps, "lr": args.prior_lr}
                                                                     if args.reach_prior else None),
                                                     "dagger_shards": args.dagger_shards,
                                                     "dagger_weight": args.dagger_weight,
                                                     "cache_from": args.cache_from,
                                                     "dagger_stride": args.dagger_stride if args.dagger_shards else None}})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
