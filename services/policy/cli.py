"""``egosteer policy ...``: make a checkpoint, inspect one, serve one, time one.

    egosteer policy init --config egosteer-tiny --out checkpoints/tiny-untrained --max-delay 5
    egosteer policy info checkpoints/tiny-untrained
    egosteer policy serve --checkpoint checkpoints/tiny-untrained
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, help="EgoSteer policy: checkpoints and the policy server.")


@app.command()
def init(
    out: Annotated[Path, typer.Option(help="checkpoint directory to write")],
    config: Annotated[str, typer.Option(help="registered config name")] = "egosteer-tiny",
    max_delay: Annotated[int, typer.Option(help="RTC delays the checkpoint accepts (0 = pre-training)")] = 5,
    seed: Annotated[int, typer.Option()] = 0,
    overwrite: Annotated[bool, typer.Option()] = False,
    if_missing: Annotated[bool, typer.Option(help="do nothing if a checkpoint is already there")] = False,
) -> None:
    """Write a freshly initialised checkpoint (tiny configs only: the tokenizer is trained locally)."""
    if if_missing and (out / "config.json").is_file():
        typer.echo(f"{out} already holds a checkpoint; leaving it")
        return
    from services.policy.model import build_model, default_transform, get_config, save_checkpoint

    cfg = get_config(config)
    cfg.flow.train_max_delay = max_delay
    model = build_model(cfg, seed=seed)
    d = save_checkpoint(out, model, default_transform(cfg), metadata={"step": 0, "note": "untrained"},
                        overwrite=overwrite)
    typer.echo(f"wrote {d}")


@app.command()
def ensure(
    out: Annotated[Path, typer.Option(help="checkpoint directory the stack serves")],
    source: Annotated[Path, typer.Option("--from", help="a committed checkpoint to copy when present")] = Path("models/egosteer-tiny-sim"),
    build: Annotated[bool, typer.Option(help="if neither exists, build it with the sim recipe (hours on a CPU)")] = True,
) -> None:
    """Make sure ``out`` holds the stack's trained checkpoint: keep it, copy ``--from``, or build it.

    The build runs the same recipe that produced the committed checkpoint
    (:func:`services.evaluation.loop.build_sim_checkpoint`, see models/README.md), so a clean clone
    without the committed files still ends with a trained policy, only later.
    """
    import shutil

    from services.policy.model.checkpoint import CheckpointError, read_config

    if (out / "config.json").is_file():
        try:
            read_config(out)
            if _stale_recipe_copy(out, source):
                typer.echo(f"{out} is an older copy of {source} (recipe.json, other weights); updating it")
                shutil.rmtree(out)
            else:
                typer.echo(f"{out} already holds a checkpoint; leaving it")
                return
        except CheckpointError as e:
            typer.echo(f"{out} holds an unreadable checkpoint ({e}); replacing it", err=True)
            shutil.rmtree(out)
    if (source / "config.json").is_file():
        from services.evaluation.loop import install_checkpoint

        read_config(source)
        install_checkpoint(source, out)
        typer.echo(f"copied {source} -> {out}")
        return
    if not build:
        typer.echo(f"no checkpoint at {out} or {source}, and --no-build", err=True)
        raise typer.Exit(2)
    from services.evaluation.loop import build_sim_checkpoint

    typer.echo(f"no checkpoint at {out} or {source}: building it with the sim recipe (see models/README.md)")
    d = build_sim_checkpoint(out)
    typer.echo(f"wrote {d}")


def _stale_recipe_copy(out: Path, source: Path) -> bool:
    """``out`` was installed from a committed recipe checkpoint (it has ``recipe.json``) and the committed
    weights or config (its serving defaults, e.g. the noise scale) have changed since: a checkpoint a
    user put there by hand (no recipe.json) is never touched."""
    import hashlib

    def digest(d: Path) -> str | None:
        files = [d / "model.safetensors", d / "config.json"]
        if not files[0].is_file():
            return None
        h = hashlib.sha256()
        for f in files:
            h.update(f.read_bytes() if f.is_file() else b"")
        return h.hexdigest()

    if not (out / "recipe.json").is_file() or not (source / "config.json").is_file():
        return False
    return digest(out) != digest(source)


@app.command("build-sim")
def build_sim(
    out: Annotated[Path, typer.Option(help="where the trained policy checkpoint goes")] = Path("models/egosteer-tiny-sim"),
    work: Annotated[Optional[Path], typer.Option(help="demonstrations and the training run (default: a temp dir)")] = None,
    demos: Annotated[Optional[str], typer.Option(help="use these demonstration shards (glob) instead of collecting")] = None,
) -> None:
    """The stack's checkpoint from scratch (``SIM_RECIPE`` in services/evaluation/loop.py): scripted
    demonstrations -> post-training stages -> a DAgger round -> refinement. ~5 h on one CPU core."""
    from services.evaluation.loop import build_sim_checkpoint

    typer.echo(f"wrote {build_sim_checkpoint(out, work, demos_glob=demos)}")


@app.command()
def info(checkpoint: Annotated[Path, typer.Argument(help="checkpoint directory")]) -> None:
    """Config name, sizes, trained delay and metadata of a checkpoint (reads no weights)."""
    from services.policy.model.checkpoint import CheckpointError, read_config

    try:
        cfg = read_config(checkpoint)
    except CheckpointError as e:
        typer.echo(str(e), err=True)
        raise typer.Exit(2)
    meta_p = checkpoint / "metadata.json"
    out = {
        "config": cfg.name,
        "cameras": list(cfg.inputs.cameras),
        "image": [cfg.inputs.image_height, cfg.inputs.image_width],
        "history_frames": cfg.inputs.history_frames,
        "horizon": cfg.inputs.chunk_horizon,
        "max_delay": cfg.flow.train_max_delay,
        "num_inference_steps": cfg.flow.num_inference_steps,
        "metadata": json.loads(meta_p.read_text()) if meta_p.is_file() else {},
    }
    typer.echo(json.dumps(out, indent=1))


@app.command()
def serve(
    checkpoint: Annotated[Path, typer.Option(help="checkpoint directory")],
    device: Annotated[str, typer.Option(help="auto | cpu | cuda[:N]")] = "auto",
    num_steps: Annotated[Optional[int], typer.Option(help="Euler steps (default: the checkpoint's)")] = None,
    noise_scale: Annotated[Optional[float], typer.Option(help="initial-noise scale in [0, 1] (0: deterministic chunks)")] = None,
    prefix_mode: Annotated[str, typer.Option(help="rtc | naive | guided: how a chunk meets the committed prefix")] = "rtc",
    connect: Annotated[Optional[str], typer.Option(help="router endpoint")] = None,
    robot_id: Annotated[Optional[str], typer.Option(help="robot namespace")] = None,
) -> None:
    """Run the policy server until SIGTERM/Ctrl-C."""
    from services.policy.server import main

    argv = ["--checkpoint", str(checkpoint), "--device", device]
    if num_steps:
        argv += ["--num-steps", str(num_steps)]
    if noise_scale is not None:
        argv += ["--noise-scale", str(noise_scale)]
    argv += ["--prefix-mode", prefix_mode]
    if connect:
        argv += ["--connect", connect]
    if robot_id:
        argv += ["--robot-id", robot_id]
    raise typer.Exit(main(argv))
