"""``egosteer sim ...``: run the simulator service, list tasks, render a scene, regenerate TASKS.md."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, help="The MuJoCo simulator and its task suite.")


@app.command()
def tasks(as_json: Annotated[bool, typer.Option("--json", help="machine-readable output")] = False) -> None:
    """List the tasks: name, category, time limit, success rule."""
    from services.simulator.tasks import TASKS

    rows = [{"name": n, "category": c.category.value, "time_limit": c.time_limit, "success_rule": c.success_rule}
            for n, c in sorted(TASKS.items())]
    if as_json:
        typer.echo(json.dumps(rows, indent=1))
        return
    for r in rows:
        typer.echo(f"{r['name']:<18} {r['category']:<15} {r['time_limit']:>4.0f} s  {r['success_rule']}")


@app.command()
def serve(
    set_: Annotated[list[str], typer.Option("--set", help="service option key=value, e.g. task=stack_cubes")] = [],
    connect: Annotated[Optional[str], typer.Option("--connect", help="router endpoint")] = None,
    robot_id: Annotated[Optional[str], typer.Option("--robot-id")] = None,
) -> None:
    """Run the simulator service on the bus (same as ``egosteer run simulator`` once registered)."""
    from services.cli import _cfg, _parse_opts
    from services.simulator.service import SimulatorService
    from shared.service import run_service, setup_logging

    setup_logging()
    raise typer.Exit(run_service(SimulatorService, _cfg(connect, robot_id), **_parse_opts(set_)))


@app.command()
def render(
    task: Annotated[str, typer.Argument(help="task name")],
    seed: Annotated[int, typer.Option(help="episode seed")] = 0,
    out: Annotated[Path, typer.Option(help="output PNG (head and chest side by side)")] = Path("sim.png"),
    width: int = 640,
    height: int = 480,
) -> None:
    """Render the initial scene of a task from both cameras and print its instruction."""
    import numpy as np
    from PIL import Image

    from services.simulator.core import Simulator

    with Simulator(image_size=(width, height)) as sim:
        obs = sim.reset(task, seed)
        Image.fromarray(np.concatenate([obs.frames["head"].rgb, obs.frames["chest"].rgb], axis=1)).save(out)
        typer.echo(f"{out}: {sim.instruction}")


@app.command()
def docs(path: Annotated[Optional[Path], typer.Argument(help="output (default services/simulator/TASKS.md)")] = None) -> None:
    """Regenerate TASKS.md from the registry."""
    from services.simulator.docs import TASKS_MD, write_tasks_md

    typer.echo(f"wrote {write_tasks_md(path or TASKS_MD)}")


@app.command()
def grounding(
    out: Annotated[Path, typer.Option(help="output directory (data.jsonl, images/, manifest.json)")],
    tasks: Annotated[str, typer.Option(help="comma-separated task names")],
    scenes: Annotated[int, typer.Option(help="seeded scenes per task")] = 500,
    seed0: Annotated[int, typer.Option(help="first scene seed (kept clear of the evaluation seeds 10000-10999)")] = 200_000,
    width: int = 128,
    height: int = 96,
    others: Annotated[int, typer.Option(help="other objects named by colour and noun per record (0: all)")] = 1,
) -> None:
    """Export pointing conversations from seeded scenes for VLM co-training (``vlm.path`` in a recipe).

    Each record is one camera's render with the task instruction and the [0, 1000] image point of what it
    names, a receptacle if any, other objects by colour and noun (``--others``), and which hand.
    """
    from rich.progress import Progress

    from services.simulator.grounding import write_grounding

    names = [t for t in tasks.split(",") if t]
    try:
        with Progress(transient=True) as bar:
            job = bar.add_task("scenes", total=scenes)
            counts = write_grounding(out, names, scenes, seed0, image_size=(width, height),
                                     progress=lambda n: bar.advance(job, n),
                                     forbidden_seeds=[range(10_000, 11_000)], others=others)
    except ValueError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"{out}: {counts['records']} records, {counts['turns']} turns; per task {counts['per_task']}")
