"""Fit a point locator (``act_point.locator``) onto a checkpoint, and score it against the pointer it replaces.

The locator (:mod:`services.policy.model.locator`) is a small convolutional network on the head
camera's current frame, conditioned on the instruction's bag of token embeddings; it gives the point
and its depth that the action expert's reach features and the reach prior are built from. Nothing it
replaces is changed: the backbone, the pointer, the expert and the prior keep their weights, so the
written checkpoint differs from the given one only by the locator (and the config flag that builds it).

Training samples: fresh scenes (a simulator reset and render per seed and task, ~60 ms, labelled with
``Simulator.act_point``; one of the task's instructions drawn per scene) and every ``--stride``-th frame
of the demonstrations (the hand in view, reaching), all through the policy's own transform, so the
locator sees exactly what it will be served. Held out: the first frames of ``egosteer eval``'s trial
seeds, and the frames of ``--heldout-shards``. Reported per held-out group, the locator against the
backbone's pointer: mean image error (px), share within 4 and 8 px, median 3-D error of the point at
its own depth (what the reach is built from).

    MUJOCO_GL=egl OMP_NUM_THREADS=2 .venv/bin/python benchmarks/locator_fit.py --checkpoint CK \\
        --shards 'runs/s32/[CD]_*/*.tar' --scenes 800 --heldout-shards 'HO/*.tar,HOB/*.tar' --out CK_LOC
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

#: what a cached sample keeps: the locator's input and its labels
KEYS = ("head_image", "head_depth", "instruction", "point_uv", "point_valid", "point_xyz", "head_k")


class LocatorData:
    """The transformed head frames, instruction features and labels of every sample (uint8 frames:
    36 KiB a sample at 128x96), and for held-out samples the backbone pointer's 3-D point."""

    def __init__(self, model: Any, tf: Any) -> None:
        self.model, self.tf = model, tf
        self.parts: list[dict[str, torch.Tensor]] = []
        self.tags: list[str] = []

    def add(self, samples: list[dict[str, Any]], tags: list[str], score_pointer: bool) -> None:
        batch = self.tf.collate([self.tf(s) for s in samples])
        with torch.no_grad():
            part = {k: batch[k] for k in KEYS if k in batch}
            if "head_depth" in part:  # float16: 24 KiB a sample at 128x96, mm-level at table distances
                part["head_depth"] = part["head_depth"].half()
            part["instruction"] = self.model.instruction_features(batch).half()
            n = len(samples)
            part["pointer_uv"], part["pointer_xyz"] = torch.full((n, 2), float("nan")), torch.full((n, 3), float("nan"))
            if score_pointer:
                from pointer_refit import pointer_3d

                est, xyz, _ = pointer_3d(self.model, self.model.encode(batch), batch)
                part["pointer_uv"], part["pointer_xyz"] = est.float(), xyz.float()
        self.parts.append(part)
        self.tags += tags

    def finish(self) -> dict[str, torch.Tensor]:
        return {k: torch.cat([p[k] for p in self.parts]) for k in self.parts[0]}


def augment(img: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Per-sample brightness (x0.85-1.15) and contrast (x0.85-1.15) on uint8 frames -> float frames in [0, 1].
    Hue is left alone: the instruction names objects by their colour."""
    x = img.float() / 255.0
    b = x.shape[0]
    gain = 0.85 + 0.3 * torch.rand(b, 1, 1, 1, generator=gen)
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    contrast = 0.85 + 0.3 * torch.rand(b, 1, 1, 1, generator=gen)
    return ((x - mean) * contrast + mean * gain).clamp(0.0, 1.0)


def locate(model: Any, data: dict[str, torch.Tensor], idx: torch.Tensor, gen: torch.Generator | None = None
           ) -> tuple[Any, torch.Tensor]:
    """(locator output, (B, 3, H, W) float input) of rows ``idx``; augmented when ``gen`` is given."""
    img = data["head_image"][idx]
    x = augment(img, gen) if gen is not None else img.float() / 255.0
    depth = data["head_depth"][idx].float() if model.locator.depth_input else None
    return model.locator(x, data["instruction"][idx].float(), depth), x


def score(model: Any, data: dict[str, torch.Tensor], rows: np.ndarray, w: int, h: int) -> dict[str, np.ndarray]:
    """Per labelled row: the locator's and the pointer's image error (px) and 3-D error (cm)."""
    from services.policy.model.reach import backproject

    loc = model.locator
    out: dict[str, list[np.ndarray]] = {"loc_px": [], "loc_cm": [], "ptr_px": [], "ptr_cm": []}
    scale = torch.tensor([w, h], dtype=torch.float32)
    with torch.no_grad():
        for s in range(0, len(rows), 256):
            idx = torch.as_tensor(rows[s:s + 256])
            ok = data["point_valid"][idx].bool()
            o, _ = locate(model, data, idx)
            uv = loc.point(o)
            xyz = backproject(uv, loc.log_depth_at(o, uv).exp(), data["head_k"][idx].float())
            truth_uv, truth = data["point_uv"][idx].float(), data["point_xyz"][idx].float()
            out["loc_px"].append(((uv - truth_uv) * scale).norm(dim=1)[ok].numpy())
            out["loc_cm"].append(100 * (xyz - truth).norm(dim=1)[ok].numpy())
            out["ptr_px"].append(((data["pointer_uv"][idx] - truth_uv) * scale).norm(dim=1)[ok].numpy())
            out["ptr_cm"].append(100 * (data["pointer_xyz"][idx] - truth).norm(dim=1)[ok].numpy())
    return {k: np.concatenate(v) for k, v in out.items()}


def report(model: Any, data: dict[str, torch.Tensor], tags: np.ndarray, w: int, h: int) -> dict[str, dict[str, float]]:
    """Print and return, per held-out group (and 1024 training rows), the locator against the pointer."""
    rows: dict[str, dict[str, float]] = {}
    train = np.flatnonzero(np.char.startswith(tags, "train/"))
    groups = [g for g in sorted(set(tags)) if not g.startswith("train/")] + (["train"] if len(train) else [])
    for group in groups:
        r = train[np.random.default_rng(1).permutation(len(train))[:1024]] if group == "train" else np.flatnonzero(tags == group)
        e = score(model, data, r, w, h)
        if not len(e["loc_px"]):
            continue
        row = {"n": int(len(e["loc_px"])), "locator_px": float(e["loc_px"].mean()),
               "locator_within4": float((e["loc_px"] <= 4).mean()), "locator_within8": float((e["loc_px"] <= 8).mean()),
               "locator_3d_cm": float(np.median(e["loc_cm"]))}
        scored = bool(np.isfinite(e["ptr_px"]).all())  # the pointer is run on held-out rows only
        row.update({"pointer_px": float(e["ptr_px"].mean()) if scored else float("nan"),
                    "pointer_within8": float((e["ptr_px"] <= 8).mean()) if scored else float("nan"),
                    "pointer_3d_cm": float(np.median(e["ptr_cm"])) if scored else float("nan")})
        rows[group] = row
        print(f"  {group:<36} n={row['n']:5d}  locator {row['locator_px']:5.1f} px (within 4 px "
              f"{100 * row['locator_within4']:3.0f} %, 8 px {100 * row['locator_within8']:3.0f} %), 3-D {row['locator_3d_cm']:5.1f} cm"
              f"   pointer {row['pointer_px']:5.1f} px (8 px {100 * row['pointer_within8']:3.0f} %), 3-D {row['pointer_3d_cm']:5.1f} cm",
              flush=True)
    return rows


def train_locator(model: Any, data: dict[str, torch.Tensor], train: np.ndarray, steps: int, batch_size: int,
                  lr: float, depth_weight: float) -> None:
    """AdamW on the locator alone (cosine to a tenth, 100 warm-up steps), labelled rows only."""
    from demo_episodes import warmup_cosine

    loc = model.locator
    train = train[data["point_valid"][torch.as_tensor(train)].bool().numpy()]
    opt = torch.optim.AdamW(loc.parameters(), lr=lr, weight_decay=1e-4)
    sched = warmup_cosine(opt, steps)
    gen = torch.Generator().manual_seed(0)
    loc.train()
    t0, run = time.perf_counter(), []
    for step in range(steps):
        idx = torch.as_tensor(train[torch.randint(0, len(train), (batch_size,), generator=gen).numpy()])
        o, _ = locate(model, data, idx, gen)
        loss, m = loc.loss(o, data["point_uv"][idx].float(), data["point_xyz"][idx, 2].float(), depth_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(loc.parameters(), 1.0)
        opt.step()
        sched.step()
        run.append((float(loss.detach()), m["locator/err_px"], m["locator/acc"], m["loss/locator_depth"]))
        if (step + 1) % 100 == 0:
            r = np.mean(run[-100:], axis=0)
            dt = time.perf_counter() - t0
            print(f"step {step + 1:5d}  loss {r[0]:.3f}  error {r[1]:.2f} px  cell acc {r[2]:.3f}  "
                  f"depth L1 {r[3]:.4f}  {(step + 1) * batch_size / dt:.0f} samples/s  {dt / 60:.1f} min", flush=True)
    loc.eval()


def main() -> None:
    from demo_episodes import demo_episodes, demo_parser, load_policy
    from pointer_refit import scene_samples

    ap = demo_parser(__doc__)
    ap.set_defaults(tasks="pick_up_object,ball_in_bucket,press_button,open_drawer,close_laptop,lift_box", shards="")
    ap.add_argument("--stride", type=int, default=6, help="every stride-th demonstration frame")
    ap.add_argument("--scenes", type=int, default=800, help="fresh scenes per task (seeds from --scene-seed0)")
    ap.add_argument("--scene-seed0", type=int, default=30000)
    ap.add_argument("--heldout-seed0", type=int, default=10000, help="first held-out scene seed (egosteer eval's)")
    ap.add_argument("--heldout", type=int, default=20, help="held-out scenes per task")
    ap.add_argument("--heldout-shards", default="", help="held-out demonstrations (every --stride-th frame)")
    ap.add_argument("--steps", type=int, default=2500)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--cache", default="", help="save the samples here, or load them if the file exists")
    ap.add_argument("--extend", action="store_true",
                    help="with an existing --cache: add the fresh scenes of --tasks, --scenes and --scene-seed0 to it, "
                         "and every --stride-th frame of --shards (training samples only; the cache file is left as it was)")
    ap.add_argument("--depth", action="store_true",
                    help="a fresh locator that also reads the head camera's depth image (act_point.locator_depth), "
                         "in place of the checkpoint's own; its cache holds the depth too")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    torch.manual_seed(0)
    model, tf, cfg, asm = load_policy(args.checkpoint)
    if not cfg.act_point.reach:
        raise SystemExit(f"{args.checkpoint} has no act_point.reach: the locator gives the reach its point")
    had = model.locator is not None and not args.depth
    model.enable_locator(depth=args.depth, fresh=args.depth)
    tf.config.act_point.locator = True  # the transform now writes head_image (the same config when loaded)
    tf.config.act_point.locator_depth = args.depth  # and head_depth
    tasks, cams = args.tasks.split(","), tuple(cfg.inputs.cameras)
    w, h = cfg.inputs.image_width, cfg.inputs.image_height
    t0 = time.perf_counter()
    store = LocatorData(model, tf)
    if args.cache and Path(args.cache).exists():
        saved = torch.load(args.cache)
        data, tags = saved["data"], np.asarray(saved["tags"])
        print(f"loaded {len(tags)} samples from {args.cache}")
        if args.depth and "head_depth" not in data:
            raise SystemExit(f"{args.cache} holds no depth images (built without --depth): give --depth a new --cache")
    if args.extend and not (args.cache and Path(args.cache).exists()):
        raise SystemExit("--extend adds to an existing --cache")
    if args.extend or not (args.cache and Path(args.cache).exists()):

        def fill(source: Iterable[tuple[str, dict]], name: str, score_pointer: bool) -> None:
            buf: list[tuple[str, dict]] = []
            n0 = len(store.tags)
            for item in source:
                buf.append(item)
                if len(buf) == 32:
                    store.add([s for _, s in buf], [t for t, _ in buf], score_pointer)
                    buf = []
                    if (len(store.tags) - n0) % 2048 == 0:
                        print(f"  {name}: {len(store.tags) - n0} samples, {time.perf_counter() - t0:.0f} s", flush=True)
            if buf:
                store.add([s for _, s in buf], [t for t, _ in buf], score_pointer)
            print(f"{name}: {len(store.tags) - n0} samples ({time.perf_counter() - t0:.0f} s)", flush=True)

        def demo_frames(pattern: str, split: str) -> Iterator[tuple[str, dict]]:
            for task, le in demo_episodes(pattern, tasks, cams):
                for t in range(0, len(le), args.stride):
                    yield f"{split}/demo/{task}", asm.assemble(le, t, 0, 0)

        scenes = range(args.scene_seed0, args.scene_seed0 + args.scenes)
        held = range(args.heldout_seed0, args.heldout_seed0 + args.heldout)
        if set(scenes) & set(held):
            raise SystemExit("--scene-seed0 overlaps the held-out seeds")
        if not args.extend:
            fill(((f"heldout/scene/{t}", s) for t, _, s in scene_samples(cfg, tasks, held, 1)), "held-out scenes", True)
            if args.heldout_shards:
                fill(demo_frames(args.heldout_shards, "heldout"), "held-out demonstration frames", True)
            if args.shards:
                fill(demo_frames(args.shards, "train"), "training demonstration frames", False)
        elif args.shards:  # e.g. a DAgger round's segments: the frames the policy's own attempts reach
            fill(demo_frames(args.shards, "train"), "more training demonstration frames", False)
        if len(scenes):
            fill(((f"train/scene/{t}", s) for t, _, s in scene_samples(cfg, tasks, scenes, 0)), "training scenes", False)
        if args.extend:
            more = store.finish()
            data, tags = {k: torch.cat([data[k], more[k]]) for k in data}, np.concatenate([tags, np.asarray(store.tags)])
        else:
            data, tags = store.finish(), np.asarray(store.tags)
            if args.cache:
                torch.save({"data": data, "tags": [str(t) for t in tags]}, args.cache)
    train = np.flatnonzero(np.char.startswith(tags, "train/"))
    size = sum(v.numel() * v.element_size() for v in data.values())
    print(f"samples: {len(tags)} ({len(train)} for training), {size / 2**20:.0f} MiB, {time.perf_counter() - t0:.0f} s")
    if args.depth:  # a sample without a depth image (a shard recorded without it) is read as nothing sensed
        sensed = (data["head_depth"].flatten(1) > 0).any(1).numpy()
        print(f"depth sensed in {100 * sensed[train].mean():.1f} % of training samples, "
              f"{100 * sensed.mean():.1f} % of all")
    if args.steps > 0 and not len(train):
        raise SystemExit("nothing to train on: give --scenes or --shards")
    n_par = sum(p.numel() for p in model.locator.parameters())
    print(f"locator: {n_par:,} parameters on a {model.locator.grid[1]}x{model.locator.grid[0]} grid"
          f"{' (continuing the checkpoint’s own)' if had else ''}")
    t1 = time.perf_counter()
    train_locator(model, data, train, args.steps, args.batch_size, args.lr, cfg.act_point.depth_loss_weight)
    minutes = (time.perf_counter() - t1) / 60
    print(f"held-out: the locator against the backbone's pointer ({minutes:.1f} min of training)")
    rows = report(model, data, tags, w, h)
    from services.policy.model.checkpoint import save_checkpoint

    out = save_checkpoint(Path(args.out), model, tf, include_world_model=False, overwrite=True,
                          metadata={"locator_fit": {"from": args.checkpoint, "shards": args.shards, "stride": args.stride,
                                                    "scenes_per_task": args.scenes, "scene_seed0": args.scene_seed0,
                                                    "depth": args.depth,
                                                    "steps": args.steps, "batch_size": args.batch_size, "lr": args.lr,
                                                    "samples": int(len(train)), "train_minutes": minutes, "heldout": rows}})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
