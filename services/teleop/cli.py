"""``egosteer teleop ...``: scripted demonstrations, the glove bridge, export to LeRobot.

Heavy imports (MuJoCo, mink, PyAV) stay inside the commands so ``egosteer --help`` is instant.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Teleoperation: scripted demonstrations, the glove bridge, recording and export.")


def _tasks(task: str) -> list[str]:
    from services.simulator.tasks import TASKS

    if task == "all":
        return sorted(TASKS)
    names = [t.strip() for t in task.split(",") if t.strip()]
    bad = [t for t in names if t not in TASKS]
    if bad:
        raise typer.BadParameter(f"unknown task(s) {bad}; valid: all, {', '.join(sorted(TASKS))}")
    return names


@app.command()
def collect(
    task: Annotated[str, typer.Option("--task", help="task name, comma-separated names, or 'all'")] = "pick_up_object",
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="attempts per task")] = 10,
    seed: Annotated[int, typer.Option(help="first seed")] = 0,
    out: Annotated[Optional[Path], typer.Option(help="directory for the WebDataset shards (none: do not record)")] = None,
    keep_failures: Annotated[bool, typer.Option(help="also write failed attempts (success=False in metadata)")] = False,
    bus: Annotated[bool, typer.Option("--bus", help="over Zenoh in real time (services in this process)")] = False,
    width: int = 320,
    height: int = 240,
    lerobot: Annotated[Optional[Path], typer.Option(help="also export the recorded episodes to LeRobot v3.0 here")] = None,
    connect: Annotated[Optional[str], typer.Option("--connect", help="router endpoint for --bus")] = None,
    perturb: Annotated[float, typer.Option(help="DART noise: std (m) of a smooth random offset on the executed wrists; "
                                                "the clean command is recorded (services/teleop/perturb.py; in process only)")] = 0.0,
    max_time: Annotated[Optional[float], typer.Option(help="cut every attempt at this many simulated seconds (with "
                                                          "--keep-failures: the opening seconds of many scenes; in process only)")] = None,
    approach: Annotated[str, typer.Option(help="the operator's way onto grasps and presses: hover (stop above, pause, "
                                               "descend), sweep (one continuous move; in process only) or steady (sweep by an "
                                               "operator who never varies tempo, pauses or heights; in process only)")] = "hover",
) -> None:
    """Scripted demonstrations through the whole path (operator -> arbiter -> controller -> simulator -> recorder)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    names = _tasks(task)
    if perturb and bus:
        raise typer.BadParameter("--perturb runs in process only (the bus services execute what the arbiter sends)")
    if max_time is not None and (bus or not max_time > 0):
        raise typer.BadParameter("--max-time must be > 0 s and runs in process only")
    from services.teleop.scripted.expert import check_approach

    try:
        check_approach(approach)
    except ValueError as e:
        raise typer.BadParameter(str(e)) from e
    if bus and approach != "hover":
        raise typer.BadParameter(f"--approach {approach} runs in process only")
    from services.teleop.perturb import PerturbConfig

    try:
        noise = PerturbConfig(sigma_m=perturb) if perturb else None
    except ValueError as e:
        raise typer.BadParameter(str(e)) from e
    console = Console()
    total = len(names) * episodes
    ok = 0
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("ok {task.fields[ok]}"),
                  TimeElapsedColumn(), console=console) as prog:
        bar = prog.add_task("collecting", total=total, ok=0)

        def on_episode(r) -> None:  # noqa: ANN001
            nonlocal ok
            ok += int(r.success)
            prog.update(bar, advance=1, ok=ok, description=f"{r.task} s{r.seed}")

        if bus:
            from services.teleop.bus_collect import collect_bus

            summary = collect_bus(names, episodes, seed0=seed, out_dir=out, keep_failures=keep_failures,
                                  image_size=(width, height), on_episode=on_episode, connect=connect)
        else:
            from services.teleop.collect import collect as run

            summary = run(names, episodes, seed0=seed, out_dir=out, record=out is not None,
                          image_size=(width, height), keep_failures=keep_failures, on_episode=on_episode, perturb=noise,
                          max_time=max_time, approach=approach)
    table = Table(title=f"scripted demonstrations ({'bus, real time' if bus else 'in process'})")
    for col in ("task", "episodes", "success", "rate", "sim s / ep", "wall s / ep", "failures"):
        table.add_column(col)
    for name, d in summary.by_task().items():
        fails = ", ".join(f"{k} {v}" for k, v in d["reasons"].items() if k != "success")
        table.add_row(name, str(d["episodes"]), str(d["success"]), f"{100 * d['rate']:.0f} %",
                      f"{d['sim_s'] / d['episodes']:.1f}", f"{d['wall_s'] / d['episodes']:.2f}", fails)
    console.print(table)
    n = len(summary.results)
    sim_s = sum(r.sim_time for r in summary.results)
    console.print(f"{n} attempts, {sum(r.success for r in summary.results)} succeeded; {summary.wall_s:.1f} s wall "
                  f"for {sim_s:.1f} s simulated ({sim_s / max(summary.wall_s, 1e-9):.1f}x real time, "
                  f"{60 * n / max(summary.wall_s, 1e-9):.1f} demonstrations/min)")
    for s in summary.shards:
        console.print(f"wrote {s}")
    if lerobot is not None and summary.shards:
        from services.teleop.lerobot_export import export_lerobot
        from services.teleop.recorder import read_robot_shard

        eps = (e for s in summary.shards for e in read_robot_shard(s, decode_rgb=True))
        info = export_lerobot(eps, lerobot, overwrite=True)
        console.print(f"LeRobot v3.0 dataset at {lerobot}: {info['total_episodes']} episodes, {info['total_frames']} frames")


@app.command("export-lerobot")
def export_lerobot_cmd(
    shards: Annotated[list[Path], typer.Argument(help="robot episode shards (.tar)")],
    out: Annotated[Path, typer.Option(help="dataset root")],
    successful_only: bool = False,
    overwrite: bool = False,
) -> None:
    """Convert recorded robot shards to a LeRobot v3.0 dataset (parquet + mp4)."""
    from services.teleop.lerobot_export import export_lerobot
    from services.teleop.recorder import read_robot_shard

    eps = (e for s in shards for e in read_robot_shard(s, decode_rgb=True))
    info = export_lerobot(eps, out, successful_only=successful_only, overwrite=overwrite)
    typer.echo(f"{out}: {info['total_episodes']} episodes, {info['total_frames']} frames, {info['total_tasks']} tasks")


@app.command()
def bridge(
    source: Annotated[str, typer.Option(help="scripted | replay | keyboard | udp")] = "udp",
    set_: Annotated[list[str], typer.Option("--set", help="service option key=value")] = [],
    connect: Annotated[Optional[str], typer.Option("--connect")] = None,
    robot_id: Annotated[Optional[str], typer.Option("--robot-id")] = None,
) -> None:
    """Run the glove bridge service (same as ``egosteer run teleop --set source=...``)."""
    from services.cli import _cfg, _parse_opts
    from services.teleop.service import GloveBridgeService
    from shared.service import run_service, setup_logging

    setup_logging()
    raise typer.Exit(run_service(GloveBridgeService, _cfg(connect, robot_id), source=source, **_parse_opts(set_)))
