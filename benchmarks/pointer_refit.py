"""Refit the act pointer on many fresh scenes, above a frozen prefix: does it then carry to new scenes?

Sessions 32-34 found the pointer precise on its training scenes (cell accuracy 95 %, 4 px) and 15-18 px
off on held-out ones for the small objects: 574 demonstrations are 574 table layouts. A scene costs the
simulator ~60 ms to build and render (a reset, no physics), so thousands of layouts are cheap, each
labelled with the simulator's own act point at its first frame. The action expert reads only backbone
layers ``action_expert.layer_map`` (0 and 2 in ``egosteer-tiny``); the pointer reads the last layer's
normed output. So the layers above the expert's last one, the final norm and the pointer, offset and
depth heads can be retrained without touching anything the expert sees: a checkpoint whose expert
was refitted on labelled points (``expert_refit.py --teacher``) stays valid.

The backbone runs once per sample (eval mode) up to the first free layer; its input there is cached,
and the free layers are trained on the cache with the trainer's own act-point loss (cell
cross-entropy, sub-cell offset, log depth; :meth:`EgoSteerPolicy._training_point`). Reported before
and after: the pointer's error (px) on the first frames of held-out seeds (``egosteer eval``'s trial
seeds) per task, and on held-out demonstrations when given; in 3-D, the pointer's point at its own
depth (what the expert's reach is built from) and the labelled pixel at the predicted depth (the
depth head's own share of that error).

``--whole`` trains the whole backbone instead, vision tower included, on the cached transformed
inputs (forward and backward through everything at each step, ~30 samples/s here against ~200 for
the top layer): the layers the expert reads change with it, so such a checkpoint needs its expert
refitted (``expert_refit.py --teacher``) before it is evaluated.

    MUJOCO_GL=egl .venv/bin/python benchmarks/pointer_refit.py --checkpoint CK --scenes 1000 \\
        --shards 'runs/s32/[CD]_*/*.tar' --tasks pick_up_object,... --steps 3000 --out runs/s35/ptr
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

#: What the act-point loss and the pointer read from a batch, kept per cached sample.
BATCH_KEYS = ("input_ids", "camera_present", "point_uv", "point_valid", "point_xyz", "head_k", "state_t")


def scene_samples(cfg: Any, tasks: list[str], seeds: Iterable[int], seed_rng: int = 0
                  ) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """(task, seed, training sample) of each task's scene at reset, in the layout of
    :meth:`SampleAssembler.assemble`: the robot still, so every history frame is the first; one of the
    task's instructions drawn per scene; the act point the simulator's (NaN when it has none)."""
    from services.simulator.core import Simulator

    i = cfg.inputs
    k, h = i.history_frames, i.chunk_horizon
    sim = Simulator(image_size=(i.image_width, i.image_height), cameras=tuple(i.cameras),
                    depth=bool(cfg.act_point.locator and cfg.act_point.locator_depth))
    rng = np.random.default_rng(seed_rng)
    for seed in seeds:
        for task in tasks:
            sim.reset(task, seed)
            instr = sim.task.instructions().all()
            yield task, seed, scene_sample(sim, sim.render(), k, h, instr[int(rng.integers(len(instr)))])


def scene_sample(sim: Any, frames: dict[str, Any], k: int, h: int, instruction: str) -> dict[str, Any]:
    """The training sample of the simulator's scene as it stands (robot still: every one of the ``k``
    history frames is ``frames``), in the layout of :meth:`SampleAssembler.assemble`, labelled with
    the simulator's act point (NaN when it has none)."""
    state, p = sim.hand_state(), sim.act_point()
    return {
        "images": {c: np.stack([f.rgb] * k) for c, f in frames.items()},
        "intrinsics": {c: f.K for c, f in frames.items()},
        "state_history": np.stack([state] * k), "T_cam_ref": frames["head"].T_c_w,
        "instruction": instruction,
        # placeholders: the transform needs a chunk, the pointer's loss never reads it
        "actions": np.repeat(state[None], h, 0), "action_mask": np.ones(h, bool), "delay": np.int64(0),
        "act_point": np.full(3, np.nan) if p is None else np.asarray(p, np.float64),
        **({"depth": {"head": frames["head"].depth}} if getattr(frames.get("head"), "depth", None) is not None else {}),
    }


def pointer_3d(model: Any, kv: Any, batch: dict[str, torch.Tensor]
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """((B, 2) the pointer's point, (B, 3) it back-projected at the depth the head predicts there, (B, 3) the
    labelled pixel back-projected at the depth the head predicts there; camera frame, m): the first 3-D
    point is what the expert's reach features are built from, the second isolates the depth's error."""
    from services.policy.model.reach import backproject

    _, est, log_depth, keys = model._pointer_keys(kv, batch)
    if log_depth is None:
        nan = torch.full((est.shape[0], 3), float("nan"))
        return est, nan, nan
    slopes, head_k = model.depth_slopes(keys), batch["head_k"].float()
    xyz = backproject(est, model.point_log_depth(est, log_depth, slopes).exp(), head_k)
    uv = batch["point_uv"].float()
    at_label = backproject(uv, model.point_log_depth(uv, log_depth, slopes).exp(), head_k)
    return est, xyz, at_label


class PrefixCache:
    """The input of the first free backbone layer for every sample, and what the pointer loss reads."""

    def __init__(self, model: Any, first_free: int) -> None:
        self.model, self.first_free = model, first_free
        self.parts: list[dict[str, torch.Tensor]] = []
        self.tags: list[str] = []
        self._grab: dict[str, Any] = {}
        lm = model.backbone.qwen.language_model
        lm.register_forward_pre_hook(self._positions_hook, with_kwargs=True)
        lm.layers[first_free].register_forward_pre_hook(self._hidden_hook, with_kwargs=True)

    def _positions_hook(self, module: Any, args: tuple, kwargs: dict) -> None:
        # the backbone's own MRoPE positions; (t, h, w): a leading text row, where there is one, only shapes the mask
        self._grab["positions"] = kwargs["position_ids"][-3:].detach()

    def _hidden_hook(self, module: Any, args: tuple, kwargs: dict) -> None:
        self._grab["hidden"] = (args[0] if args else kwargs["hidden_states"]).detach()

    def add(self, tf: Any, samples: list[dict[str, Any]], tags: list[str], check: bool = False,
            score: bool = True) -> None:
        """Run the backbone on ``samples`` (transformed in eval mode) and keep their prefix (and, whatever
        ``score`` says, the pointer's estimate before training: the backbone pass gives it for free)."""
        batch = tf.collate([tf(s) for s in samples])
        m = self.model
        with torch.no_grad():
            kv = m.encode(batch)
            est, xyz, dxyz = pointer_3d(m, kv, batch)
            pos = self._grab["positions"]
            if check:  # the cached prefix through the free layers must give the backbone's own output
                again = self.top(self._grab["hidden"].float(), pos, kv.key_mask)
                err = float((again - kv.hidden_states).abs()[kv.key_mask].max())  # padding rows aside
                if err > 1e-3:
                    raise RuntimeError(f"the cached prefix does not reproduce the backbone (max diff {err:.2e})")
                print(f"prefix check: the free layers on the cache reproduce the backbone to {err:.1e}")
        part = {"hidden": self._grab["hidden"].half(), "position_ids": pos.to(torch.int32).transpose(0, 1),
                "key_mask": kv.key_mask, "est0": est.float(), "xyz0": xyz.float(),
                "dxyz0": dxyz.float()}
        part.update({k: batch[k] for k in BATCH_KEYS if k in batch})
        self.parts.append(part)
        self.tags += tags

    def top(self, hidden: torch.Tensor, position_ids: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
        """The free layers and the final norm on a cached prefix: the backbone's last hidden states."""
        lm = self.model.backbone.qwen.language_model
        L = hidden.shape[1]
        causal = torch.ones(L, L, dtype=torch.bool).tril()
        mask = causal[None, None] & key_mask.bool()[:, None, None, :]
        pe = lm.rotary_emb(hidden, position_ids)
        for layer in lm.layers[self.first_free:]:
            hidden = layer(hidden, attention_mask=mask, position_ids=None, cache=None, position_embeddings=pe)
        return lm.norm(hidden)

    def finish(self) -> dict[str, torch.Tensor]:
        """All parts, right-padded to one prompt length."""
        L = max(p["key_mask"].shape[1] for p in self.parts)
        pad_dims = {"hidden": 1, "position_ids": 2, "key_mask": 1, "input_ids": 1}

        def padded(p: dict[str, torch.Tensor], k: str) -> torch.Tensor:
            v, dim = p[k], pad_dims.get(k)
            if dim is None or v.shape[dim] == L:
                return v
            return torch.nn.functional.pad(v, (0, 0) * (v.ndim - 1 - dim) + (0, L - v.shape[dim]))

        return {k: torch.cat([padded(p, k) for p in self.parts]) for k in self.parts[0]}

    def outputs(self, cache: dict[str, torch.Tensor], idx: torch.Tensor) -> tuple[Any, dict[str, torch.Tensor]]:
        """(BackboneOutput with the free layers' hidden states, the batch the pointer reads) for rows ``idx``."""
        from services.policy.model.backbone import BackboneOutput

        km = cache["key_mask"][idx]
        used = int(km.sum(1).max())  # drop the padding every row of this batch shares
        hidden = self.top(cache["hidden"][idx, :used].float(),
                          cache["position_ids"][idx, :, :used].transpose(0, 1).long(), km[:, :used])
        batch = {k: cache[k][idx] for k in BATCH_KEYS if k in cache}
        batch["input_ids"] = batch["input_ids"][:, :used]
        kv = BackboneOutput(keys=[], values=[], key_mask=km[:, :used], next_position=km.sum(1), hidden_states=hidden)
        return kv, batch

    def free_modules(self) -> list[torch.nn.Module]:
        """The backbone layers from the first free one, the final norm and the pointer head."""
        lm = self.model.backbone.qwen.language_model
        return [*lm.layers[self.first_free:], lm.norm, self.model.backbone.point_head]

    def describe(self) -> str:
        n = len(self.model.backbone.qwen.language_model.layers)
        return f"backbone layers {self.first_free}..{n - 1}, the final norm and the pointer heads"


class InputCache:
    """The transformed model inputs of every sample (``--whole``): the whole backbone, vision tower
    included, runs forward and backward on them at every step. Images are kept in fp16 (~150 KiB a
    sample for two cameras at 128x96)."""

    LABELS = ("point_uv", "point_valid", "point_xyz")

    def __init__(self, model: Any) -> None:
        self.model = model
        self.items: list[dict[str, Any]] = []
        self.tags: list[str] = []
        self.parts: list[dict[str, torch.Tensor]] = []
        self._tf: Any = None

    def add(self, tf: Any, samples: list[dict[str, Any]], tags: list[str], check: bool = False,
            score: bool = True) -> None:
        """Transform ``samples`` (eval mode) and keep them; ``score``: also run the pointer as it was
        (``check`` is :class:`PrefixCache`'s: nothing here is reconstructed, so nothing to check)."""
        self._tf = tf
        items = [tf(s) for s in samples]
        batch = tf.collate(items)
        if score:
            with torch.no_grad():
                est, xyz, dxyz = pointer_3d(self.model, self.model.encode(batch), batch)
        else:
            est = torch.full((len(items), 2), float("nan"))
            xyz = dxyz = torch.full((len(items), 3), float("nan"))
        for it in items:
            it["pixel_values"] = it["pixel_values"].astype(np.float16)
        self.items += items
        self.parts.append({"est0": est.float(), "xyz0": xyz.float(), "dxyz0": dxyz.float(), **{k: batch[k] for k in self.LABELS}})
        self.tags += tags

    def finish(self) -> dict[str, torch.Tensor]:
        return {k: torch.cat([p[k] for p in self.parts]) for k in self.parts[0]}

    def outputs(self, cache: dict[str, torch.Tensor], idx: torch.Tensor) -> tuple[Any, dict[str, torch.Tensor]]:
        """The whole backbone's output on rows ``idx`` and their batch."""
        items = [dict(self.items[int(i)]) for i in idx]
        for it in items:
            it["pixel_values"] = it["pixel_values"].astype(np.float32)
        batch = self._tf.collate(items)
        return self.model.encode(batch), batch

    def free_modules(self) -> list[torch.nn.Module]:
        return [self.model.backbone]

    def describe(self) -> str:
        return "the whole backbone (vision tower, every layer, the final norm) and the pointer heads"

    def nbytes(self) -> int:
        return sum(np.asarray(v).nbytes for it in self.items for v in it.values())


def errors(model: Any, pc: PrefixCache | InputCache, cache: dict[str, torch.Tensor], rows: np.ndarray, w: int, h: int,
           before: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pointer error in px, error of its 3-D point in cm, error of the labelled pixel at the predicted depth
    in cm) of the ``rows`` that have a label: the refitted pointer, or the original one (``before``)."""
    px, cm, dcm = [np.zeros(0)], [np.zeros(0)], [np.zeros(0)]
    with torch.no_grad():
        for s in range(0, len(rows), 128):
            idx = torch.as_tensor(rows[s:s + 128])
            if before:
                est, xyz, dxyz = cache["est0"][idx], cache["xyz0"][idx], cache["dxyz0"][idx]
            else:
                est, xyz, dxyz = pointer_3d(model, *pc.outputs(cache, idx))
            ok = cache["point_valid"][idx].bool()
            truth = cache["point_xyz"][idx].float()
            px.append(((est - cache["point_uv"][idx]) * torch.tensor([w, h])).norm(dim=1)[ok].numpy())
            cm.append(100 * (xyz - truth).norm(dim=1)[ok].numpy())
            dcm.append(100 * (dxyz - truth).norm(dim=1)[ok].numpy())
    return np.concatenate(px), np.concatenate(cm), np.concatenate(dcm)


def report(model: Any, pc: PrefixCache | InputCache, cache: dict[str, torch.Tensor], tags: np.ndarray, w: int, h: int
           ) -> dict[str, dict[str, float]]:
    """Print and return, per held-out group (and a fixed draw of 1024 training samples), the pointer's
    error before and after: mean px, share within 8 px, median 3-D cm, and the median 3-D error of the
    labelled pixel at the predicted depth (the depth's own share)."""
    train = np.flatnonzero(np.char.startswith(tags, "train/"))
    rows: dict[str, dict[str, float]] = {}
    groups = [g for g in sorted(set(tags)) if not g.startswith("train/")]
    if len(train):
        groups.append("train")
    for group in groups:
        if group == "train":
            r = train[np.random.default_rng(1).permutation(len(train))[:1024]]
        else:
            r = np.flatnonzero(tags == group)
        (b, b3, bd), (a, a3, ad) = errors(model, pc, cache, r, w, h, before=True), errors(model, pc, cache, r, w, h)
        bw, aw = (float((x <= 8).mean()) if np.isfinite(x).any() else float("nan") for x in (b, a))  # nan: not scored
        rows[group] = {"n": len(a), "before_px": float(b.mean()), "after_px": float(a.mean()),
                       "before_within8": bw, "after_within8": aw,
                       "before_3d_cm": float(np.median(b3)), "after_3d_cm": float(np.median(a3)),
                       "before_depth_cm": float(np.median(bd)), "after_depth_cm": float(np.median(ad))}
        print(f"  {group:<40} n={len(a):4d}  error {b.mean():5.1f} -> {a.mean():5.1f} px   "
              f"within 8 px {100 * bw:3.0f} -> {100 * aw:3.0f} %   "
              f"3-D median {np.median(b3):4.1f} -> {np.median(a3):4.1f} cm   "
              f"at the true pixel {np.median(bd):4.1f} -> {np.median(ad):4.1f} cm", flush=True)
    return rows


def train_free_layers(model: Any, pc: PrefixCache | InputCache, cache: dict[str, torch.Tensor], train: np.ndarray,
                      steps: int, batch_size: int, lr: float) -> None:
    """Train ``pc.free_modules()`` (the layers above the expert's, or with ``--whole`` the whole backbone)
    and the pointer's offset and depth heads on the cached ``train`` rows with the trainer's act-point
    loss; everything else stays frozen."""
    from demo_episodes import warmup_cosine

    free = pc.free_modules()
    free += [m for m in (model.point_offset, model.point_depth, model.point_depth_slope) if m is not None]
    params = [p for m in free for p in m.parameters()]
    for p in model.parameters():
        p.requires_grad_(False)
    for p in params:
        p.requires_grad_(True)
    print(f"free: {pc.describe()} ({sum(p.numel() for p in params):,} parameters); "
          f"the expert reads layers {sorted(set(model.action_expert.layer_map))}")
    opt = torch.optim.AdamW(params, lr=lr, betas=(0.9, 0.95), weight_decay=1e-4)
    sched = warmup_cosine(opt, steps)
    gen = torch.Generator().manual_seed(0)
    t1, run, acc = time.perf_counter(), [], []
    for layer in free:
        layer.train()
    for step in range(steps):
        idx = torch.as_tensor(train[torch.randint(0, len(train), (batch_size,), generator=gen).numpy()])
        kv, batch = pc.outputs(cache, idx)
        _, _, loss, metrics = model._training_point(kv, batch, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        run.append(float(loss.detach()))
        acc.append(metrics.get("act_point/acc", np.nan))
        if (step + 1) % 200 == 0:
            dt = time.perf_counter() - t1
            print(f"step {step + 1:5d}  loss {np.mean(run[-200:]):.4f}  cell acc {np.nanmean(acc[-200:]):.3f}  "
                  f"{(step + 1) * batch_size / dt:.0f} samples/s  {dt / 60:.1f} min", flush=True)
    model.eval()


def main() -> None:
    from demo_episodes import demo_episodes, demo_parser, load_policy

    ap = demo_parser(__doc__)
    ap.set_defaults(tasks="pick_up_object,ball_in_bucket,press_button,open_drawer,close_laptop,lift_box")
    ap.set_defaults(shards="")
    ap.add_argument("--stride", type=int, default=4, help="cache every stride-th demonstration frame")
    ap.add_argument("--scenes", type=int, default=500, help="fresh scenes per task (seeds from --scene-seed0)")
    ap.add_argument("--scene-seed0", type=int, default=30000)
    ap.add_argument("--heldout-seed0", type=int, default=10000, help="first held-out scene seed (egosteer eval's)")
    ap.add_argument("--heldout", type=int, default=20, help="held-out scenes per task")
    ap.add_argument("--heldout-shards", default="", help="held-out demonstrations, scored at --heldout-stride")
    ap.add_argument("--heldout-stride", type=int, default=None, help="default: --stride")
    ap.add_argument("--other-state-p", type=float, default=0.0,
                    help="give a training sample another demonstration frame's state with this probability, so that "
                         "the pointer cannot read the target off the hand's pose")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--whole", action="store_true",
                    help="train the whole backbone, vision tower included, not only the layers above the expert's: "
                         "the expert's inputs change, so refit it after (expert_refit.py --teacher)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    torch.manual_seed(0)
    model, tf, cfg, asm = load_policy(args.checkpoint)
    if not cfg.act_point.enabled:
        raise SystemExit(f"{args.checkpoint} has no act point (act_point.enabled)")
    first_free = 0 if args.whole else max(model.action_expert.layer_map) + 1
    n_layers = cfg.backbone.num_hidden_layers
    if first_free >= n_layers:
        raise SystemExit(f"the action expert reads backbone layer {first_free - 1}, the last: no layer is free")
    tasks, cams = args.tasks.split(","), tuple(cfg.inputs.cameras)
    w, h = cfg.inputs.image_width, cfg.inputs.image_height
    pc: PrefixCache | InputCache = InputCache(model) if args.whole else PrefixCache(model, first_free)
    t0 = time.perf_counter()

    def fill(source: Iterable[tuple[str, dict]], name: str, score: bool = True) -> None:
        buf: list[dict] = []
        tags: list[str] = []
        n0 = len(pc.tags)
        for tag, s in source:
            buf.append(s)
            tags.append(tag)
            if len(buf) == 32:
                pc.add(tf, buf, tags, check=not pc.parts, score=score)
                buf, tags = [], []
                if (len(pc.tags) - n0) % 1024 == 0:
                    print(f"  {name}: {len(pc.tags) - n0} samples, {time.perf_counter() - t0:.0f} s", flush=True)
        if buf:
            pc.add(tf, buf, tags, check=not pc.parts, score=score)
        print(f"{name}: {len(pc.tags) - n0} samples ({time.perf_counter() - t0:.0f} s)", flush=True)

    def demo_frames(pattern: str, split: str, stride: int) -> Iterator[tuple[str, dict]]:
        for task, le in demo_episodes(pattern, tasks, cams):
            for t in range(0, len(le), stride):
                yield f"{split}/demo/{task}", asm.assemble(le, t, 0, 0)

    scenes = range(args.scene_seed0, args.scene_seed0 + args.scenes)
    held = range(args.heldout_seed0, args.heldout_seed0 + args.heldout)
    if set(scenes) & set(held):
        raise SystemExit("--scene-seed0 overlaps the held-out seeds")
    fill(((f"heldout/scene/{t}", s) for t, _, s in scene_samples(cfg, tasks, held, 1)), "held-out scenes")
    if args.heldout_shards:
        ho = list(demo_frames(args.heldout_shards, "heldout", args.heldout_stride or args.stride))
        fill(ho, "held-out demonstration frames")
        # the same frames with another frame's state: how much does the pointer read the hand's pose?
        perm = np.random.default_rng(2).permutation(len(ho))
        fill(((tag.replace("/demo/", "/demo-other-state/"), dict(s, state_history=ho[j][1]["state_history"]))
              for (tag, s), j in zip(ho, perm)), "held-out demonstration frames, states shuffled")
    pool: list[np.ndarray] = []  # demonstration states seen so far, for --other-state-p
    rng = np.random.default_rng(3)

    def other_state(items: Iterable[tuple[str, dict]], keep: bool) -> Iterator[tuple[str, dict]]:
        for tag, s in items:
            if keep:
                pool.append(s["state_history"])
            if pool and rng.random() < args.other_state_p:
                s = dict(s, state_history=pool[int(rng.integers(len(pool)))])
            yield tag, s

    if args.shards:
        fill(other_state(demo_frames(args.shards, "train", args.stride), True), "training demonstration frames", score=False)
    fill(other_state(((f"train/scene/{t}", s) for t, _, s in scene_samples(cfg, tasks, scenes, 0)), False),
         "training scenes", score=False)
    if not pc.parts:
        raise SystemExit("no samples: give --heldout, --scenes or --shards")
    cache = pc.finish()
    tags = np.asarray(pc.tags)
    train = np.flatnonzero(np.char.startswith(tags, "train/"))
    size = pc.nbytes() if isinstance(pc, InputCache) else sum(v.numel() * v.element_size() for v in cache.values())
    prompt = "" if isinstance(pc, InputCache) else f", prompt {cache['key_mask'].shape[1]} tokens"
    print(f"cache: {len(tags)} samples{prompt}, {size / 2**20:.0f} MiB, {time.perf_counter() - t0:.0f} s")

    if args.steps > 0 and not len(train):
        raise SystemExit("nothing to train on: give --scenes or --shards")
    train_free_layers(model, pc, cache, train, args.steps, args.batch_size, args.lr)
    print("held-out pointer error, before -> after:")
    rows = report(model, pc, cache, tags, w, h)
    from services.policy.model.checkpoint import save_checkpoint

    out = save_checkpoint(Path(args.out), model, tf, include_world_model=False, overwrite=True,
                          metadata={"pointer_refit": {"from": args.checkpoint, "shards": args.shards, "stride": args.stride,
                                                      "scenes_per_task": args.scenes, "other_state_p": args.other_state_p, "scene_seed0": args.scene_seed0,
                                                      "steps": args.steps, "batch_size": args.batch_size, "lr": args.lr,
                                                      "free_layers": list(range(first_free, n_layers)), "whole": args.whole,
                                                      "expert_stale": args.whole,
                                                      "samples": int(len(train)), "heldout": rows}})
    print(f"wrote {out}")
    if args.whole:
        print("the backbone layers the action expert reads changed: refit the expert on this checkpoint "
              "(expert_refit.py --teacher) before evaluating it")


if __name__ == "__main__":
    main()
