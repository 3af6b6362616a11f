"""The ``egosteer`` command line: one entry point for every service and tool.

Bus options come from ``EGOSTEER_ZENOH_CONNECT`` / ``EGOSTEER_ROBOT_ID`` (or the flags), so the
same commands run on this machine, in compose, and on a robot.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Annotated, Optional

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, help="EgoSteer: egocentric video to steerable dexterous robots.")

ConnectOpt = Annotated[Optional[str], typer.Option("--connect", help="router endpoint(s), e.g. tcp/127.0.0.1:7447")]
RobotOpt = Annotated[Optional[str], typer.Option("--robot-id", help="namespace of the robot's topics")]


def _cfg(connect: str | None = None, robot_id: str | None = None, **kw):
    from shared.bus.config import BusConfig

    return BusConfig.from_env(connect=connect, robot_id=robot_id, **kw)


def _parse_opts(opts: list[str]) -> dict[str, object]:
    out: dict[str, object] = {}
    for o in opts:
        if "=" not in o:
            raise typer.BadParameter(f"--set expects key=value, got {o!r}")
        k, v = o.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


@app.command()
def router(
    listen: Annotated[Optional[str], typer.Option(help="endpoint(s) to listen on")] = None,
    robot_id: RobotOpt = None,
) -> None:
    """Run a Zenoh router in this Python process (no zenohd needed)."""
    from shared.bus.config import DEFAULT_ENDPOINT, ENV_LISTEN
    from shared.service import run_service, setup_logging
    from services.router.router import RouterService

    setup_logging()
    listen = listen or os.environ.get(ENV_LISTEN) or DEFAULT_ENDPOINT
    cfg = _cfg(robot_id=robot_id, mode="router", listen=listen, connect=())
    raise typer.Exit(run_service(RouterService, cfg))


@app.command("run")
def run_cmd(
    service: Annotated[str, typer.Argument(help="service name (see `egosteer services`)")],
    set_: Annotated[list[str], typer.Option("--set", help="service option key=value (JSON values allowed)")] = [],
    connect: ConnectOpt = None,
    robot_id: RobotOpt = None,
) -> None:
    """Run one service on the bus until SIGTERM/Ctrl-C."""
    from shared.service import run_service, setup_logging
    from services.registry import resolve

    setup_logging()
    try:
        cls = resolve(service)
    except KeyError as e:
        typer.echo(str(e.args[0]), err=True)
        raise typer.Exit(2)
    raise typer.Exit(run_service(cls, _cfg(connect, robot_id), **_parse_opts(set_)))


@app.command()
def ping(
    service: Annotated[str, typer.Argument(help="service name")],
    timeout: Annotated[float, typer.Option(help="seconds to wait for an answer")] = 3.0,
    connect: ConnectOpt = None,
    robot_id: RobotOpt = None,
) -> None:
    """Ask a service for its status (exit 0 if it answers): the containers' health check."""
    from shared.bus.node import Node

    with Node("ping", _cfg(connect, robot_id, shm=False)) as node:
        try:
            reply = node.rpc(node.topics.rpc(service), "status", timeout=timeout)
        except (TimeoutError, RuntimeError) as e:
            typer.echo(f"{service}: no answer ({e})", err=True)
            raise typer.Exit(1)
    typer.echo(json.dumps(reply.result, default=str))
    raise typer.Exit(0 if reply.ok else 1)


@app.command()
def services() -> None:
    """List the runnable services."""
    from services.registry import SERVICES

    for name, target in sorted(SERVICES.items()):
        typer.echo(f"{name:<18} {target}")


@app.command()
def topics() -> None:
    """List every topic of the catalogue with its schema and producer."""
    from shared.bus.topics import CATALOGUE

    for s in CATALOGUE:
        typer.echo(f"egosteer/<robot>/{s.pattern:<34} {s.kind:<6} {(s.schema.__name__ if s.schema else 'text' if s.kind == 'msg' else '-'):<18} {s.producer:<14} {s.doc}")


def _parse_scale(scale: list[str]) -> dict[str, int]:
    out = {}
    for s in scale:
        k, _, v = s.partition("=")
        if not v.isdigit():
            raise typer.BadParameter(f"--scale expects name=N, got {s!r}")
        out[k] = int(v)
    return out


@app.command()
def up(
    only: Annotated[Optional[str], typer.Option(help="comma-separated subset of services (their dependencies come too)")] = None,
    scale: Annotated[list[str], typer.Option(help="replicas, e.g. curation-worker=2")] = [],
    port: Annotated[Optional[int], typer.Option(help="router port on 127.0.0.1 (default: 7447)")] = None,
    logs: Annotated[Optional[Path], typer.Option(help="log directory")] = None,
    robot_id: Annotated[str, typer.Option("--robot-id")] = "sim0",
) -> None:
    """Run the stack of compose.yaml as local processes, with the embedded router."""
    from services.launcher import make_stack, run_forever

    try:
        stack = make_stack(only=only.split(",") if only else None, scale=_parse_scale(scale), port=port or 7447,
                           log_dir=logs, robot_id=robot_id)
    except ValueError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    raise typer.Exit(run_forever(stack))


@app.command()
def demo(
    duration: Annotated[float, typer.Option(help="seconds to let the stack run before the episodes")] = 3.0,
    port: Annotated[Optional[int], typer.Option(help="router port (default: a free one)")] = None,
    episodes: Annotated[Optional[str], typer.Option(help="comma-separated task:seed list (default: the demo's three; '' for none)")] = None,
    max_episode_s: Annotated[float, typer.Option(help="cut each episode after this many seconds")] = 15.0,
    rerun: Annotated[Optional[str], typer.Option(help="also write a Rerun recording (.rrd) of cameras, chunks and task state")] = None,
    rtf: Annotated[Optional[float], typer.Option(help="simulator real-time factor in (0, 1], fixed; below 1 the control loops tick on simulated time (default: 1 with 8+ cores, else from 0.25 down to what the policy's measured latency needs)")] = None,
) -> None:
    """The README's main command: bring up the simulated stack, run instructed episodes, shut down."""
    from services.demo import DEMO_EPISODES, run_demo

    eps = DEMO_EPISODES
    if episodes is not None:
        try:
            eps = tuple((t.split(":")[0].strip(), int(t.split(":")[1]) if ":" in t else 10_000)
                        for t in episodes.split(",") if t.strip())
        except ValueError:
            typer.echo(f"error: --episodes takes task:seed pairs, got {episodes!r}", err=True)
            raise typer.Exit(2)
    if rtf is not None and not 0 < rtf <= 1.0:
        typer.echo(f"error: --rtf must be in (0, 1], got {rtf}", err=True)
        raise typer.Exit(2)
    raise typer.Exit(run_demo(duration=duration, port=port, episodes=eps, max_episode_s=max_episode_s, rerun=rerun, rtf=rtf))


@app.command()
def monitor(
    once: Annotated[bool, typer.Option(help="print one snapshot and exit")] = False,
    window: Annotated[float, typer.Option(help="seconds to listen before a --once snapshot")] = 3.0,
    as_json: Annotated[bool, typer.Option("--json", help="with --once: print JSON")] = False,
    rerun: Annotated[Optional[Path], typer.Option(help="also log frames and poses to this .rrd file")] = None,
    connect: ConnectOpt = None,
    robot_id: RobotOpt = None,
) -> None:
    """Live table of every topic (rate, bandwidth, latency, errors) and of the services alive."""
    from shared.bus.node import Node
    from services.monitor.monitor import BusMonitor, RerunLogger, render, render_text

    cfg = _cfg(connect, robot_id, shm=True)
    node = Node("monitor-cli", cfg)
    mon = BusMonitor(node, on_message=RerunLogger(str(rerun)) if rerun else None)
    prefix = node.topics.prefix + "/"
    try:
        if once:
            typer.echo(f"listening for {window:g} s", err=True)  # subscribed: scripts may start publishing
            time.sleep(window)
            snap = mon.snapshot()
            typer.echo(json.dumps(snap, indent=1, default=str) if as_json else render_text(snap, prefix))
            return
        from rich.live import Live

        with Live(render(mon.snapshot(), prefix), refresh_per_second=2, screen=False) as live:
            while True:
                time.sleep(0.5)
                live.update(render(mon.snapshot(), prefix))
    except KeyboardInterrupt:
        pass
    finally:
        node.close()


@app.command()
def echo(
    topic: Annotated[str, typer.Argument(help="key expression, absolute (egosteer/...) or relative to the robot (sim/joint_state)")],
    count: Annotated[int, typer.Option(help="stop after N messages (0: forever)")] = 0,
    connect: ConnectOpt = None,
    robot_id: RobotOpt = None,
) -> None:
    """Print decoded messages of a topic."""
    import threading

    from shared.bus.node import Node
    from services.monitor.monitor import BusMonitor, summarize

    node = Node("echo-cli", _cfg(connect, robot_id))
    key = topic if topic.startswith("egosteer/") else f"{node.topics.prefix}/{topic}"
    import zenoh

    matcher = zenoh.KeyExpr(key)
    seen = {"n": 0}
    done = threading.Event()

    def on_msg(k: str, schema: str, obj: object) -> None:
        if not matcher.intersects(zenoh.KeyExpr(k)) or done.is_set():
            return
        seen["n"] += 1
        typer.echo(f"{k} [{schema}] {json.dumps(summarize(obj), default=str)}")
        if count and seen["n"] >= count:
            done.set()

    BusMonitor(node, on_message=on_msg)
    try:
        while not done.wait(0.2):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        node.close()


def _mount_subapps() -> None:
    """Sub-command groups of the services (sim, teleop, curate, train, eval), if present."""
    import importlib

    for name, module in (("sim", "services.simulator.cli"), ("teleop", "services.teleop.cli"),
                         ("curate", "services.curation.cli"), ("train", "services.trainer.cli"),
                         ("policy", "services.policy.cli")):
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name and e.name.startswith(module.rsplit(".", 1)[0]):
                continue
            raise
        app.add_typer(mod.app, name=name)
    from services.evaluation.cli import (ablate_rtc_command, dagger_round_command, eval_command, eval_compare_command,
                                         eval_merge_command,  # typer only at import; work imports lazily
                                         eval_pointing_command, loop_command)

    if not any((c.name == "eval") for c in app.registered_commands):
        app.command("eval")(eval_command)
        app.command("eval-merge")(eval_merge_command)
        app.command("eval-compare")(eval_compare_command)
        app.command("eval-pointing")(eval_pointing_command)
        app.command("loop")(loop_command)
        app.command("ablate-rtc")(ablate_rtc_command)
        app.command("dagger-round")(dagger_round_command)


def main() -> None:
    _mount_subapps()
    app()


if __name__ == "__main__":
    main()
