"""Shared fixtures: a real Zenoh router on loopback, isolated namespaces, service processes."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
EGOCENTRIC = SHARED / "data" / "egocentric"


from services.launcher import free_port, wait_port  # noqa: E402  (one implementation)


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"../shared is absent ({SHARED}); it holds the paper, schemas and test clips")
    return SHARED


@pytest.fixture(scope="session")
def egocentric_dir() -> Path:
    if not (EGOCENTRIC / "MANIFEST.md").is_file():
        pytest.skip(f"real egocentric clips not found at {EGOCENTRIC} (a fresh clone has no ../shared)")
    return EGOCENTRIC


def service_env(endpoint: str, robot_id: str, mode: str = "client") -> dict[str, str]:
    env = dict(os.environ)
    env.update({"EGOSTEER_ZENOH_MODE": mode, "EGOSTEER_ROBOT_ID": robot_id, "PYTHONUNBUFFERED": "1"})
    if mode == "router":
        env["EGOSTEER_ZENOH_LISTEN"] = endpoint
        env.pop("EGOSTEER_ZENOH_CONNECT", None)
    else:
        env["EGOSTEER_ZENOH_CONNECT"] = endpoint
        env.pop("EGOSTEER_ZENOH_LISTEN", None)
    return env


@pytest.fixture(scope="session")
def router(tmp_path_factory):
    """A real router process (``egosteer router``) on a free loopback port; yields its endpoint."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    log = tmp_path_factory.mktemp("router") / "router.log"
    with open(log, "wb") as fh:
        p = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", endpoint],
                             env=service_env(endpoint, "test"), stdout=fh, stderr=subprocess.STDOUT, cwd=REPO)
    if not wait_port(port):
        p.kill()
        pytest.fail(f"router did not start: {log.read_text()}")
    yield endpoint
    p.terminate()
    p.wait(10)


@pytest.fixture
def robot_id() -> str:
    """A fresh namespace per test so tests sharing the router never see each other's traffic."""
    return "t" + uuid.uuid4().hex[:10]


@pytest.fixture
def bus_cfg(router, robot_id):
    from shared.bus.config import BusConfig

    return BusConfig(connect=(router,), robot_id=robot_id)


@pytest.fixture
def node(bus_cfg):
    from shared.bus.node import Node

    n = Node("test", bus_cfg)
    yield n
    n.close()


@contextlib.contextmanager
def spawn_service(name: str, endpoint: str, robot_id: str, opts: dict[str, str] | None = None, ready_timeout: float = 60.0,
                  log_dir: Path | None = None):
    """Run ``egosteer run NAME`` as a real process; wait for its liveliness token; stop with SIGTERM."""
    from shared.bus.config import BusConfig
    from shared.bus.node import Node

    args = [sys.executable, "-m", "services.cli", "run", name]
    for k, v in (opts or {}).items():
        args += ["--set", f"{k}={v}"]
    log_path = (log_dir or Path(os.environ.get("TMPDIR", "/tmp"))) / f"{name}-{robot_id}.log"
    fh = open(log_path, "wb")
    p = subprocess.Popen(args, env=service_env(endpoint, robot_id), stdout=fh, stderr=subprocess.STDOUT, cwd=REPO)
    watcher = Node("watcher", BusConfig(connect=(endpoint,), robot_id=robot_id, shm=False))
    try:
        missing = watcher.wait_for([name], timeout=ready_timeout)
        if missing or p.poll() is not None:
            p.kill()
            pytest.fail(f"service {name} did not come up: {log_path.read_text()[-3000:]}")
        yield p, log_path
    finally:
        watcher.close()
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
        fh.close()


@pytest.fixture
def spawn(router, robot_id, tmp_path):
    """``with spawn("monitor") as (proc, log): ...`` runs a real service process on the test router."""

    def _spawn(name: str, opts: dict[str, str] | None = None, ready_timeout: float = 60.0):
        return spawn_service(name, router, robot_id, opts, ready_timeout, tmp_path)

    return _spawn
