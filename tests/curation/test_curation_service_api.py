"""The job API (auth, allowed roots, lifecycle) and the lease logic, in-process without the bus."""

from __future__ import annotations

import os
import sys
import time

import pytest
from fastapi.testclient import TestClient

from services.curation.fakes import write_clip
from services.curation.jobstore import JobStore
from services.curation.service import Coordinator, Settings, make_app, resolve_sources

TOKEN = "t0ken-for-tests"


@pytest.fixture()
def env(tmp_path):
    root = tmp_path / "videos"
    (root / "sub").mkdir(parents=True)
    write_clip(root / "a.mp4", 20)
    write_clip(root / "sub" / "b.mp4", 20)
    outside = tmp_path / "private"
    outside.mkdir()
    write_clip(outside / "secret.mp4", 5)
    os.symlink(outside / "secret.mp4", root / "link.mp4")
    settings = Settings(roots=[str(root)], out_root=str(tmp_path / "out"), tokens=[TOKEN],
                        db=f"sqlite:///{tmp_path}/jobs.db", lease_s=0.5, max_attempts=2)
    store = JobStore(settings.db)
    client = TestClient(make_app(store, settings))
    yield root, outside, settings, store, client
    store.close()


H = {"Authorization": f"Bearer {TOKEN}"}


def test_unauthorised_requests_are_refused(env):
    root, _, _, _, c = env
    body = {"sources": [str(root / "a.mp4")], "dataset": "d"}
    assert c.post("/v1/jobs", json=body).status_code == 401
    assert c.post("/v1/jobs", json=body, headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert c.post("/v1/jobs", json=body, headers={"Authorization": f"Basic {TOKEN}"}).status_code == 401
    assert c.get("/v1/jobs").status_code == 401
    assert c.get("/healthz").status_code == 200
    assert c.get("/openapi.json").json()["info"]["title"].startswith("EgoSteer curation")


@pytest.mark.parametrize("src", ["../private/secret.mp4", "/etc/passwd", "link.mp4", "sub/../../private"])
def test_path_escapes_are_refused(env, src):
    root, _, _, store, c = env
    r = c.post("/v1/jobs", json={"sources": [src], "dataset": "d"}, headers=H)
    assert r.status_code == 403, r.text
    assert "outside the allowed roots" in r.json()["detail"]
    assert store.list_jobs() == []


def test_bad_requests_get_clear_errors(env):
    root, _, _, _, c = env
    assert c.post("/v1/jobs", json={"sources": ["nope.mp4"], "dataset": "d"}, headers=H).status_code == 400
    assert c.post("/v1/jobs", json={"sources": [str(root / "a.mp4")], "dataset": "bad.name"}, headers=H).status_code == 422
    r = c.post("/v1/jobs", json={"sources": [str(root / "a.mp4")], "dataset": "d", "options": {"bogus": 1}}, headers=H)
    assert r.status_code == 422
    assert c.get("/v1/jobs/nope", headers=H).status_code == 404


def test_submit_list_inspect_cancel(env):
    root, _, _, store, c = env
    r = c.post("/v1/jobs", json={"sources": [str(root)], "dataset": "d", "quality": 7}, headers=H)
    assert r.status_code == 201, r.text
    job = r.json()
    assert job["state"] == "queued" and job["n_sources"] == 2  # folder expanded, the symlink out is skipped
    assert [j["job_id"] for j in c.get("/v1/jobs", headers=H).json()] == [job["job_id"]]
    full = c.get(f"/v1/jobs/{job['job_id']}", headers=H).json()
    assert [u["state"] for u in full["units"]] == ["queued", "queued"]
    assert c.get(f"/v1/jobs/{job['job_id']}/report", headers=H).status_code == 409
    assert c.post(f"/v1/jobs/{job['job_id']}/cancel", headers=H).json()["state"] == "cancelled"
    assert c.post(f"/v1/jobs/{job['job_id']}/cancel", headers=H).status_code == 409
    assert store.lease("w", 5) is None  # nothing to lease from a cancelled job


def test_leases_expire_retry_and_fail_with_a_reason(env):
    root, _, settings, store, c = env
    c.post("/v1/jobs", json={"sources": [str(root / "a.mp4")], "dataset": "d"}, headers=H)
    co = Coordinator(store, settings)
    u1 = co.lease({"worker_id": "w1"})["unit"]
    assert u1["attempt"] == 1 and co.lease({"worker_id": "w2"})["unit"] is None
    assert co.heartbeat({"unit_id": u1["unit_id"], "worker_id": "w1"})["held"]
    assert not co.heartbeat({"unit_id": u1["unit_id"], "worker_id": "w2"})["held"]
    time.sleep(0.6)
    co.tick()  # w1 went silent: back to the queue
    u2 = co.lease({"worker_id": "w2"})["unit"]
    assert u2["unit_id"] == u1["unit_id"] and u2["attempt"] == 2
    assert not co.complete({"unit_id": u1["unit_id"], "worker_id": "w1", "result": {}})["accepted"]  # too late
    time.sleep(0.6)
    co.tick()  # second silence: max_attempts = 2 -> failed, job finalizes as failed
    units = store.units(u1["job_id"])
    assert units[0]["state"] == "failed" and "lease expired" in units[0]["error"]
    job = store.get_job(u1["job_id"])
    assert job["state"] == "failed" and job["report"]["failed_units"][0]["attempts"] == 2


def test_release_does_not_use_an_attempt(env):
    root, _, settings, store, c = env
    c.post("/v1/jobs", json={"sources": [str(root / "a.mp4")], "dataset": "d"}, headers=H)
    co = Coordinator(store, settings)
    u = co.lease({"worker_id": "w1"})["unit"]
    assert co.release({"unit_id": u["unit_id"], "worker_id": "w1"})["released"]
    assert co.lease({"worker_id": "w2"})["unit"]["attempt"] == 1


def test_job_store_is_durable(env, tmp_path, monkeypatch):
    root, _, settings, store, c = env
    job = c.post("/v1/jobs", json={"sources": [str(root / "a.mp4")], "dataset": "d"}, headers=H).json()
    store.close()
    again = JobStore(settings.db)
    assert again.get_job(job["job_id"])["state"] == "queued" and len(again.units(job["job_id"])) == 1
    again.close()
    monkeypatch.setitem(sys.modules, "psycopg", None)  # as on a machine without it: a clear message
    with pytest.raises(ImportError, match="psycopg"):
        JobStore("postgresql://nobody@127.0.0.1:1/none")
    with pytest.raises(ValueError):
        JobStore("mysql://x")


def test_resolve_sources_expands_folders_once(env):
    root, _, _, _, _ = env
    files = resolve_sources([str(root), str(root / "a.mp4"), "sub/b.mp4"], [str(root)])
    assert [os.path.basename(f) for f in files] == ["a.mp4", "b.mp4"]


def test_long_videos_are_split_into_units(tmp_path):
    from services.curation.service import split_units

    long = write_clip(tmp_path / "long.mp4", 100)
    short = write_clip(tmp_path / "short.mp4", 40)
    units = split_units([str(long), str(short)], unit_frames=30, max_frames=None)
    assert units == [(str(long), 0, 30), (str(long), 30, 30), (str(long), 60, None), (str(short), 0, None)]
    assert split_units([str(long)], 30, 12) == [(str(long), 0, 12)]


def test_a_unit_in_the_middle_of_a_video(tmp_path):
    """Frame ranges, keys and timestamps of a unit that starts at frame 30."""
    from services.curation.fakes import FakeDetector
    from services.curation.pipeline import Components, PipelineConfig, curate_clip

    clip = write_clip(tmp_path / "long.mp4", 70)
    res = curate_clip(str(clip), PipelineConfig(start_frame=30, max_frames=30), Components(detector=FakeDetector()))
    assert res.report.stages["decode"].frames_in == 30
    ep = res.episodes[0]
    assert ep.source["frames"] == [30, 60] and "f0000030" in ep.key and len(ep) == 30
