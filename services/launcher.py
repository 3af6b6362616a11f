"""``egosteer up``: run the stack as local processes from compose.yaml, the one stack definition.

The launcher reads the same ``compose.yaml`` that ``docker compose up`` uses, so the two can never
list different services. For each service it takes ``command`` and ``environment``, rewrites only
the bus endpoints to loopback (``EGOSTEER_ZENOH_*``), and starts it with a log file of its own.
Services marked ``x-egosteer: {local: false}`` (e.g. the GPU trainer) are skipped unless named
with ``--only``. A service that dies stops the stack with a clear message and a non-zero exit.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

REPO_ROOT = Path(__file__).resolve().parents[1]
COMPOSE_FILE = REPO_ROOT / "compose.yaml"
BUS_ENV = ("EGOSTEER_ZENOH_CONNECT", "EGOSTEER_ZENOH_LISTEN", "EGOSTEER_ZENOH_MODE")


@dataclass
class ServiceDef:
    name: str
    command: list[str]
    environment: dict[str, str]
    depends_on: list[str]
    local: bool = True
    replicas: int = 1
    ready: str = "alive"  # "alive": wait for its liveliness token; "none": do not wait
    ready_timeout_s: float = 60.0
    service_name: str = ""  # name of its liveliness token (egosteer run NAME)
    mounts: dict[str, str] = field(default_factory=dict)  # container path -> host path (bind mounts)
    oneshot: bool = False  # runs to completion before its dependents start (an init step)


#: Values the local stack gives compose variables (``${VAR:-default}``) unless the environment sets them.
LOCAL_DEFAULTS = {"EGOSTEER_HTTP_HOST": "127.0.0.1"}
_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::?-([^}]*))?\}")


def interpolate(text: str, env: dict[str, str] | None = None) -> str:
    """Compose-style ``${VAR}`` / ``${VAR:-default}`` substitution (what docker compose does)."""
    env = {**LOCAL_DEFAULTS, **os.environ, **(env or {})}
    return _VAR.sub(lambda m: env.get(m.group(1)) or (m.group(2) or ""), text)


def load_stack(path: Path = COMPOSE_FILE, env: dict[str, str] | None = None) -> dict[str, ServiceDef]:
    """Parse compose.yaml into service definitions (in dependency order); ``env`` adds variables."""
    doc = yaml.safe_load(interpolate(path.read_text(), env))
    out: dict[str, ServiceDef] = {}
    for name, svc in (doc.get("services") or {}).items():
        cmd = svc.get("command")
        if isinstance(cmd, str):
            cmd = cmd.split()
        if not cmd:
            raise ValueError(f"compose service {name!r} has no command")
        env = svc.get("environment") or {}
        if isinstance(env, list):
            env = dict(e.split("=", 1) for e in env)
        deps = svc.get("depends_on") or []
        if isinstance(deps, dict):
            deps = list(deps)
        x = svc.get("x-egosteer") or {}
        mounts = {}
        for v in svc.get("volumes") or []:
            src, dst = (v.get("source"), v.get("target")) if isinstance(v, dict) else (v.split(":")[0], v.split(":")[1])
            if src and (src.startswith(".") or src.startswith("/")):  # bind mounts only, not named volumes
                mounts[dst] = str((path.parent / src).resolve())
        replicas = int(((svc.get("deploy") or {}).get("replicas")) or 1)
        out[name] = ServiceDef(
            name=name, command=[str(c) for c in cmd], environment={k: str(v) for k, v in env.items()},
            depends_on=list(deps), local=bool(x.get("local", True)), replicas=replicas,
            ready=str(x.get("ready", "alive")), ready_timeout_s=float(x.get("ready_timeout_s", 60)),
            service_name=str(x.get("service", name)), mounts=mounts, oneshot=bool(x.get("oneshot", False)),
        )
    return _toposort(out)


def _toposort(services: dict[str, ServiceDef]) -> dict[str, ServiceDef]:
    order: list[str] = []
    seen: set[str] = set()

    def visit(n: str, stack: tuple[str, ...] = ()) -> None:
        if n in stack:
            raise ValueError(f"dependency cycle: {' -> '.join(stack + (n,))}")
        if n in seen:
            return
        if n not in services:
            raise ValueError(f"{stack[-1] if stack else '?'} depends on unknown service {n!r}")
        for d in services[n].depends_on:
            visit(d, stack + (n,))
        seen.add(n)
        order.append(n)

    for n in services:
        visit(n)
    return {n: services[n] for n in order}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.05)
    return False


@dataclass
class Proc:
    name: str
    replica: int
    popen: subprocess.Popen
    log_path: Path

    @property
    def label(self) -> str:
        return self.name if self.replica == 0 else f"{self.name}.{self.replica}"


@dataclass
class Stack:
    """A running local stack. Use as a context manager or call :meth:`stop`."""

    services: dict[str, ServiceDef]
    port: int
    log_dir: Path
    robot_id: str = "sim0"
    procs: list[Proc] = field(default_factory=list)
    extra_env: dict[str, str] = field(default_factory=dict)

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    @staticmethod
    def _host_path(svc: ServiceDef, value: str) -> str:
        """Map container paths of bind mounts to the host: ``/checkpoints/x`` and ``key=/checkpoints/x``."""
        head, sep, tail = value.partition("=") if "=" in value and not value.startswith("/") else ("", "", value)
        for dst, src in svc.mounts.items():
            if tail == dst or tail.startswith(dst.rstrip("/") + "/"):
                return head + sep + src + tail[len(dst):]
        return value

    def _env(self, svc: ServiceDef) -> dict[str, str]:
        env = dict(os.environ)
        env.update({k: self._host_path(svc, v) for k, v in svc.environment.items() if k not in BUS_ENV})
        env.update(self.extra_env)
        env["EGOSTEER_ROBOT_ID"] = self.robot_id
        env["PYTHONUNBUFFERED"] = "1"
        if svc.environment.get("EGOSTEER_ZENOH_MODE") == "router":
            env["EGOSTEER_ZENOH_MODE"] = "router"
            env["EGOSTEER_ZENOH_LISTEN"] = self.endpoint
            env.pop("EGOSTEER_ZENOH_CONNECT", None)
        else:
            env["EGOSTEER_ZENOH_MODE"] = "client"
            env["EGOSTEER_ZENOH_CONNECT"] = self.endpoint
            env.pop("EGOSTEER_ZENOH_LISTEN", None)
        return env

    def _command(self, svc: ServiceDef) -> list[str]:
        cmd = [self._host_path(svc, c) for c in svc.command]
        if cmd and cmd[0] == "egosteer":
            # Run the console script of *this* interpreter's environment.
            cmd = [sys.executable, "-m", "services.cli", *cmd[1:]]
        return cmd

    def start(self, say=print) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        from shared.bus.config import BusConfig
        from shared.bus.node import Node

        watcher: Node | None = None
        try:
            for svc in self.services.values():
                for r in range(svc.replicas):
                    log_path = self.log_dir / (f"{svc.name}.log" if r == 0 else f"{svc.name}.{r}.log")
                    fh = open(log_path, "ab", buffering=0)
                    p = subprocess.Popen(self._command(svc), env=self._env(svc), stdout=fh, stderr=subprocess.STDOUT,
                                         cwd=REPO_ROOT, start_new_session=True)
                    fh.close()
                    self.procs.append(Proc(svc.name, r, p, log_path))
                    say(f"[up] started {svc.name}{'' if r == 0 else f'.{r}'} (pid {p.pid}), log {log_path}")
                if svc.oneshot:
                    p = self.procs.pop()
                    try:
                        rc = p.popen.wait(svc.ready_timeout_s)
                    except subprocess.TimeoutExpired:
                        p.popen.kill()
                        raise RuntimeError(f"{svc.name} did not finish within {svc.ready_timeout_s:.0f}s; see {p.log_path}")
                    if rc != 0:
                        raise ServiceDied(svc.name, rc, p.log_path, p.log_path.read_text(errors="replace")[-2000:])
                    say(f"[up] {svc.name} done")
                elif svc.environment.get("EGOSTEER_ZENOH_MODE") == "router":
                    if not wait_port(self.port, 15):
                        raise RuntimeError(f"router did not open {self.endpoint}; see {self.log_dir / (svc.name + '.log')}")
                    watcher = Node("launcher", BusConfig(connect=(self.endpoint,), robot_id=self.robot_id, shm=False))
                elif svc.ready == "alive" and watcher is not None:
                    deadline = time.monotonic() + svc.ready_timeout_s
                    while True:
                        self.check()
                        alive = [s for s, _ in watcher.alive_services(timeout=0.5) if s == svc.service_name]
                        if len(alive) >= svc.replicas:
                            break
                        if time.monotonic() > deadline:
                            raise RuntimeError(f"{svc.name} did not come up within {svc.ready_timeout_s:.0f}s; see {self.log_dir}/{svc.name}.log")
                        time.sleep(0.2)
                    say(f"[up] {svc.name} is alive")
        finally:
            if watcher is not None:
                watcher.close()

    def check(self) -> None:
        """Raise if any process has exited, naming it and quoting the end of its log."""
        for p in self.procs:
            rc = p.popen.poll()
            if rc is not None:
                tail = ""
                try:
                    tail = "\n".join(p.log_path.read_text(errors="replace").splitlines()[-15:])
                except OSError:
                    pass
                raise ServiceDied(p.label, rc, p.log_path, tail)

    def stop(self, timeout: float = 10.0, say=print) -> None:
        """SIGTERM every process (reverse start order, router last), then SIGKILL stragglers."""
        for p in reversed(self.procs):
            if p.popen.poll() is None:
                try:
                    os.killpg(p.popen.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + timeout
        for p in reversed(self.procs):
            remaining = max(0.1, deadline - time.monotonic())
            try:
                p.popen.wait(remaining)
            except subprocess.TimeoutExpired:
                say(f"[up] {p.label} ignored SIGTERM; killing it")
                try:
                    os.killpg(p.popen.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.popen.wait()

    def __enter__(self) -> "Stack":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


class ServiceDied(RuntimeError):
    def __init__(self, name: str, rc: int, log_path: Path, tail: str):
        super().__init__(f"service {name} exited with code {rc}; last lines of {log_path}:\n{tail}")
        self.name, self.rc, self.log_path = name, rc, log_path


def select(services: dict[str, ServiceDef], only: list[str] | None, scale: dict[str, int] | None) -> dict[str, ServiceDef]:
    """Apply ``--only`` (plus the dependencies of what is named) and ``--scale``."""
    if only:
        unknown = [n for n in only if n not in services]
        if unknown:
            raise ValueError(f"unknown service(s) {unknown}; the stack has: {', '.join(services)}")
        wanted: set[str] = set()

        def add(n: str) -> None:
            if n not in wanted:
                wanted.add(n)
                for d in services[n].depends_on:
                    add(d)

        for n in only:
            add(n)
        chosen = {n: s for n, s in services.items() if n in wanted}
    else:
        chosen = {n: s for n, s in services.items() if s.local}
    for n, k in (scale or {}).items():
        if n not in chosen:
            raise ValueError(f"cannot scale {n!r}: not in the selected stack")
        chosen[n].replicas = int(k)
    return chosen


def make_stack(only: list[str] | None = None, scale: dict[str, int] | None = None, port: int | None = None,
               log_dir: Path | None = None, robot_id: str = "sim0", compose: Path = COMPOSE_FILE,
               extra_env: dict[str, str] | None = None) -> Stack:
    services = select(load_stack(compose, extra_env), only, scale)
    log_dir = log_dir or REPO_ROOT / "runs" / time.strftime("%Y%m%d-%H%M%S") / "logs"
    return Stack(services=services, port=port or free_port(), log_dir=log_dir, robot_id=robot_id, extra_env=extra_env or {})


def run_forever(stack: Stack, say=print) -> int:
    """Block until Ctrl-C/SIGTERM (exit 0) or a service dies (exit 1)."""
    stop = {"flag": False}

    def handler(*_: Any) -> None:
        stop["flag"] = True

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        stack.start(say)
        say(f"[up] stack running on {stack.endpoint} (robot {stack.robot_id}); logs in {stack.log_dir}; Ctrl-C to stop")
        say(f"[up] watch it: EGOSTEER_ZENOH_CONNECT={stack.endpoint} egosteer monitor")
        while not stop["flag"]:
            stack.check()
            time.sleep(0.2)
        say("[up] stopping")
        return 0
    except ServiceDied as e:
        say(f"[up] ERROR: {e}")
        return 1
    except RuntimeError as e:
        say(f"[up] ERROR: {e}")
        return 1
    finally:
        stack.stop(say=say)
        for s, h in old.items():
            signal.signal(s, h)
