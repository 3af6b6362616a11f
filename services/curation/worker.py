"""``curation-worker``: leases units from ``curation-api`` over Zenoh and runs the pipeline on them.

One unit = one source video. While it works the worker heartbeats the lease every
``heartbeat_s``; if the reply says the lease is gone (expired, job cancelled) it stops at the next
detector batch and drops its results. The staging shard is written atomically under the unit's
id, so a retry elsewhere simply replaces it. Decoding overlaps with compute (a decode thread) and
detector calls are batched (see :mod:`services.curation.pipeline`).
"""

from __future__ import annotations

import threading
import time
from dataclasses import replace
from typing import Any

try:
    from shared.service import Service as _ServiceBase
except Exception:  # pragma: no cover
    _ServiceBase = object  # type: ignore[assignment,misc]

API = "curation-api"


def pipeline_config(unit: dict):
    from services.curation.labelling import LabelConfig
    from services.curation.pipeline import PipelineConfig
    from services.curation.prefilter import PrefilterConfig

    o = dict(unit.get("options") or {})
    pre = PrefilterConfig()
    if o.get("min_area") is not None:
        pre = replace(pre, min_area=float(o["min_area"]))
    if o.get("min_hands") is not None:
        pre = replace(pre, min_hands=int(o["min_hands"]))
    label = None
    if o.get("label_endpoint"):
        import os

        label = LabelConfig(base_url=o["label_endpoint"], model=o.get("label_model") or "qwen3.5-vl-plus",
                            api_key=os.environ.get("EGOSTEER_VLM_API_KEY"))
    kw: dict[str, Any] = {}
    if o.get("hfov_deg"):
        kw["hfov_deg"] = float(o["hfov_deg"])
    n = unit.get("n_frames") or o.get("max_frames")
    return PipelineConfig(dataset=unit.get("dataset") or "default", work_long_side=int(o.get("work_long_side", 960)),
                          max_frames=n, start_frame=int(unit.get("start_frame") or 0), prefilter=pre, use_native=bool(o.get("use_native", True)),
                          instructions=o.get("instructions"), label=label, **kw)


class CurationWorkerService(_ServiceBase):  # type: ignore[misc,valid-type]
    """Options: heartbeat_s (1.0), idle_s (0.5), cv_threads (1), debug_frame_delay_s (0: a test knob that slows a unit)."""

    name = "curation-worker"

    def __init__(self, node, **options: Any) -> None:
        super().__init__(node, **options)
        self.heartbeat_s = float(options.get("heartbeat_s", 1.0))
        self.idle_s = float(options.get("idle_s", 0.5))
        self.delay = float(options.get("debug_frame_delay_s", 0.0))
        import cv2

        # one worker = about one core (the decode thread overlaps with it); scale out with processes
        cv2.setNumThreads(int(options.get("cv_threads", 1)))
        self.current: dict | None = None
        self.done = 0
        self.failed = 0
        self._comps = None
        self._progress_pub = None

    def start(self) -> None:
        from shared.schemas import CurationProgress

        self._progress_pub = self.node.publisher(self.node.topics.curation_progress, CurationProgress)

    def status_details(self) -> dict:
        return {"unit": (self.current or {}).get("unit_id"), "done": self.done, "failed": self.failed}

    def _rpc(self, method: str, params: dict, timeout: float = 3.0) -> dict:
        r = self.node.rpc(self.node.topics.rpc(API), method, params, timeout=timeout)
        if not r.ok:
            raise RuntimeError(f"{API}.{method}: {r.error}")
        return r.result

    def _progress(self, unit: dict, stage: str, **kw: Any) -> None:
        from shared.schemas import CurationProgress

        try:
            self._progress_pub.put(CurationProgress(job_id=unit["job_id"], unit_id=unit["unit_id"],  # type: ignore[union-attr]
                                                    worker_id=self.node.instance, stage=stage, **kw))
        except Exception:  # noqa: BLE001
            pass

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                unit = self._rpc("lease", {"worker_id": self.node.instance}).get("unit")
            except (TimeoutError, RuntimeError) as e:
                self.log.debug("no lease (%s)", e)
                stop.wait(self.idle_s)
                continue
            if not unit:
                stop.wait(self.idle_s)
                continue
            self.process(unit, stop)

    def process(self, unit: dict, stop: threading.Event) -> None:
        from services.curation.pipeline import Aborted, Components, curate_clip, write_unit

        self.current = unit
        wid = self.node.instance
        held = threading.Event()
        held.set()
        prog = {"done": 0, "total": 0, "stage": "prefilter"}
        hb_stop = threading.Event()

        def heartbeat() -> None:
            while not hb_stop.wait(self.heartbeat_s):
                try:
                    r = self._rpc("heartbeat", {"unit_id": unit["unit_id"], "worker_id": wid, "frames_done": prog["done"],
                                                "frames_total": prog["total"], "stage": prog["stage"]})
                    if not r.get("held"):
                        held.clear()
                        return
                except Exception:  # noqa: BLE001 - a missed heartbeat is not fatal; the lease has slack
                    pass

        def on_progress(done: int, total: int) -> bool:
            prog["done"], prog["total"] = done, total
            if self.delay:
                time.sleep(self.delay * 8)
            return held.is_set() and not stop.is_set()

        th = threading.Thread(target=heartbeat, daemon=True, name="heartbeat")
        th.start()
        self._progress(unit, "prefilter", message=f"attempt {unit.get('attempt')}")
        try:
            if self._comps is None:
                self._comps = Components()
            res = curate_clip(unit["source"], pipeline_config(unit), self._comps, progress=on_progress)
            prog["stage"] = "writing"
            if not held.is_set():
                raise Aborted("lease lost")
            write_unit(res, unit["staging_dir"], unit["unit_id"])
            d = res.report.as_dict()
            summary = {"episodes": len(res.episodes), "frames": d["stages"]["decode"]["frames_in"],
                       "verdict": d["clips"][0]["verdict"] if d["clips"] else "?", "wall_s": d["wall_s"]}
            hb_stop.set()
            ok = self._rpc("complete", {"unit_id": unit["unit_id"], "worker_id": wid, "result": summary}).get("accepted")
            self.done += bool(ok)
            self._progress(unit, "done", frames_done=summary["frames"], frames_total=summary["frames"],
                           episodes_kept=summary["episodes"], message="accepted" if ok else "lease lost before completion")
        except Aborted:
            hb_stop.set()
            if stop.is_set():
                try:
                    self._rpc("release", {"unit_id": unit["unit_id"], "worker_id": wid})
                except Exception:  # noqa: BLE001 - the lease will expire instead
                    pass
            self._progress(unit, "failed", message="stopped: " + ("shutdown" if stop.is_set() else "lease lost or job cancelled"))
        except Exception as e:  # noqa: BLE001 - report and keep serving
            hb_stop.set()
            self.failed += 1
            self.log.exception("unit %s failed", unit["unit_id"])
            try:
                self._rpc("fail", {"unit_id": unit["unit_id"], "worker_id": wid, "error": f"{type(e).__name__}: {e}"})
            except Exception:  # noqa: BLE001
                pass
            self._progress(unit, "failed", message=f"{type(e).__name__}: {e}"[:1000])
        finally:
            hb_stop.set()
            th.join(timeout=self.heartbeat_s + 3.5)
            self.current = None
