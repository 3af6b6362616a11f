"""Curation fixtures: the real clips (skipped when ../shared is absent), a per-session cache, and a
throwaway PostgreSQL server for the job store (skipped when its binaries are not installed)."""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import uuid
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
CLIPS = REPO.parent / "shared" / "data" / "egocentric"


def clip_path(name: str) -> Path:
    p = CLIPS / name
    if not p.is_file():
        pytest.skip(f"real clip {name} not found under ../shared/data/egocentric/ (a fresh clone has no ../shared)")
    return p


class _Cache:
    def __init__(self) -> None:
        self.results: dict = {}
        self.comps = None

    def curate(self, name: str, use_native: bool = False, **kw):
        from services.curation.pipeline import Components, PipelineConfig, curate_clip

        key = (name, use_native, tuple(sorted(kw.items())))
        if key not in self.results:
            if self.comps is None:
                self.comps = Components()
            cfg = PipelineConfig(dataset="test", use_native=use_native, **kw)
            self.results[key] = curate_clip(str(clip_path(name)), cfg, self.comps, encode_rgb=False)
        return self.results[key]


@pytest.fixture(scope="session")
def clip_cache() -> _Cache:
    return _Cache()


# ----------------------------------------------------------------------------- PostgreSQL
def pg_binaries() -> tuple[str, str] | None:
    """(initdb, pg_ctl): from PATH, else Debian's /usr/lib/postgresql/<version>/bin (not on PATH)."""
    initdb, pg_ctl = shutil.which("initdb"), shutil.which("pg_ctl")
    if initdb and pg_ctl:
        return initdb, pg_ctl
    dirs = sorted(glob.glob("/usr/lib/postgresql/*/bin"), key=lambda d: int(d.split("/")[-2]) if d.split("/")[-2].isdigit() else 0,
                  reverse=True)
    for d in dirs:
        i, c = os.path.join(d, "initdb"), os.path.join(d, "pg_ctl")
        if os.access(i, os.X_OK) and os.access(c, os.X_OK):
            return i, c
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PgServer:
    """A PostgreSQL cluster in a temporary folder: initdb, ``pg_ctl start`` on a free loopback port
    (``listen_addresses=127.0.0.1``, its unix socket in the same folder), ``pg_ctl stop`` at the end.

    PostgreSQL refuses to run as root; as root the cluster belongs to the ``postgres`` user (the
    Debian package creates it) or ``nobody``.
    """

    def __init__(self, initdb: str, pg_ctl: str) -> None:
        self.initdb, self.pg_ctl = initdb, pg_ctl
        self.dir = tempfile.mkdtemp(prefix="egosteer-pg-")
        self.data = os.path.join(self.dir, "data")
        self.log = os.path.join(self.dir, "server.log")
        self.user = None
        if os.geteuid() == 0:
            for name in ("postgres", "nobody"):
                try:
                    pw = pwd.getpwnam(name)
                except KeyError:
                    continue
                self.user = pw
                break
            if self.user is None:
                raise RuntimeError("running as root and neither a 'postgres' nor a 'nobody' user exists")
            os.chown(self.dir, self.user.pw_uid, self.user.pw_gid)
        self.port = 0

    def _run(self, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
        kw = {}
        if self.user is not None:
            kw = {"user": self.user.pw_uid, "group": self.user.pw_gid, "extra_groups": []}
        env = {k: v for k, v in os.environ.items() if not k.startswith("PG")}
        env.update(LC_ALL="C", LANG="C")
        return subprocess.run(list(args), capture_output=True, text=True, timeout=timeout, env=env, cwd=self.dir, **kw)

    def start(self) -> None:
        r = self._run(self.initdb, "-D", self.data, "-U", "postgres", "--auth=trust", "-E", "UTF8", "--locale=C",
                      "--no-sync", "--no-instructions")
        if r.returncode != 0:
            raise RuntimeError(f"initdb failed:\n{r.stdout}\n{r.stderr}")
        last = ""
        for _ in range(5):  # a free port can be taken between the probe and the bind
            self.port = _free_port()
            r = self._pg_ctl_start()
            if r.returncode == 0:
                return
            last = f"{r.stdout}\n{r.stderr}\n{open(self.log).read()[-3000:] if os.path.exists(self.log) else ''}"
        raise RuntimeError(f"pg_ctl start failed:\n{last}")

    def _pg_ctl_start(self) -> subprocess.CompletedProcess:
        opts = (f"-c listen_addresses=127.0.0.1 -c port={self.port} -c unix_socket_directories={self.dir} "
                "-c fsync=off -c synchronous_commit=off -c full_page_writes=off -c max_connections=50")
        return self._run(self.pg_ctl, "-D", self.data, "-l", self.log, "-o", opts, "-w", "-t", "60", "start", timeout=90)

    def stop(self) -> None:
        if os.path.exists(os.path.join(self.data, "postmaster.pid")):
            self._run(self.pg_ctl, "-D", self.data, "-m", "fast", "-w", "stop", timeout=60)

    def restart(self) -> None:
        """Stop and start on the same port: clients' connections drop, the data stays."""
        self._run(self.pg_ctl, "-D", self.data, "-m", "fast", "-w", "stop", timeout=60)
        r = self._pg_ctl_start()
        if r.returncode != 0:
            raise RuntimeError(f"pg_ctl restart failed:\n{r.stdout}\n{r.stderr}")

    def url(self, db: str = "postgres") -> str:
        return f"postgresql://postgres@127.0.0.1:{self.port}/{db}"

    def create_database(self) -> str:
        import psycopg

        name = "t_" + uuid.uuid4().hex[:12]
        with psycopg.connect(self.url(), autocommit=True) as c:
            c.execute(f"CREATE DATABASE {name}")
        return self.url(name)

    def cleanup(self) -> None:
        self.stop()
        shutil.rmtree(self.dir, ignore_errors=True)


@pytest.fixture(scope="session")
def pg_server():
    """One throwaway PostgreSQL server for the session; each test takes its own database."""
    bins = pg_binaries()
    if bins is None:
        pytest.skip("PostgreSQL server binaries not found (initdb, pg_ctl on PATH or in /usr/lib/postgresql/*/bin): "
                    "install them, e.g. apt-get install postgresql, to run the PostgreSQL job-store tests")
    pytest.importorskip("psycopg", reason="the PostgreSQL job store needs psycopg: pip install 'psycopg[binary]'")
    srv = PgServer(*bins)
    try:
        srv.start()
    except Exception:
        srv.cleanup()
        raise
    yield srv
    srv.cleanup()


@pytest.fixture()
def pg_url(pg_server) -> str:
    """A fresh, empty database on the session's PostgreSQL server."""
    return pg_server.create_database()
