"""Uniform weight average ("model soup") of policy checkpoints that share one architecture.

Why: to ask whether a closed-loop result is one checkpoint's luck, average the final weights of runs
refined from one parent on one data mix and evaluate the average like any checkpoint. The first
checkpoint's config, tokenizer and norm stats are copied; every checkpoint must have the same weight
names and shapes and the same norm stats (refused otherwise).

    .venv/bin/python benchmarks/average_checkpoints.py OUT CK1 CK2 [CK3 ...]

Session 21: the average of `dt_a`, `dt_f`, `dt_g` and `dt_i` scored 31/120, the same as `dt_a`.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("checkpoints", type=Path, nargs="+")
    args = ap.parse_args()

    import json

    from safetensors.torch import load_file, save_file

    from services.policy.model.checkpoint import FORMAT_VERSION

    srcs = args.checkpoints
    if len(srcs) < 2:
        raise SystemExit("give at least two checkpoints")
    stats = {(s / "norm_stats.json").read_text() for s in srcs}
    if len(stats) != 1:
        raise SystemExit("the checkpoints have different norm stats: their weights do not average")
    sds = [load_file(str(s / "model.safetensors")) for s in srcs]
    for s, sd in zip(srcs[1:], sds[1:]):
        if sd.keys() != sds[0].keys() or any(sd[k].shape != sds[0][k].shape for k in sd):
            raise SystemExit(f"{s} has other weights than {srcs[0]}")
    avg = {}
    for k, t in sds[0].items():
        avg[k] = ((sum(sd[k].double() for sd in sds) / len(sds)).to(t.dtype).contiguous()
                  if t.is_floating_point() else t)
    if args.out.exists():
        shutil.rmtree(args.out)
    shutil.copytree(srcs[0], args.out)
    save_file(avg, str(args.out / "model.safetensors"), metadata={"format_version": str(FORMAT_VERSION)})
    (args.out / "metadata.json").write_text(json.dumps({"weights": "uniform average",
                                                        "checkpoints": [str(s) for s in srcs]}, indent=1))
    print(f"averaged {len(sds)} checkpoints -> {args.out}")


if __name__ == "__main__":
    main()
