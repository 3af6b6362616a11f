"""A job through the HTTP API, executed by worker processes over a real Zenoh router; one worker is
SIGKILLed mid-unit and the job still completes with no lost or duplicated episode."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import webdataset as wds

from services.curation.standin_vlm import free_port

pytestmark = [pytest.mark.bus, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[2]
CLIPS = REPO.parent / "shared" / "data" / "egocentric"
TOKEN = "bus-test-token"


def _env(endpoint: str, robot_id: str) -> dict[str, str]:
    env = dict(os.environ)
    env.update({"EGOSTEER_ZENOH_MODE": "client", "EGOSTEER_ZENOH_CONNECT": endpoint, "EGOSTEER_ROBOT_ID": robot_id,
                "PYTHONUNBUFFERED": "1", "EGOSTEER_SHM": "0"})
    env.pop("EGOSTEER_ZENOH_LISTEN", None)
    return env


def _spawn(kind: str, opts: dict, endpoint: str, robot_id: str, log: Path) -> subprocess.Popen:
    args = [sys.executable, "-m", "services.curation.service", kind]
    for k, v in opts.items():
        args += ["--set", f"{k}={v}"]
    return subprocess.Popen(args, env=_env(endpoint, robot_id), stdout=open(log, "wb"), stderr=subprocess.STDOUT, cwd=REPO)


def _wait(pred, timeout: float, what: str, logs: list[Path] = ()):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.2)
    tails = "\n".join(f"--- {p.name}\n{p.read_text()[-2500:]}" for p in logs if p.exists())
    pytest.fail(f"timed out waiting for {what}\n{tails}")


def test_job_with_two_workers_survives_a_sigkilled_worker(router, robot_id, tmp_path):
    if not (CLIPS / "MANIFEST.md").is_file():
        pytest.skip(f"real clips not found at {CLIPS}")
    from shared.bus.config import BusConfig
    from shared.bus.node import Node
    from shared.schemas import CurationProgress

    port = free_port()
    out = tmp_path / "out"
    logs = [tmp_path / f"{n}.log" for n in ("api", "victim", "w1", "w2")]
    procs: list[subprocess.Popen] = []
    seen: list[CurationProgress] = []
    watcher = Node("watcher", BusConfig(connect=(router,), robot_id=robot_id, shm=False))
    watcher.subscribe(watcher.topics.curation_progress, CurationProgress, seen.append)
    base = f"http://127.0.0.1:{port}"
    H = {"Authorization": f"Bearer {TOKEN}"}
    try:
        procs.append(_spawn("api", {"roots": str(CLIPS), "out_root": str(out), "tokens": TOKEN, "port": port,
                                    "db": f"sqlite:///{tmp_path}/jobs.db", "lease_s": 3, "max_attempts": 3},
                            router, robot_id, logs[0]))

        def api_up():
            try:
                return httpx.get(base + "/healthz", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False

        _wait(api_up, 60, "the API", logs)
        # refused: no token, a path outside the roots
        assert httpx.get(base + "/v1/jobs").status_code == 401
        r = httpx.post(base + "/v1/jobs", headers=H, json={"sources": ["../../etc"], "dataset": "x"})
        assert r.status_code == 403
        sources = ["egodex__open_close_1.mp4", "egodex__add_remove_lid_0.mp4",
                   "lavila__ego4d_3c0dffd0_cooking_stir.mp4", "egoblur__gen1_thirdperson_selfie_5s.mp4"]
        r = httpx.post(base + "/v1/jobs", headers=H, json={
            "sources": sources, "dataset": "bustest", "quality": 8,
            "options": {"work_long_side": 640, "max_frames": 90}})
        assert r.status_code == 201, r.text
        job_id = r.json()["job_id"]

        procs.append(_spawn("worker", {"debug_frame_delay_s": 0.25, "heartbeat_s": 0.5}, router, robot_id, logs[1]))

        def victim_busy():
            units = httpx.get(f"{base}/v1/jobs/{job_id}", headers=H).json()["units"]
            return [u for u in units if u["state"] == "leased" and u["frames_done"] > 0]

        busy = _wait(victim_busy, 90, "the first worker to start a unit", logs)
        victim_unit = busy[0]["unit_id"]
        procs[1].send_signal(signal.SIGKILL)
        procs[1].wait(10)
        procs.append(_spawn("worker", {"heartbeat_s": 0.5}, router, robot_id, logs[2]))
        procs.append(_spawn("worker", {"heartbeat_s": 0.5}, router, robot_id, logs[3]))

        def finished():
            j = httpx.get(f"{base}/v1/jobs/{job_id}", headers=H).json()
            return j if j["state"] in ("succeeded", "failed") else None

        job = _wait(finished, 240, "the job to finish", logs)
        assert job["state"] == "succeeded", job
        units = {u["unit_id"]: u for u in job["units"]}
        assert all(u["state"] == "done" for u in units.values()), units
        assert units[victim_unit]["attempts"] == 2  # killed once, finished elsewhere
        live = {str(procs[2].pid), str(procs[3].pid)}
        assert {u["worker_id"].rsplit("-", 1)[-1] for u in units.values()} <= live  # nothing from the killed one

        report = httpx.get(f"{base}/v1/jobs/{job_id}/report", headers=H).json()
        keys = [s["__key__"] for shard in report["shards"] for s in wds.WebDataset(str(out / job_id / shard), shardshuffle=False)]
        assert len(keys) == len(set(keys)) == report["episodes"] > 0
        verdicts = {c["clip"]: c["verdict"] for c in report["clips"]}
        assert verdicts["egoblur__gen1_thirdperson_selfie_5s"] == "rejected"
        assert verdicts["egodex__open_close_1"] == "kept" and verdicts["lavila__ego4d_3c0dffd0_cooking_stir"] == "kept"
        assert len(report["clips"]) == 4  # one report per unit: the killed attempt left nothing behind
        assert report["job"]["quality"] == 8
        # progress went over the bus
        stages = {m.stage for m in seen if m.job_id == job_id}
        assert {"queued", "done"} <= stages
    finally:
        watcher.close()
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
