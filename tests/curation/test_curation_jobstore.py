"""The durable job store, the same behaviour tests on SQLite and on a real PostgreSQL server.

The PostgreSQL cases start a throwaway server (``pg_server`` in conftest.py: initdb into a temporary
folder, pg_ctl on a free loopback port) and skip with the reason when initdb/pg_ctl or psycopg are
missing. Each test gets its own empty database.
"""

from __future__ import annotations

import threading
import time
from collections import Counter

import pytest

from services.curation.jobstore import JobStore

BACKENDS = ["sqlite", "postgresql"]


@pytest.fixture(params=BACKENDS)
def store_url(request, tmp_path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path}/jobs.db"
    return request.getfixturevalue("pg_url")


@pytest.fixture()
def store(store_url):
    s = JobStore(store_url)
    yield s
    s.close()


def _job(store: JobStore, job_id: str, n_units: int = 1, **kw) -> None:
    sources = [f"/videos/{job_id}-{i}.mp4" for i in range(n_units)]
    store.create_job(job_id, kw.get("dataset", "d"), kw.get("quality", 7.5), sources, kw.get("options", {"min_area": 0.009}),
                     f"/out/{job_id}")


def test_create_list_inspect_cancel(store):
    _job(store, "job-a", 2)
    time.sleep(0.01)
    _job(store, "job-b", 1, quality=3)
    assert [j["job_id"] for j in store.list_jobs()] == ["job-b", "job-a"]  # newest first
    assert [j["job_id"] for j in store.list_jobs(limit=1)] == ["job-b"]
    a = store.get_job("job-a")
    assert a["state"] == "queued" and a["dataset"] == "d" and a["quality"] == 7.5 and a["error"] == ""
    assert a["sources"] == ["/videos/job-a-0.mp4", "/videos/job-a-1.mp4"] and a["options"] == {"min_area": 0.009}
    assert a["report"] is None and a["created"] <= a["updated"]
    assert store.get_job("nope") is None
    units = store.units("job-a")
    assert [(u["unit_id"], u["idx"], u["state"], u["attempts"]) for u in units] == [
        ("job-a-u00000", 0, "queued", 0), ("job-a-u00001", 1, "queued", 0)]
    assert store.progress("job-a") == {"units": {"queued": 2}, "units_total": 2, "units_finished": 0,
                                       "frames_done": 0, "frames_total": 0}
    # a duplicate job id is refused whole (one transaction: no orphan units)
    with pytest.raises(Exception):
        _job(store, "job-a", 3)
    assert len(store.units("job-a")) == 2
    # cancel: the job and its queued and leased units; a second cancel changes nothing
    ls = store.lease("w1", 30)
    assert ls is not None and ls.job_id == "job-a"  # oldest job first
    assert store.cancel("job-a") and not store.cancel("job-a")
    assert store.get_job("job-a")["state"] == "cancelled"
    assert {u["state"] for u in store.units("job-a")} == {"cancelled"}
    assert not store.heartbeat(ls.unit_id, "w1", 30)  # the worker learns it lost the unit
    assert not store.complete(ls.unit_id, "w1", {"episodes": 1})
    nxt = store.lease("w1", 30)
    assert nxt is not None and nxt.job_id == "job-b"  # nothing more from the cancelled job
    assert store.lease("w1", 30) is None


def test_heartbeats_keep_a_lease_and_silence_loses_it(store):
    _job(store, "job", 1)
    t0 = time.time()
    ls = store.lease("w1", 0.4)
    assert ls.attempts == 1 and ls.start_frame == 0 and ls.n_frames is None
    # times are stored to the millisecond (a 4-byte REAL would round a Unix time to minutes)
    assert abs(ls.lease_expires - (t0 + 0.4)) < 0.05
    assert store.get_job("job")["state"] == "running"
    assert store.lease("w2", 0.4) is None  # held
    for i in range(6):  # 0.9 s of heartbeats, each well inside the 0.4 s lease
        time.sleep(0.15)
        assert store.heartbeat(ls.unit_id, "w1", 0.4, frames_done=10 * (i + 1), frames_total=60, stage="detect")
        assert store.expire(max_attempts=3) == []
    assert not store.heartbeat(ls.unit_id, "w2", 0.4)  # only the holder extends
    u = store.units("job")[0]
    assert (u["state"], u["worker_id"], u["frames_done"], u["frames_total"], u["stage"]) == ("leased", "w1", 60, 60, "detect")
    assert abs(u["lease_expires"] - (time.time() + 0.4)) < 0.2
    assert store.heartbeat(ls.unit_id, "w1", 0.4, 60, 60)  # an empty stage keeps the last one
    assert store.units("job")[0]["stage"] == "detect"
    assert store.progress("job")["frames_done"] == 60
    time.sleep(0.5)  # silence
    assert store.expire(max_attempts=3) == [(ls.unit_id, "queued")]
    assert not store.heartbeat(ls.unit_id, "w1", 0.4)
    again = store.lease("w2", 0.4)
    assert again.unit_id == ls.unit_id and again.attempts == 2
    assert store.units("job")[0]["frames_done"] == 0  # progress restarts with the new lease


def test_expired_leases_retry_up_to_the_limit_then_fail_with_the_reason(store):
    _job(store, "job", 2)
    for attempt in (1, 2, 3):
        ls = store.lease(f"w{attempt}", 0.2)
        assert ls.unit_id == "job-u00000" and ls.attempts == attempt
        time.sleep(0.3)
        new = "queued" if attempt < 3 else "failed"
        assert (ls.unit_id, new) in store.expire(max_attempts=3)
        if attempt < 3:  # the other unit was leased by the same loop: hand it back
            store.expire(max_attempts=3)
    u0 = store.units("job")[0]
    assert u0["state"] == "failed" and u0["attempts"] == 3 and u0["worker_id"] == ""
    assert u0["error"] == "lease expired on worker w3 (attempt 3 of 3)"
    assert "job" not in store.jobs_ready_to_finalize()  # the second unit is still queued
    # worker-reported failures: requeued while attempts remain, then failed with the worker's reason
    ls = store.lease("w4", 30)
    assert ls.unit_id == "job-u00001"
    assert store.fail(ls.unit_id, "someone-else", "x", max_attempts=2) is None
    assert store.fail(ls.unit_id, "w4", "decoder crashed", max_attempts=2) == "queued"
    ls = store.lease("w5", 30)
    assert ls.attempts == 2
    assert store.fail(ls.unit_id, "w5", "decoder crashed again", max_attempts=2) == "failed"
    assert store.fail(ls.unit_id, "w5", "late", max_attempts=2) is None  # no longer held: nothing changes
    u1 = store.units("job")[1]
    assert u1["state"] == "failed" and u1["error"] == "decoder crashed again"
    assert store.lease("w6", 30) is None
    assert store.jobs_ready_to_finalize() == ["job"]
    assert store.set_job("job", "failed", "every unit failed", {"failed_units": 2}, only_from=("running",))
    assert not store.set_job("job", "succeeded", only_from=("running",))  # finalized once
    j = store.get_job("job")
    assert j["state"] == "failed" and j["report"] == {"failed_units": 2} and j["error"] == "every unit failed"
    assert store.progress("job")["units_finished"] == 2


def test_no_retry_fails_at_once_and_release_keeps_the_attempt(store):
    _job(store, "job", 2)
    a = store.lease("w1", 30)
    assert store.fail(a.unit_id, "w1", "not a video", max_attempts=3, retry=False) == "failed"
    b = store.lease("w1", 30)
    assert store.release(b.unit_id, "w1") and not store.release(b.unit_id, "w1")
    c = store.lease("w2", 30)
    assert c.unit_id == b.unit_id and c.attempts == 1


def test_late_and_repeated_messages_never_duplicate_a_result(store):
    _job(store, "job", 1)
    first = store.lease("w1", 0.2)
    time.sleep(0.3)
    store.expire(max_attempts=3)
    second = store.lease("w2", 30)
    assert second.unit_id == first.unit_id
    assert not store.complete(first.unit_id, "w1", {"episodes": 5, "by": "w1"})  # lost its lease
    assert not store.heartbeat(first.unit_id, "w1", 30)
    assert store.fail(first.unit_id, "w1", "late failure", 3) is None
    assert store.complete(second.unit_id, "w2", {"episodes": 5, "by": "w2"})
    assert not store.complete(second.unit_id, "w2", {"episodes": 5, "by": "w2 again"})  # once only
    u = store.units("job")[0]
    assert u["state"] == "done" and u["result"] == {"episodes": 5, "by": "w2"} and u["attempts"] == 2
    assert store.jobs_ready_to_finalize() == ["job"]


def test_concurrent_coordinators_never_lease_a_unit_twice(store_url):
    """Two store connections (two coordinator processes on one database), three threads each."""
    stores = [JobStore(store_url), JobStore(store_url)]
    try:
        _job(stores[0], "job", 40)
        got: list[str] = []
        lock = threading.Lock()
        errors: list[BaseException] = []

        def work(s: JobStore, wid: str) -> None:
            try:
                while (ls := s.lease(wid, 30)) is not None:
                    with lock:
                        got.append(ls.unit_id)
                    assert s.complete(ls.unit_id, wid, {"by": wid})
            except BaseException as e:  # noqa: BLE001 - reported below
                errors.append(e)

        threads = [threading.Thread(target=work, args=(stores[i % 2], f"w{i}")) for i in range(6)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert not errors, errors
        counts = Counter(got)
        assert len(counts) == 40 and max(counts.values()) == 1
        units = stores[1].units("job")
        assert all(u["state"] == "done" and u["attempts"] == 1 for u in units)
    finally:
        for s in stores:
            s.close()


def test_retried_unit_leaves_no_duplicate_episode(store_url, tmp_path):
    """A worker writes its unit's staging shard and goes silent; the retry writes it again; the
    finalized shards hold each episode once."""
    import webdataset as wds

    from services.curation.fakes import FakeDetector, write_clip
    from services.curation.pipeline import Components, PipelineConfig, curate_clip, write_unit
    from services.curation.service import Coordinator, Settings

    clip = write_clip(tmp_path / "clip.mp4", 30)
    settings = Settings(roots=[str(tmp_path)], out_root=str(tmp_path / "out"), tokens=["t"], db=store_url,
                        lease_s=0.3, max_attempts=3)
    store = JobStore(store_url)
    try:
        store.create_job("job", "d", 5.0, [str(clip)], {}, str(tmp_path / "out" / "job"))
        co = Coordinator(store, settings)
        comps = Components(detector=FakeDetector())

        def run(unit: dict) -> int:
            res = curate_clip(unit["source"], PipelineConfig(dataset="d"), comps, encode_rgb=False)
            write_unit(res, unit["staging_dir"], unit["unit_id"])
            return len(res.episodes)

        u1 = co.lease({"worker_id": "w1"})["unit"]
        n = run(u1)  # staged, then w1 dies before "complete"
        assert n >= 1
        time.sleep(0.4)
        co.tick()
        u2 = co.lease({"worker_id": "w2"})["unit"]
        assert u2["unit_id"] == u1["unit_id"] and u2["attempt"] == 2
        assert run(u2) == n
        assert co.complete({"unit_id": u2["unit_id"], "worker_id": "w2", "result": {"episodes": n}})["accepted"]
        assert not co.complete({"unit_id": u1["unit_id"], "worker_id": "w1", "result": {"episodes": n}})["accepted"]
        co.tick()
        job = store.get_job("job")
        assert job["state"] == "succeeded" and job["report"]["episodes"] == n
        keys = [s["__key__"] for sh in job["report"]["shards"] for s in wds.WebDataset(str(tmp_path / "out" / "job" / sh),
                                                                                      shardshuffle=False)]
        assert len(keys) == n and len(set(keys)) == n
    finally:
        store.close()


def test_store_is_durable_across_reopening(store_url):
    s = JobStore(store_url)
    _job(s, "job", 2)
    ls = s.lease("w1", 30)
    s.complete(ls.unit_id, "w1", {"episodes": 3})
    s.close()
    again = JobStore(store_url)  # the schema is created only if missing
    try:
        assert again.get_job("job")["state"] == "running"
        assert [u["state"] for u in again.units("job")] == ["done", "queued"]
        assert again.units("job")[0]["result"] == {"episodes": 3}
    finally:
        again.close()


def test_postgresql_store_reconnects_after_a_server_restart(pg_server, pg_url):
    s = JobStore(pg_url)
    try:
        _job(s, "job", 2)
        pg_server.restart()  # the store's connection drops; the data is on disk
        assert s.get_job("job")["state"] == "queued"
        ls = s.lease("w1", 30)
        assert ls is not None and ls.attempts == 1
        assert s.complete(ls.unit_id, "w1", {})
    finally:
        s.close()


def test_http_api_on_postgresql(pg_url, tmp_path):
    """The job API through the ASGI app, on the PostgreSQL store: auth, submit, list, inspect,
    leases through the coordinator, finalize, report, cancel."""
    from fastapi.testclient import TestClient

    from services.curation.fakes import write_clip
    from services.curation.service import Coordinator, Settings, make_app

    root = tmp_path / "videos"
    root.mkdir()
    write_clip(root / "a.mp4", 10)
    write_clip(root / "b.mp4", 10)
    settings = Settings(roots=[str(root)], out_root=str(tmp_path / "out"), tokens=["secret"], db=pg_url,
                        lease_s=5, max_attempts=2)
    store = JobStore(settings.db)
    H = {"Authorization": "Bearer secret"}
    try:
        c = TestClient(make_app(store, settings))
        assert c.get("/v1/jobs").status_code == 401
        assert c.post("/v1/jobs", json={"sources": ["../x.mp4"], "dataset": "d"}, headers=H).status_code == 403
        r = c.post("/v1/jobs", json={"sources": [str(root)], "dataset": "d", "quality": 6}, headers=H)
        assert r.status_code == 201, r.text
        job = r.json()
        assert job["state"] == "queued" and job["n_sources"] == 2
        other = c.post("/v1/jobs", json={"sources": ["a.mp4"], "dataset": "e"}, headers=H).json()
        assert {j["job_id"] for j in c.get("/v1/jobs", headers=H).json()} == {job["job_id"], other["job_id"]}
        assert c.get(f"/v1/jobs/{job['job_id']}/report", headers=H).status_code == 409
        co = Coordinator(store, settings)
        for w in ("w1", "w2"):
            u = co.lease({"worker_id": w})["unit"]
            assert u["job_id"] == job["job_id"] and u["dataset"] == "d" and u["quality"] == 6
            assert co.heartbeat({"unit_id": u["unit_id"], "worker_id": w, "frames_done": 5, "frames_total": 10,
                                 "stage": "detect"})["held"]
        full = c.get(f"/v1/jobs/{job['job_id']}", headers=H).json()
        assert full["state"] == "running" and [x["state"] for x in full["units"]] == ["leased", "leased"]
        assert full["progress"]["frames_done"] == 10 and full["progress"]["units"] == {"leased": 2}
        for x in full["units"]:
            assert co.complete({"unit_id": x["unit_id"], "worker_id": x["worker_id"], "result": {"episodes": 0}})["accepted"]
        co.tick()  # both units done: finalize (nothing staged, zero episodes)
        assert c.get(f"/v1/jobs/{job['job_id']}", headers=H).json()["state"] == "succeeded"
        rep = c.get(f"/v1/jobs/{job['job_id']}/report", headers=H)
        assert rep.status_code == 200 and rep.json()["episodes"] == 0
        assert c.post(f"/v1/jobs/{other['job_id']}/cancel", headers=H).json()["state"] == "cancelled"
        assert c.post(f"/v1/jobs/{other['job_id']}/cancel", headers=H).status_code == 409
        assert co.lease({"worker_id": "w3"})["unit"] is None
    finally:
        store.close()
