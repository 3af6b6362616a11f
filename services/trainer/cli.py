"""``egosteer train ...``: the paper's three stages as recipes, plus inspection tools.

    egosteer train pretrain  --config services/trainer/recipes/pretrain-2b.yaml
    egosteer train posttrain --checkpoint runs/pretrain/final-policy --shards 'data/robot/*.tar' --run-dir runs/post
    egosteer train dagger    --checkpoint runs/post/checkpoints/step_060000/policy \\
                             --shards robot='data/robot/*.tar' --shards dagger='data/dagger/*.tar' \\
                             --weight dagger=5 --segments dagger=intervention --run-dir runs/dagger1
    torchrun --nnodes 16 --nproc-per-node 8 ... -m services.trainer.cli pretrain --config ...
    egosteer train inspect --config cfg.yaml      # shards, frames, mixture probabilities, skips
    egosteer train flops --config egosteer-2b     # FLOPs per sample and a throughput prediction

A recipe sets the paper's schedule (learning rates, freeze, warm-up, RTC delay); the YAML file and
``--set key.sub=value`` override it. Imports of torch and the model stay inside the commands.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="EgoSteer trainer: pre-training, post-training and DAgger recipes.")

ConfigOpt = Annotated[Optional[Path], typer.Option("--config", "-c", help="YAML training config")]
CkptOpt = Annotated[Optional[Path], typer.Option("--checkpoint", help="policy checkpoint to start from")]
ShardsOpt = Annotated[list[str], typer.Option("--shards", help="[NAME=]PATH|GLOB|@list.txt, repeatable")]
WeightOpt = Annotated[list[str], typer.Option("--weight", help="NAME=W quality weight (1..10), repeatable")]
SegOpt = Annotated[list[str], typer.Option("--segments", help="NAME=all|intervention, repeatable")]
PointerOnlyOpt = Annotated[list[str], typer.Option(
    "--pointer-only", help="NAME: train the pointer on this dataset, its actions masked out of L_CFM; repeatable")]
TasksOpt = Annotated[list[str], typer.Option(
    "--tasks", help="NAME=TASK[,TASK...]: only those tasks' episodes of this dataset; repeatable")]
RunDirOpt = Annotated[Optional[Path], typer.Option("--run-dir", help="where checkpoints and metrics go")]
StepsOpt = Annotated[Optional[int], typer.Option("--steps", help="optimizer steps")]
BatchOpt = Annotated[Optional[int], typer.Option("--batch-size", help="global batch size")]
SetOpt = Annotated[list[str], typer.Option("--set", help="config override key.sub=value (YAML values)")]
ResumeOpt = Annotated[Optional[bool], typer.Option("--resume/--no-resume", help="continue the run's latest checkpoint")]


def _kv(items: list[str], what: str) -> dict[str, str]:
    out = {}
    for it in items:
        if "=" not in it:
            raise typer.BadParameter(f"{what} expects NAME=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def _overrides(checkpoint: Path | None, shards: list[str], weights: list[str], segments: list[str],
               run_dir: Path | None, steps: int | None, batch_size: int | None, sets: list[str],
               resume: bool | None, base_datasets: list[dict[str, Any]] | None,
               pointer_only: list[str] | None = None, tasks: list[str] | None = None) -> dict[str, Any]:
    import yaml

    ov: dict[str, Any] = {}
    for s in sets:
        if "=" not in s:
            raise typer.BadParameter(f"--set expects key=value, got {s!r}")
        k, v = s.split("=", 1)
        ov[k.strip()] = yaml.safe_load(v)
    if checkpoint is not None:
        ov["init.checkpoint"] = str(checkpoint)
    if run_dir is not None:
        ov["run_dir"] = str(run_dir)
    if steps is not None:
        ov["optim.steps"] = steps
    if batch_size is not None:
        ov["optim.batch_size"] = batch_size
    if resume is not None:
        ov["checkpoint.resume"] = resume
    w, sg = _kv(weights, "--weight"), _kv(segments, "--segments")
    tk = {n: [t.strip() for t in v.split(",") if t.strip()] for n, v in _kv(tasks or [], "--tasks").items()}
    empty = sorted(n for n, v in tk.items() if not v)
    if empty:
        raise typer.BadParameter(f"--tasks names no task for {empty} (NAME=TASK[,TASK...])")
    po = set(pointer_only or [])
    groups: dict[str, list[str]] = {}
    for s in shards:
        name, _, pat = s.partition("=") if ("=" in s and not s.startswith(("/", ".", "@"))) else ("data", "", s)
        groups.setdefault(name or "data", []).append(pat)
    named = set(groups) if shards else {d.get("name") for d in (base_datasets or [])}
    if po - named:
        raise typer.BadParameter(f"--pointer-only names no dataset: {sorted(po - named)} (datasets: {sorted(named)})")
    if set(tk) - named:
        raise typer.BadParameter(f"--tasks names no dataset: {sorted(set(tk) - named)} (datasets: {sorted(named)})")
    if shards:
        ov["data.datasets"] = [{"name": n, "shards": p, "weight": float(w.get(n, 1.0)), "segments": sg.get(n, "all"),
                                "action_loss": n not in po, "tasks": tk.get(n, [])} for n, p in groups.items()]
    elif (w or sg or po or tk) and base_datasets:
        ds = [dict(d) for d in base_datasets]
        for d in ds:
            if d["name"] in w:
                d["weight"] = float(w[d["name"]])
            if d["name"] in sg:
                d["segments"] = sg[d["name"]]
            if d["name"] in po:
                d["action_loss"] = False
            if d["name"] in tk:
                d["tasks"] = tk[d["name"]]
        ov["data.datasets"] = ds
    return ov


def _run(recipe: str | None, config: Path | None, ov: dict[str, Any]) -> None:
    from services.trainer.config import ConfigError, load_config
    from services.trainer.loop import train

    try:
        cfg = load_config(config, recipe=recipe, overrides=ov)
        result = train(cfg)
    except ConfigError as e:  # bad keys, values or paths; no usable data
        typer.echo(f"refused: {e}", err=True)
        raise typer.Exit(2)
    state = "stopped by signal" if result.interrupted else "done"
    typer.echo(f"{state}: step {result.step}, policy checkpoint {result.checkpoint}")


def _base_datasets(config: Path | None) -> list[dict[str, Any]] | None:
    if config is None or not config.is_file():
        return None
    import yaml

    raw = yaml.safe_load(config.read_text()) or {}
    return (raw.get("data") or {}).get("datasets")


def _recipe_command(recipe: str):
    def command(config: ConfigOpt = None, checkpoint: CkptOpt = None, shards: ShardsOpt = [], weight: WeightOpt = [],
                segments: SegOpt = [], pointer_only: PointerOnlyOpt = [], tasks: TasksOpt = [],
                run_dir: RunDirOpt = None, steps: StepsOpt = None, batch_size: BatchOpt = None, set_: SetOpt = [],
                resume: ResumeOpt = None) -> None:
        ov = _overrides(checkpoint, shards, weight, segments, run_dir, steps, batch_size, set_, resume,
                        _base_datasets(config), pointer_only, tasks)
        _run(recipe, config, ov)

    command.__doc__ = {
        "pretrain": "Pre-train on curated human data (d = 0, backbone frozen for 5000 steps, lr 1e-4/3e-4/3e-4).",
        "posttrain": "Post-train on robot data from a checkpoint (d ~ U{0..5}, lr 1e-5/3e-5/3e-5).",
        "dagger": "Refine a post-trained policy on robot data plus intervention segments.",
    }[recipe]
    return command


for _name in ("pretrain", "posttrain", "dagger"):
    app.command(_name)(_recipe_command(_name))


@app.command("run")
def run_cmd(config: Annotated[Path, typer.Argument(help="YAML config (its 'recipe' key picks the stage)")],
            set_: SetOpt = [], resume: ResumeOpt = None) -> None:
    """Run the recipe named in a config file."""
    ov = _overrides(None, [], [], [], None, None, None, set_, resume, None)
    _run(None, config, ov)


@app.command()
def inspect(config: ConfigOpt = None, shards: ShardsOpt = [], weight: WeightOpt = [], segments: SegOpt = [],
            pointer_only: PointerOnlyOpt = [], tasks: TasksOpt = [], set_: SetOpt = []) -> None:
    """Index the shards and print datasets, frames, mixture probabilities and skipped items (no training)."""
    import logging
    import tempfile

    from services.trainer.config import ConfigError, load_config, validate_paths
    from services.trainer.data import build_datasets, mixture_table
    from services.trainer.episodes import WarnOnce

    logging.basicConfig(level=logging.WARNING)
    ov = _overrides(None, shards, weight, segments, None, None, None, set_, None, _base_datasets(config), pointer_only,
                    tasks)
    try:
        cfg = load_config(config, overrides=ov)
        paths = validate_paths(cfg)
        warn = WarnOnce()
        specs = build_datasets(cfg.data.datasets, paths, cfg.data.index_cache or tempfile.mkdtemp(), warn,
                               balance=cfg.data.balance)
    except ConfigError as e:
        typer.echo(f"refused: {e}", err=True)
        raise typer.Exit(2)
    typer.echo(json.dumps({"datasets": mixture_table(specs), "skipped": dict(warn.counts)}, indent=1))


@app.command()
def flops(config: Annotated[str, typer.Option("--config", help="registered model config")] = "egosteer-2b",
          cameras: Annotated[int, typer.Option(help="cameras per sample")] = 1,
          prompt_tokens: Annotated[Optional[int], typer.Option(help="backbone tokens (default: the transform's layout)")] = None,
          gpus: Annotated[int, typer.Option(help="GPUs for the throughput prediction")] = 8,
          peak: Annotated[float, typer.Option(help="peak FLOP/s per GPU (A800 bf16: 312e12)")] = 312e12,
          mfu: Annotated[float, typer.Option(help="assumed MFU (the paper reports 0.445)")] = 0.445) -> None:
    """FLOPs per training sample from the model (meta device) and the samples/s they predict."""
    from services.trainer.flops import flops_table

    t = flops_table(config, prompt_tokens, cameras)
    f = t["flops"]
    t["predicted_samples_per_s"] = gpus * peak * mfu / f["model"]
    t["assumptions"] = {"gpus": gpus, "peak_flops": peak, "mfu": mfu}
    typer.echo(json.dumps(t, indent=1))


@app.command("norm-stats")
def norm_stats(out: Annotated[Path, typer.Option(help="norm_stats.json to write")], config: ConfigOpt = None,
               shards: ShardsOpt = [], samples: Annotated[int, typer.Option(help="random (episode, t) draws")] = 4096,
               set_: SetOpt = []) -> None:
    """Compute the 1st/99th percentile statistics of a mixture and save them."""
    import logging
    import tempfile

    from services.trainer.config import ConfigError, load_config, validate_paths
    from services.trainer.data import build_datasets
    from services.trainer.loop import resolve_model_config
    from services.trainer.normstats import compute_from_datasets, save_norm_stats

    logging.basicConfig(level=logging.WARNING)
    ov = _overrides(None, shards, [], [], None, None, None, set_, None, None)
    try:
        cfg = load_config(config, overrides=ov)
        specs = build_datasets(cfg.data.datasets, validate_paths(cfg), cfg.data.index_cache or tempfile.mkdtemp(),
                               balance=cfg.data.balance)
    except ConfigError as e:
        typer.echo(f"refused: {e}", err=True)
        raise typer.Exit(2)
    st = compute_from_datasets(specs, resolve_model_config(cfg, None), samples, cfg.seed)
    typer.echo(f"wrote {save_norm_stats(st, out, {'samples': samples})}")


@app.command("make-vlm-example")
def make_vlm_example(out: Annotated[Path, typer.Argument(help="directory to write data.jsonl + images into")],
                     n: Annotated[int, typer.Option(help="records")] = 24) -> None:
    """Write a tiny generated VLM co-training set (the format of services/trainer/vlm.py)."""
    from services.trainer.vlm import write_example

    typer.echo(f"wrote {write_example(out, n)}")


@app.command("make-synthetic")
def make_synthetic(out: Annotated[Path, typer.Argument(help="directory for the shards")],
                   shards: Annotated[int, typer.Option()] = 4, episodes: Annotated[int, typer.Option()] = 4,
                   frames: Annotated[int, typer.Option()] = 60, size: Annotated[int, typer.Option()] = 64,
                   seed: Annotated[int, typer.Option()] = 0) -> None:
    """Write synthetic episode shards (smoke tests of a training setup; nothing to learn from)."""
    from services.trainer.synthetic import write_synthetic_shards

    paths = write_synthetic_shards(out, shards=shards, episodes_per_shard=episodes, frames=frames, size=(size, size),
                                   seed=seed)
    typer.echo("\n".join(paths))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
