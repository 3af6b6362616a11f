"""Can the tiny backbone learn to point at small named objects if its image tokens are finer?

Session 11 found that the tiny backbone (patch 8, 2x2 token merging: 8x6 tokens per 128x96 camera)
learns to point at large objects but not at a small named ball, block or button, on its training records
too. This probe fine-tunes a checkpoint's backbone on grounding conversations alone (``egosteer sim
grounding``), for the same wall time, with the checkpoint's token merging or with a finer one
(``--merge 1``: 16x12 tokens), optionally with a pointer head (``--point-dim 64``) whose loss picks the
image token that holds the named point. The vision tower's patch embedding, blocks and position embeddings keep
their shapes and weights under any merge size; only the mergers that fold patch groups into the
language model's width are new (randomly initialised). The result is a policy checkpoint, so
``egosteer eval-pointing`` scores it as any other, and ``egosteer train dagger --checkpoint`` can start
a policy from it.

    .venv/bin/python benchmarks/grounding_probe.py --checkpoint models/egosteer-tiny-sim \
        --data runs/s12/grounding --minutes 25 --merge 1 --out runs/s12/probe_m1
    .venv/bin/egosteer eval-pointing --checkpoint runs/s12/probe_m1 --data runs/s12/grounding_val --limit 120
    # with a pointer head, scored by the head's token choice:
    .venv/bin/python benchmarks/grounding_probe.py ... --point-dim 64 --out runs/s13/probe_head
    .venv/bin/egosteer eval-pointing --checkpoint runs/s13/probe_head --data ... --limit 120 --head
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def transplant(src_state: dict, model) -> tuple[list[str], list[str]]:
    """Copy every tensor whose name and shape match; returns (copied, left at their initialisation)."""
    own = model.state_dict()
    copied, fresh = [], []
    for k, t in own.items():
        s = src_state.get(k)
        if s is not None and tuple(s.shape) == tuple(t.shape):
            own[k] = s.clone()
            copied.append(k)
        else:
            fresh.append(k)
    model.load_state_dict(own, strict=True)
    return copied, fresh


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True, help="policy checkpoint to start from")
    ap.add_argument("--data", required=True, help="grounding export (data.jsonl) to train on")
    ap.add_argument("--out", required=True, help="where the fine-tuned checkpoint goes")
    ap.add_argument("--merge", type=int, default=None, help="spatial merge size (default: the checkpoint's)")
    ap.add_argument("--point-dim", type=int, default=None,
                    help="give the backbone a pointer head of this width (default: the checkpoint's, 0 = none)")
    ap.add_argument("--point-weight", type=float, default=1.0, help="weight of the pointer loss (with a head)")
    ap.add_argument("--text-weight", type=float, default=1.0, help="weight of the next-token loss")
    ap.add_argument("--minutes", type=float, default=25.0, help="wall-time budget of the training loop")
    ap.add_argument("--max-steps", type=int, default=100_000)
    ap.add_argument("--batch", type=int, default=16, help="conversations per step")
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--fresh-lr-mult", type=float, default=1.0, help="rate multiplier for the new mergers")
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    import torch

    from services.policy.model.checkpoint import load_checkpoint, save_checkpoint
    from services.policy.model.config import EgoSteerConfig
    from services.policy.model.policy import build_model
    from services.policy.model.preprocess import EgoSteerTransform
    from services.trainer.episodes import WarnOnce
    from services.trainer.vlm import VLMEncoder, VLMSpec

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    ck = load_checkpoint(args.checkpoint)
    cfg_d = ck.config.to_dict()
    if args.merge is not None:
        cfg_d["backbone"]["spatial_merge_size"] = args.merge
    if args.point_dim is not None:
        cfg_d["backbone"]["point_head_dim"] = args.point_dim
    cfg = EgoSteerConfig.from_dict(cfg_d)
    model = build_model(cfg, seed=args.seed)
    copied, fresh = transplant(ck.model.state_dict(), model)
    print(f"[probe] merge {cfg.backbone.spatial_merge_size}: {len(copied)} tensors copied, "
          f"{len(fresh)} new: {sorted({k.rsplit('.', 2)[0] for k in fresh})}", flush=True)
    transform = EgoSteerTransform(cfg, ck.transform.tokenizer, ck.transform.norm_stats)

    encoder = VLMEncoder(cfg, ck.transform.tokenizer, max_tokens=1024)
    source = VLMSpec.from_dir(args.data, args.batch, encoder).source(args.seed, 0, WarnOnce())
    fresh_set = set(fresh)
    named = [(n, p) for n, p in model.backbone.named_parameters()]
    prefix = "backbone."
    groups = [
        {"params": [p for n, p in named if prefix + n not in fresh_set], "lr": args.lr},
        {"params": [p for n, p in named if prefix + n in fresh_set], "lr": args.lr * args.fresh_lr_mult},
    ]
    opt = torch.optim.AdamW([g for g in groups if g["params"]], betas=(0.9, 0.95), weight_decay=1e-4)
    base = [g["lr"] for g in opt.param_groups]
    model.train()
    t0 = time.monotonic()
    log: list[dict] = []
    window: list[float] = []
    pwindow: list[float] = []
    step = 0
    while step < args.max_steps and time.monotonic() - t0 < args.minutes * 60:
        warm = min(1.0, (step + 1) / max(1, args.warmup))
        for g, b in zip(opt.param_groups, base):
            g["lr"] = b * warm
        text, point = model.vlm_losses(source.next_batch())
        loss = args.text_weight * text
        if point is not None and args.point_weight > 0:
            loss = loss + args.point_weight * point
            pwindow.append(float(point.detach()))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        step += 1
        window.append(float(text.detach()))
        if step % 20 == 0:
            row = {"step": step, "loss": sum(window) / len(window), "min": (time.monotonic() - t0) / 60}
            if pwindow:
                row["point"] = sum(pwindow) / len(pwindow)
            log.append(row)
            window, pwindow = [], []
            pt = f" point {row['point']:.3f}" if "point" in row else ""
            print(f"[probe] step {step} loss {row['loss']:.3f}{pt} ({row['min']:.1f} min)", flush=True)
    model.eval()
    out = Path(args.out)
    save_checkpoint(out, model, transform, include_world_model=False, overwrite=True,
                    metadata={"probe": vars(args), "steps": step, "minutes": (time.monotonic() - t0) / 60,
                              "new_tensors": fresh})
    (out / "probe_log.json").write_text(json.dumps(log, indent=1))
    print(f"[probe] {step} steps in {(time.monotonic() - t0) / 60:.1f} min -> {out}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
