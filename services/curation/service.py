"""Curation job service: a FastAPI app for users and a Zenoh queryable for workers.

Users (HTTP, bearer token): submit a job (sources, dataset, quality score, options), list, inspect,
cancel, fetch the report. Sources must resolve (symlinks included) inside the configured roots.
Workers (Zenoh ``rpc/curation-api``): ``lease`` a unit, ``heartbeat`` while working (the reply
says whether they still hold it), ``complete`` or ``fail`` it, ``release`` it on shutdown. A
reaper expires silent leases (requeue, then fail after ``max_attempts``) and finalizes jobs whose
units are all finished: the dataset-wise post-filter, then the final shards and report.

Workers and the API share the output filesystem: a unit's staging shard is written by the worker
atomically under ``<out_root>/<job_id>/.staging/<unit_id>.tar``; a retried unit rewrites the same
name and finalize deduplicates by episode key, so nothing is lost or duplicated.

Run: ``python -m services.curation.service api --set roots=/data --set out_root=/out --set tokens=...``
(the lead registers ``curation-api`` and ``curation-worker`` for ``egosteer run``).
"""

from __future__ import annotations

import os
import re
import secrets
import threading
import time
import uuid
from typing import Any

from fastapi import Depends, FastAPI, HTTPException, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ConfigDict, Field, field_validator

from services.curation.jobstore import JobStore

VIDEO_EXT = (".mp4", ".mov", ".mkv", ".avi", ".webm")
ENV_TOKENS = "EGOSTEER_CURATION_TOKENS"


class JobOptions(BaseModel):
    """Per-job pipeline options (everything else keeps the paper's defaults)."""

    model_config = ConfigDict(extra="forbid")
    work_long_side: int = Field(960, ge=160, le=3840)
    max_frames: int | None = Field(None, ge=1)
    min_area: float | None = Field(None, gt=0, lt=1, description="hand-box area bound calibrated for this dataset")
    min_hands: int | None = Field(None, ge=1, le=4)
    use_native: bool = True
    hfov_deg: float | None = Field(None, gt=10, lt=179)
    instructions: list[str] | None = Field(None, max_length=16)
    label_endpoint: str | None = Field(None, pattern=r"^https?://", max_length=512)
    label_model: str | None = Field(None, max_length=128)
    unit_frames: int = Field(9000, ge=30, description="long videos are split into work units of this many frames")


class JobRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    sources: list[str] = Field(min_length=1, max_length=100_000)
    dataset: str = Field(pattern=r"^[A-Za-z0-9_\-]{1,64}$")
    quality: float = Field(5.0, ge=1, le=10, description="the dataset's quality score, recorded with every episode")
    options: JobOptions = Field(default_factory=JobOptions)

    @field_validator("sources")
    @classmethod
    def _no_nul(cls, v: list[str]) -> list[str]:
        if any("\x00" in s or not s.strip() for s in v):
            raise ValueError("empty or NUL-containing source path")
        return v


class Settings(BaseModel):
    roots: list[str]
    out_root: str
    tokens: list[str]
    db: str = "sqlite:///runs/curation/jobs.db"
    lease_s: float = 30.0
    max_attempts: int = 3

    @field_validator("roots", "tokens", mode="before")
    @classmethod
    def _split(cls, v: Any) -> Any:
        return [x for x in v.split(",") if x] if isinstance(v, str) else v


class PathRefused(ValueError):
    def __init__(self, code: int, msg: str) -> None:
        super().__init__(msg)
        self.code = code


def resolve_sources(sources: list[str], roots: list[str]) -> list[str]:
    """Real paths of the videos named (folders expand), each inside one of ``roots``.

    Relative sources are taken relative to the first root. ``realpath`` resolves ``..`` and
    symlinks first, so neither can lead outside a root.
    """
    rroots = [os.path.realpath(r) for r in roots]
    out: list[str] = []

    def inside(p: str) -> bool:
        return any(os.path.commonpath([p, r]) == r for r in rroots)

    for s in sources:
        p = os.path.realpath(s if os.path.isabs(s) else os.path.join(rroots[0], s))
        if not inside(p):
            raise PathRefused(403, f"source {s!r} is outside the allowed roots")
        if os.path.isdir(p):
            found = []
            for root, dirs, files in os.walk(p):
                dirs.sort()
                for f in sorted(files):
                    q = os.path.realpath(os.path.join(root, f))
                    if f.lower().endswith(VIDEO_EXT) and inside(q) and os.path.isfile(q):
                        found.append(q)
            if not found:
                raise PathRefused(400, f"source folder {s!r} holds no video files")
            out += found
        elif os.path.isfile(p):
            out.append(p)
        else:
            raise PathRefused(400, f"source {s!r} does not exist")
    return list(dict.fromkeys(out))


def split_units(files: list[str], unit_frames: int, max_frames: int | None) -> list[tuple[str, int, int | None]]:
    """Work units: whole short videos, long ones in ``unit_frames`` pieces (memory and parallelism).

    A segment that crosses a unit boundary is cut there; with 5-minute units that costs little.
    Unreadable files stay one unit each so the worker reports why.
    """
    import cv2

    out: list[tuple[str, int, int | None]] = []
    for f in files:
        if max_frames:
            out.append((f, 0, max_frames))
            continue
        cap = cv2.VideoCapture(f)
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
        cap.release()
        if n <= unit_frames * 1.5:
            out.append((f, 0, None))
            continue
        starts = list(range(0, n, unit_frames))
        if n - starts[-1] < unit_frames // 2 and len(starts) > 1:  # fold a short tail into the last unit
            starts.pop()
        for i, a in enumerate(starts):
            out.append((f, a, (starts[i + 1] - a) if i + 1 < len(starts) else None))
    return out


def make_app(store: JobStore, settings: Settings) -> FastAPI:
    app = FastAPI(title="EgoSteer curation (EgoSmith)", version="1",
                  description="Curate egocentric videos into training episodes: jobs, progress, reports.")
    bearer = HTTPBearer(auto_error=False)

    def auth(cred: HTTPAuthorizationCredentials | None = Depends(bearer)) -> str:
        if cred is None or cred.scheme.lower() != "bearer" or not any(
                secrets.compare_digest(cred.credentials.encode(), t.encode()) for t in settings.tokens):
            raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing or invalid bearer token",
                                headers={"WWW-Authenticate": "Bearer"})
        return cred.credentials

    def view(job: dict, units: bool = False) -> dict:
        out = {k: job[k] for k in ("job_id", "dataset", "quality", "state", "error", "created", "updated", "options")}
        out["progress"] = store.progress(job["job_id"])
        out["n_sources"] = len(job["sources"])
        if units:
            out["units"] = [{k: u[k] for k in ("unit_id", "source", "start_frame", "n_frames", "state", "attempts", "worker_id", "stage",
                                                 "frames_done", "frames_total", "error")} for u in store.units(job["job_id"])]
        return out

    @app.get("/healthz")
    def healthz() -> dict:
        return {"ok": True}

    @app.post("/v1/jobs", status_code=201)
    def submit(req: JobRequest, _: str = Depends(auth)) -> dict:
        try:
            files = resolve_sources(req.sources, settings.roots)
        except PathRefused as e:
            raise HTTPException(e.code, str(e)) from None
        job_id = time.strftime("%Y%m%d-%H%M%S") + "-" + uuid.uuid4().hex[:8]
        out_dir = os.path.join(os.path.realpath(settings.out_root), job_id)
        store.create_job(job_id, req.dataset, req.quality, files, req.options.model_dump(), out_dir,
                         split_units(files, req.options.unit_frames, req.options.max_frames))
        return view(store.get_job(job_id) or {}, units=False)

    @app.get("/v1/jobs")
    def list_jobs(limit: int = 100, _: str = Depends(auth)) -> list[dict]:
        return [view(j) for j in store.list_jobs(min(max(limit, 1), 1000))]

    def get_or_404(job_id: str) -> dict:
        job = store.get_job(job_id)
        if job is None:
            raise HTTPException(404, f"no job {job_id!r}")
        return job

    @app.get("/v1/jobs/{job_id}")
    def inspect(job_id: str, _: str = Depends(auth)) -> dict:
        return view(get_or_404(job_id), units=True)

    @app.post("/v1/jobs/{job_id}/cancel")
    def cancel(job_id: str, _: str = Depends(auth)) -> dict:
        job = get_or_404(job_id)
        if not store.cancel(job_id):
            raise HTTPException(409, f"job {job_id} is already {job['state']}")
        return view(get_or_404(job_id))

    @app.get("/v1/jobs/{job_id}/report")
    def report(job_id: str, _: str = Depends(auth)) -> dict:
        job = get_or_404(job_id)
        if job["report"] is None:
            raise HTTPException(409, f"job {job_id} is {job['state']}; its report is written when it finishes")
        return job["report"]

    return app


# ----------------------------------------------------------------------------- the job logic
class Coordinator:
    """Leases, heartbeats, expiry and finalize, independent of the transport (tests call it directly)."""

    def __init__(self, store: JobStore, settings: Settings, publish=None) -> None:
        self.store = store
        self.settings = settings
        self.publish = publish or (lambda **kw: None)
        self.finalized: list[str] = []

    def lease(self, p: dict) -> dict:
        worker = str(p.get("worker_id", ""))[:128]
        if not worker:
            return {"unit": None, "error": "worker_id required"}
        ls = self.store.lease(worker, self.settings.lease_s)
        if ls is None:
            return {"unit": None}
        job = self.store.get_job(ls.job_id) or {}
        self.publish(job_id=ls.job_id, unit_id=ls.unit_id, worker_id=worker, stage="queued",
                     message=f"leased (attempt {ls.attempts})")
        return {"unit": {"unit_id": ls.unit_id, "job_id": ls.job_id, "source": ls.source, "attempt": ls.attempts,
                         "start_frame": ls.start_frame, "n_frames": ls.n_frames,
                         "lease_s": self.settings.lease_s, "dataset": job.get("dataset"), "quality": job.get("quality"),
                         "options": job.get("options", {}), "staging_dir": os.path.join(job.get("out_dir", ""), ".staging")}}

    def heartbeat(self, p: dict) -> dict:
        ok = self.store.heartbeat(str(p.get("unit_id")), str(p.get("worker_id")), self.settings.lease_s,
                                  int(p.get("frames_done", 0)), int(p.get("frames_total", 0)), str(p.get("stage", "")))
        return {"held": ok}

    def complete(self, p: dict) -> dict:
        ok = self.store.complete(str(p.get("unit_id")), str(p.get("worker_id")), dict(p.get("result") or {}))
        return {"accepted": ok}

    def fail(self, p: dict) -> dict:
        new = self.store.fail(str(p.get("unit_id")), str(p.get("worker_id")), str(p.get("error", ""))[:2000],
                              self.settings.max_attempts, bool(p.get("retry", True)))
        return {"state": new}

    def release(self, p: dict) -> dict:
        """A worker shutting down hands its unit back without using up an attempt."""
        return {"released": self.store.release(str(p.get("unit_id")), str(p.get("worker_id")))}

    def tick(self) -> None:
        for uid, new in self.store.expire(self.settings.max_attempts):
            self.publish(job_id=uid.rsplit("-u", 1)[0], unit_id=uid, stage="failed" if new == "failed" else "queued",
                         message=f"lease expired; unit {new}")
        for job_id in self.store.jobs_ready_to_finalize():
            self.finalize(job_id)

    def finalize(self, job_id: str) -> None:
        from services.curation.pipeline import PipelineConfig, finalize

        job = self.store.get_job(job_id)
        if job is None:
            return
        units = self.store.units(job_id)
        failed = [{"unit_id": u["unit_id"], "source": u["source"], "error": u["error"], "attempts": u["attempts"]}
                  for u in units if u["state"] == "failed"]
        staging = os.path.join(job["out_dir"], ".staging")
        os.makedirs(staging, exist_ok=True)
        try:
            rep = finalize(staging, job["out_dir"], PipelineConfig(dataset=job["dataset"]))
        except Exception as e:  # noqa: BLE001 - the job fails with the reason, the service keeps serving
            self.store.set_job(job_id, "failed", f"finalize failed: {type(e).__name__}: {e}", only_from=("running",))
            self.publish(job_id=job_id, stage="failed", message=str(e)[:1000])
            return
        rep["failed_units"] = failed
        rep["job"] = {"job_id": job_id, "dataset": job["dataset"], "quality": job["quality"], "out_dir": job["out_dir"]}
        all_failed = bool(units) and len(failed) == len(units)
        self.store.set_job(job_id, "failed" if all_failed else "succeeded",
                           "every unit failed" if all_failed else "", rep, only_from=("running",))
        self.finalized.append(job_id)
        self.publish(job_id=job_id, stage="failed" if all_failed else "done", episodes_kept=int(rep.get("episodes", 0)),
                     message=f"{rep.get('episodes', 0)} episodes, {len(failed)} failed units")


# ----------------------------------------------------------------------------- the bus service
try:
    from shared.service import Service as _ServiceBase
except Exception:  # pragma: no cover - the library works without the bus layer
    _ServiceBase = object  # type: ignore[assignment,misc]


class CurationAPIService(_ServiceBase):  # type: ignore[misc,valid-type]
    """``curation-api``: HTTP for users, ``rpc/curation-api`` for workers, progress on ``curation/progress``.

    Options: roots (comma list), out_root, tokens (comma list; or env EGOSTEER_CURATION_TOKENS),
    db (sqlite:///... or postgresql://...), host (127.0.0.1), port (8088), lease_s (30), max_attempts (3).
    """

    name = "curation-api"

    def __init__(self, node, **options: Any) -> None:
        super().__init__(node, **options)
        tokens = options.get("tokens") or os.environ.get(ENV_TOKENS, "")
        self.settings = Settings(roots=options.get("roots") or [], out_root=options.get("out_root") or "runs/curation/out",
                                 tokens=tokens, db=options.get("db", "sqlite:///runs/curation/jobs.db"),
                                 lease_s=float(options.get("lease_s", 30)), max_attempts=int(options.get("max_attempts", 3)))
        if not self.settings.tokens:
            raise ValueError(f"no API tokens: pass tokens=... or set {ENV_TOKENS}")
        if not self.settings.roots:
            raise ValueError("no source roots: pass roots=/path[,/other]")
        self.host = str(options.get("host", "127.0.0.1"))
        self.port = int(options.get("port", 8088))
        self.store = JobStore(self.settings.db)
        self.coord = Coordinator(self.store, self.settings, self._publish)
        self._pub = None

    def _publish(self, **kw: Any) -> None:
        if self._pub is None:
            return
        from shared.schemas import CurationProgress

        try:
            self._pub.put(CurationProgress(**kw))
        except Exception:  # noqa: BLE001 - progress is best effort
            self.log.debug("progress publish failed", exc_info=True)

    def start(self) -> None:
        from shared.schemas import CurationProgress

        self._pub = self.node.publisher(self.node.topics.curation_progress, CurationProgress)

    def rpc_methods(self) -> dict:
        c = self.coord
        return {"lease": c.lease, "heartbeat": c.heartbeat, "complete": c.complete, "fail": c.fail, "release": c.release}

    def status_details(self) -> dict:
        jobs = self.store.list_jobs(1000)
        return {"http": f"http://{self.host}:{self.port}", "jobs": {s: sum(j["state"] == s for j in jobs)
                                                                   for s in ("queued", "running", "succeeded", "failed", "cancelled")}}

    def run(self, stop: threading.Event) -> None:
        import uvicorn

        server = uvicorn.Server(uvicorn.Config(make_app(self.store, self.settings), host=self.host, port=self.port,
                                               log_level="warning", lifespan="off"))
        th = threading.Thread(target=server.run, name="curation-http", daemon=True)
        th.start()
        self.log.info("curation API on http://%s:%d (docs at /docs)", self.host, self.port)
        while not stop.wait(0.5):
            try:
                self.coord.tick()
            except Exception:  # noqa: BLE001 - keep serving
                self.log.exception("reaper tick failed")
        server.should_exit = True
        th.join(timeout=5)

    def close(self) -> None:
        self.store.close()


def main(argv: list[str] | None = None) -> int:
    """``python -m services.curation.service api|worker [--set key=value ...]``."""
    import json
    import sys

    from shared.bus.config import BusConfig
    from shared.service import run_service, setup_logging

    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in ("api", "worker"):
        print("usage: python -m services.curation.service api|worker [--set key=value ...]", file=sys.stderr)
        return 2
    kind, rest = args[0], args[1:]
    opts: dict[str, Any] = {}
    while rest:
        a = rest.pop(0)
        kv = rest.pop(0) if a == "--set" and rest else a
        k, _, v = kv.partition("=")
        try:
            opts[k] = json.loads(v)
        except json.JSONDecodeError:
            opts[k] = v
    setup_logging()
    if kind == "api":
        cls = CurationAPIService
    else:
        from services.curation.worker import CurationWorkerService as cls  # type: ignore[assignment]
    return run_service(cls, BusConfig.from_env(), **opts)


if __name__ == "__main__":
    raise SystemExit(main())
