"""Durable job store of the curation service: SQLite by default, PostgreSQL by URL.

Jobs are split into work units (one source video each). A unit is *leased* to one worker for
``lease_s`` seconds; heartbeats extend the lease. When a lease runs out (a worker died or hung)
the unit goes back to the queue, up to ``max_attempts`` leases, after which it fails with the
reason. All state changes are single SQL statements guarded by the expected current state, so a
late message from a worker that lost its lease changes nothing.

URLs: ``sqlite:///relative/or/absolute/path.db``, ``sqlite://:memory:``, ``postgresql://user@host/db``
(PostgreSQL needs the ``psycopg`` package, version 3).

The two back-ends run the same SQL (``?`` placeholders become ``%s`` for psycopg); where they
differ: times are ``DOUBLE PRECISION`` (PostgreSQL's ``REAL`` is 4 bytes, which rounds a Unix time
to minutes and breaks every lease), multi-statement changes run in an explicit transaction
(``BEGIN IMMEDIATE`` on SQLite), and on PostgreSQL a lease is one ``UPDATE ... WHERE unit_id =
(SELECT ... FOR UPDATE SKIP LOCKED) RETURNING``, so several coordinators on one database never
hand out a unit twice. A PostgreSQL connection that dropped (server restart) is reopened once
before a statement that runs outside a transaction.
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Iterator

SCHEMA = [
    """CREATE TABLE IF NOT EXISTS jobs (
        job_id TEXT PRIMARY KEY, dataset TEXT NOT NULL, quality DOUBLE PRECISION NOT NULL, sources TEXT NOT NULL,
        options TEXT NOT NULL, out_dir TEXT NOT NULL, state TEXT NOT NULL, error TEXT NOT NULL DEFAULT '',
        report TEXT, created DOUBLE PRECISION NOT NULL, updated DOUBLE PRECISION NOT NULL)""",
    """CREATE TABLE IF NOT EXISTS units (
        unit_id TEXT PRIMARY KEY, job_id TEXT NOT NULL, idx INTEGER NOT NULL, source TEXT NOT NULL,
        start_frame INTEGER NOT NULL DEFAULT 0, n_frames INTEGER,
        state TEXT NOT NULL, attempts INTEGER NOT NULL DEFAULT 0, worker_id TEXT NOT NULL DEFAULT '',
        lease_expires DOUBLE PRECISION NOT NULL DEFAULT 0, frames_done INTEGER NOT NULL DEFAULT 0,
        frames_total INTEGER NOT NULL DEFAULT 0, stage TEXT NOT NULL DEFAULT 'queued',
        error TEXT NOT NULL DEFAULT '', result TEXT, updated DOUBLE PRECISION NOT NULL)""",
    "CREATE INDEX IF NOT EXISTS units_by_state ON units (state, job_id, idx)",
]

JOB_STATES = ("queued", "running", "succeeded", "failed", "cancelled")
UNIT_STATES = ("queued", "leased", "done", "failed", "cancelled")


@dataclass
class Lease:
    unit_id: str
    job_id: str
    source: str
    attempts: int
    lease_expires: float
    start_frame: int = 0
    n_frames: int | None = None


class JobStore:
    def __init__(self, url: str = "sqlite:///curation-jobs.db") -> None:
        self.url = url
        self._lock = threading.RLock()
        if url.startswith("sqlite://"):
            path = url[len("sqlite://"):]
            # sqlite:///rel.db is relative, sqlite:////abs/path.db absolute (SQLAlchemy's convention)
            path = path[1:] if path.startswith("/") else path
            path = ":memory:" if path in ("", ":memory:") else path
            if path != ":memory:":
                os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
            self._conn = sqlite3.connect(path, check_same_thread=False, isolation_level=None, timeout=10.0)
            self._conn.execute("PRAGMA journal_mode=WAL")
            self._conn.execute("PRAGMA synchronous=NORMAL")
            self._pg = False
            self._psycopg = None
        elif url.startswith(("postgresql://", "postgres://")):
            try:
                import psycopg  # type: ignore[import-not-found]
            except ImportError as e:
                raise ImportError("a PostgreSQL job store needs the 'psycopg' package: pip install 'psycopg[binary]'") from e
            self._psycopg = psycopg
            self._conn = psycopg.connect(url, autocommit=True)
            self._pg = True
        else:
            raise ValueError(f"unsupported job store URL {url!r} (sqlite:///path.db or postgresql://...)")
        self._in_tx = False
        with self._lock:
            if self._pg:
                # CREATE ... IF NOT EXISTS races between processes on PostgreSQL; serialise it
                with self._tx():
                    self._x("SELECT pg_advisory_xact_lock(7470001)")
                    for stmt in SCHEMA:
                        self._x(stmt)
            else:
                for stmt in SCHEMA:
                    self._x(stmt)

    # ------------------------------------------------------------------ low level
    def _x(self, sql: str, args: tuple = ()) -> Any:
        if not self._pg:
            cur = self._conn.cursor()
            cur.execute(sql, args)
            return cur
        sql = sql.replace("?", "%s")
        if self._conn.closed and not self._in_tx:
            self._reconnect()
        try:
            cur = self._conn.cursor()
            cur.execute(sql, args)
            return cur
        except self._psycopg.OperationalError:
            # the server went away (restart, failover): reopen once, unless inside a transaction,
            # whose earlier statements are lost with the old connection
            if self._in_tx or not self._conn.closed:
                raise
            self._reconnect()
            cur = self._conn.cursor()
            cur.execute(sql, args)
            return cur

    def _reconnect(self) -> None:
        try:
            self._conn.close()
        except Exception:  # noqa: BLE001 - it is already broken
            pass
        self._conn = self._psycopg.connect(self.url, autocommit=True)

    @contextmanager
    def _tx(self) -> Iterator[None]:
        """One transaction (the caller holds ``_lock``): committed on success, rolled back on error."""
        if self._pg:
            if self._conn.closed:
                self._reconnect()
            self._in_tx = True
            try:
                with self._conn.transaction():
                    yield
            finally:
                self._in_tx = False
            return
        self._x("BEGIN IMMEDIATE")
        try:
            yield
        except BaseException:
            self._x("ROLLBACK")
            raise
        self._x("COMMIT")

    def _rows(self, sql: str, args: tuple = ()) -> list[dict]:
        cur = self._x(sql, args)
        cols = [d[0] for d in cur.description]
        return [dict(zip(cols, r)) for r in cur.fetchall()]

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    # ------------------------------------------------------------------ jobs
    def create_job(self, job_id: str, dataset: str, quality: float, sources: list[str], options: dict,
                   out_dir: str, units: list[tuple[str, int, int | None]] | None = None) -> None:
        """``units``: (source, start_frame, n_frames or None); default one unit per whole source."""
        units = units if units is not None else [(s, 0, None) for s in sources]
        now = time.time()
        with self._lock, self._tx():
            self._x("INSERT INTO jobs (job_id, dataset, quality, sources, options, out_dir, state, created, updated)"
                    " VALUES (?, ?, ?, ?, ?, ?, 'queued', ?, ?)",
                    (job_id, dataset, float(quality), json.dumps(sources), json.dumps(options), out_dir, now, now))
            for i, (src, start, n) in enumerate(units):
                self._x("INSERT INTO units (unit_id, job_id, idx, source, start_frame, n_frames, state, updated) "
                        "VALUES (?, ?, ?, ?, ?, ?, 'queued', ?)", (f"{job_id}-u{i:05d}", job_id, i, src, start, n, now))

    def _job_row(self, r: dict) -> dict:
        r = dict(r)
        r["sources"] = json.loads(r["sources"])
        r["options"] = json.loads(r["options"])
        r["report"] = json.loads(r["report"]) if r.get("report") else None
        return r

    def get_job(self, job_id: str) -> dict | None:
        with self._lock:
            rows = self._rows("SELECT * FROM jobs WHERE job_id = ?", (job_id,))
        return self._job_row(rows[0]) if rows else None

    def list_jobs(self, limit: int = 100) -> list[dict]:
        with self._lock:
            rows = self._rows("SELECT * FROM jobs ORDER BY created DESC LIMIT ?", (limit,))
        return [self._job_row(r) for r in rows]

    def units(self, job_id: str) -> list[dict]:
        with self._lock:
            rows = self._rows("SELECT * FROM units WHERE job_id = ? ORDER BY idx", (job_id,))
        for r in rows:
            r["result"] = json.loads(r["result"]) if r.get("result") else None
        return rows

    def set_job(self, job_id: str, state: str, error: str = "", report: dict | None = None,
                only_from: tuple[str, ...] = ("queued", "running")) -> bool:
        assert state in JOB_STATES
        q = ",".join("?" * len(only_from))
        with self._lock:
            cur = self._x(f"UPDATE jobs SET state = ?, error = ?, report = COALESCE(?, report), updated = ? "
                          f"WHERE job_id = ? AND state IN ({q})",
                          (state, error, json.dumps(report, default=str) if report is not None else None, time.time(),
                           job_id, *only_from))
            return cur.rowcount == 1

    def cancel(self, job_id: str) -> bool:
        with self._lock, self._tx():
            ok = self.set_job(job_id, "cancelled", "cancelled by request")
            if ok:
                self._x("UPDATE units SET state = 'cancelled', updated = ? WHERE job_id = ? AND state IN ('queued', 'leased')",
                        (time.time(), job_id))
            return ok

    # ------------------------------------------------------------------ leases
    def lease(self, worker_id: str, lease_s: float) -> Lease | None:
        """Give the oldest queued unit of a live job to ``worker_id``."""
        now = time.time()
        pick = ("SELECT u.unit_id FROM units u JOIN jobs j ON j.job_id = u.job_id "
                "WHERE u.state = 'queued' AND j.state IN ('queued', 'running') ORDER BY j.created, u.idx LIMIT 1")
        sets = ("SET state = 'leased', worker_id = ?, lease_expires = ?, attempts = attempts + 1, "
                "stage = 'leased', frames_done = 0, updated = ?")
        with self._lock, self._tx():
            if self._pg:
                # one statement: concurrent coordinators skip each other's locked rows
                rows = self._rows(f"UPDATE units {sets} WHERE state = 'queued' AND unit_id = "
                                  f"({pick} FOR UPDATE OF u SKIP LOCKED) RETURNING *", (worker_id, now + lease_s, now))
            else:  # BEGIN IMMEDIATE holds the database's write lock from the pick to the update
                got = self._rows(pick)
                if not got:
                    return None
                self._x(f"UPDATE units {sets} WHERE unit_id = ? AND state = 'queued'",
                        (worker_id, now + lease_s, now, got[0]["unit_id"]))
                rows = self._rows("SELECT * FROM units WHERE unit_id = ?", (got[0]["unit_id"],))
            if not rows:
                return None
            r = rows[0]
            self._x("UPDATE jobs SET state = 'running', updated = ? WHERE job_id = ? AND state = 'queued'", (now, r["job_id"]))
        return Lease(r["unit_id"], r["job_id"], r["source"], int(r["attempts"]), float(r["lease_expires"]),
                     int(r["start_frame"]), r["n_frames"])

    def heartbeat(self, unit_id: str, worker_id: str, lease_s: float, frames_done: int = 0, frames_total: int = 0,
                  stage: str = "") -> bool:
        """Extend the lease; False when the worker no longer holds it (expired, cancelled, taken)."""
        now = time.time()
        with self._lock:
            cur = self._x("UPDATE units SET lease_expires = ?, frames_done = ?, frames_total = ?, "
                          "stage = CASE WHEN ? = '' THEN stage ELSE ? END, updated = ? "
                          "WHERE unit_id = ? AND worker_id = ? AND state = 'leased'",
                          (now + lease_s, frames_done, frames_total, stage, stage, now, unit_id, worker_id))
            return cur.rowcount == 1

    def complete(self, unit_id: str, worker_id: str, result: dict) -> bool:
        with self._lock:
            cur = self._x("UPDATE units SET state = 'done', stage = 'done', result = ?, updated = ? "
                          "WHERE unit_id = ? AND worker_id = ? AND state = 'leased'",
                          (json.dumps(result, default=str), time.time(), unit_id, worker_id))
            return cur.rowcount == 1

    def release(self, unit_id: str, worker_id: str) -> bool:
        """A worker shutting down hands its unit back without using up an attempt."""
        with self._lock:
            cur = self._x("UPDATE units SET state = 'queued', stage = 'queued', worker_id = '', "
                          "attempts = attempts - 1, updated = ? WHERE unit_id = ? AND worker_id = ? AND state = 'leased'",
                          (time.time(), unit_id, worker_id))
            return cur.rowcount == 1

    def fail(self, unit_id: str, worker_id: str, error: str, max_attempts: int, retry: bool = True) -> str | None:
        """A worker reports a failure: requeue (while attempts remain and ``retry``) or fail the unit."""
        with self._lock, self._tx():
            rows = self._rows("SELECT attempts FROM units WHERE unit_id = ? AND worker_id = ? AND state = 'leased'",
                              (unit_id, worker_id))
            if not rows:
                return None
            new = "queued" if retry and rows[0]["attempts"] < max_attempts else "failed"
            cur = self._x("UPDATE units SET state = ?, stage = ?, error = ?, worker_id = '', updated = ? "
                          "WHERE unit_id = ? AND worker_id = ? AND state = 'leased'",
                          (new, new, error[:2000], time.time(), unit_id, worker_id))
            return new if cur.rowcount == 1 else None

    def expire(self, max_attempts: int) -> list[tuple[str, str]]:
        """Leases past their deadline: back to the queue, or failed after ``max_attempts``."""
        now = time.time()
        out = []
        with self._lock:
            for r in self._rows("SELECT unit_id, attempts, worker_id FROM units WHERE state = 'leased' AND lease_expires < ?", (now,)):
                new = "queued" if r["attempts"] < max_attempts else "failed"
                err = f"lease expired on worker {r['worker_id']} (attempt {r['attempts']} of {max_attempts})"
                cur = self._x("UPDATE units SET state = ?, stage = ?, error = ?, worker_id = '', updated = ? "
                              "WHERE unit_id = ? AND state = 'leased' AND lease_expires < ?",
                              (new, new, err, now, r["unit_id"], now))
                if cur.rowcount == 1:
                    out.append((r["unit_id"], new))
        return out

    def jobs_ready_to_finalize(self) -> list[str]:
        """Running jobs whose every unit is done or failed."""
        with self._lock:
            rows = self._rows("SELECT j.job_id FROM jobs j WHERE j.state = 'running' AND NOT EXISTS "
                              "(SELECT 1 FROM units u WHERE u.job_id = j.job_id AND u.state IN ('queued', 'leased'))")
        return [r["job_id"] for r in rows]

    def progress(self, job_id: str) -> dict:
        with self._lock:
            rows = self._rows("SELECT state, COUNT(*) AS n, SUM(frames_done) AS fd, SUM(frames_total) AS ft "
                              "FROM units WHERE job_id = ? GROUP BY state", (job_id,))
        by = {r["state"]: int(r["n"]) for r in rows}
        fd = sum(int(r["fd"] or 0) for r in rows)
        ft = sum(int(r["ft"] or 0) for r in rows)
        n = sum(by.values())
        return {"units": by, "units_total": n, "units_finished": by.get("done", 0) + by.get("failed", 0),
                "frames_done": fd, "frames_total": ft}
