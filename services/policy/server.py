"""The policy server: a thin bus wrapper around :class:`~services.policy.runtime.PolicyRuntime`.

Subscribes to ``sim/camera/<cam>/rgb`` for every camera of the checkpoint and to
``policy/instruction`` (utf-8 text); serves ``rpc/policy`` with ``status``, ``infer``, ``reset`` and
``benchmark`` (time ``n`` chunks on the worker under the current load; the result appears in the
status as ``benchmark``);
publishes :class:`~shared.schemas.ActionChunk` on ``policy/chunk``.

Nothing slow ever runs in a Zenoh callback: frame callbacks copy and resize one frame, the
``infer`` RPC only validates the request and puts it in a one-slot mailbox, and a worker thread runs
the model. A request that arrives while the mailbox is full replaces the waiting one (the older one
is counted as ``superseded``): the robot always gets the chunk for its newest state. Refusals are
answered at once with their cause and counted in the service status (``rejects``).

Run it with ``python -m services.policy.server --checkpoint DIR`` or through the service registry
(``egosteer run policy --set checkpoint=DIR``). Options: ``checkpoint`` (required), ``device``
(``auto``: CUDA with bf16 when a GPU is there, else CPU float32), ``dtype``, ``num_steps``,
``max_frame_age_s``, ``cpu_threads`` (torch intra-op threads, default 1; 0 leaves torch's default).
"""

from __future__ import annotations

import argparse
import sys
import threading
from typing import Any

import numpy as np

from shared.bus.node import Node
from shared.schemas import ActionChunk, CameraFrameMeta
from shared.service import RpcMethod, Service
from services.policy.protocol import (BENCHMARK_METHOD, INFER_METHOD, MAX_BENCHMARK_CHUNKS, RESET_METHOD, SERVICE_NAME,
                                     InferenceRequest, RequestError)


class PolicyService(Service):
    name = SERVICE_NAME

    def __init__(
        self,
        node: Node,
        checkpoint: str | None = None,
        device: str = "auto",
        dtype: str = "auto",
        num_steps: int | None = None,
        max_frame_age_s: float = 0.5,
        cpu_threads: int = 1,
        noise_scale: float | None = None,
        prefix_mode: str = "rtc",
        **options: Any,
    ) -> None:
        super().__init__(node, **options)
        if not checkpoint:
            raise ValueError("the policy service needs a checkpoint directory (--set checkpoint=DIR)")
        import torch

        from services.policy.runtime import PolicyRuntime  # torch and the model load here, not on import

        if cpu_threads and cpu_threads > 0:
            # On the shared 2-core dev machine 2 intra-op threads were no faster for the tiny model
            # (median 37-60 ms vs 45-49 ms per chunk) and once 10x slower at p90 under load, while
            # the simulator and controller need the cores too.
            torch.set_num_threads(int(cpu_threads))

        self.runtime = PolicyRuntime(
            checkpoint,
            robot_id=node.cfg.robot_id,
            device=device,
            dtype=dtype,
            num_steps=num_steps,
            max_frame_age_s=float(max_frame_age_s),
            noise_scale=None if noise_scale is None else float(noise_scale),
            prefix_mode=prefix_mode,
        )
        self._cv = threading.Condition()
        self._pending: InferenceRequest | None = None
        self._busy = False
        self._bench_n = 0  # a benchmark the worker runs when no request waits
        self._bench: dict[str, Any] = {"state": "none"}
        self._bench_id = 0
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self.published = 0
        self.log.info("loaded %s on %s/%s", self.runtime.model_id, self.runtime.device, self.runtime.dtype)

    # ------------------------------------------------------------------ bus side
    def start(self) -> None:
        t = self.node.topics
        self.chunk_pub = self.node.publisher(t.action_chunk, ActionChunk)
        for cam in self.runtime.cameras:
            self.node.subscribe_frames(t.camera_rgb(cam), self._make_frame_cb(cam))
        if self.runtime.wants_depth:  # a locator with a depth input reads the head camera's depth frames
            self.node.subscribe_frames(t.camera_depth("head"), self._on_depth)
        self.node.subscribe_text(t.instruction, self._on_instruction)

    def _make_frame_cb(self, camera: str):
        def on_frame(arr: np.ndarray, meta: CameraFrameMeta, key: str) -> None:
            if meta.camera != camera and meta.camera:
                self.node.rejects.reject(key, "camera_mismatch", f" (meta says {meta.camera!r})")
                return
            if not self.runtime.observe_frame(camera, arr, meta.K, stamp_ns=meta.stamp_ns, encoding=meta.encoding,
                                              scene_time=meta.sim_time):
                self.node.rejects.reject(key, "bad_frame", f" ({meta.encoding} {arr.shape})")

        return on_frame

    def _on_depth(self, arr: np.ndarray, meta: CameraFrameMeta, key: str) -> None:
        if not self.runtime.observe_depth("head", arr, encoding=meta.encoding):
            self.node.rejects.reject(key, "bad_depth", f" ({meta.encoding} {arr.shape})")

    def _on_instruction(self, text: str) -> None:
        try:
            self.runtime.set_instruction(text)
            self.log.info("instruction: %r", text.strip()[:200])
        except RequestError as e:
            self.node.rejects.reject(self.node.topics.instruction, e.cause, f" ({e})")

    def _refuse(self, e: RequestError, request_id: int) -> dict[str, Any]:
        self.node.rejects.reject(self.node.topics.rpc(self.name), e.cause, f" ({e})")
        return {"accepted": False, "cause": e.cause, "error": str(e), "request_id": request_id}

    def _on_infer(self, params: dict[str, Any]) -> dict[str, Any]:
        """RPC ``infer``: validate, queue, answer; the chunk follows on ``policy/chunk``."""
        rid = params.get("request_id", 0) if isinstance(params, dict) else 0
        try:
            req = InferenceRequest.from_params(params)
            if req.instruction is not None:
                self.runtime.set_instruction(req.instruction)
            self.runtime.check_request(req)
        except RequestError as e:
            return self._refuse(e, rid if isinstance(rid, int) else 0)
        with self._cv:
            superseded = self._pending
            self._pending = req
            self._cv.notify()
        if superseded is not None:
            self.runtime.rejects["superseded"] += 1
            self.node.rejects.reject(self.node.topics.rpc(self.name), "superseded", f" (request {superseded.request_id})")
        return {"accepted": True, "request_id": req.request_id, "start_step": req.step, "delay": req.delay}

    def _on_reset(self, params: dict[str, Any]) -> dict[str, Any]:
        with self._cv:
            self._pending = None
        self.runtime.reset()
        return {"reset": True}

    def _on_benchmark(self, params: dict[str, Any]) -> dict[str, Any]:
        """RPC ``benchmark {"n": chunks}``: queue a timing run on the worker (requests go first);
        poll ``status`` for ``details.benchmark`` (``state`` queued / running / done / failed)."""
        n = params.get("n", 5) if isinstance(params, dict) else 5
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_BENCHMARK_CHUNKS:
            return {"accepted": False, "cause": "bad_request", "error": f"n must be an integer in 1..{MAX_BENCHMARK_CHUNKS}"}
        with self._cv:
            self._bench_id += 1
            self._bench_n = n
            self._bench = {"state": "queued", "id": self._bench_id, "n": n}
            self._cv.notify()
            return {"accepted": True, "id": self._bench_id}

    def rpc_methods(self) -> dict[str, RpcMethod]:
        return {INFER_METHOD: self._on_infer, RESET_METHOD: self._on_reset, BENCHMARK_METHOD: self._on_benchmark}

    # ------------------------------------------------------------------ worker
    def _work(self) -> None:
        while True:
            with self._cv:
                while self._pending is None and not self._bench_n and not self._stop.is_set():
                    self._cv.wait(0.5)
                if self._stop.is_set():
                    return
                if self._pending is None:
                    n, self._bench_n = self._bench_n, 0
                    bench_id = self._bench_id
                    self._bench = {"state": "running", "id": bench_id, "n": n}
                    self._busy = True
                else:
                    n, req, self._pending = 0, self._pending, None
                    self._busy = True
            if n:
                self._run_benchmark(n, bench_id)
                continue
            try:
                chunk = self.runtime.infer(req)
                self.published += 1  # before the put: a client that sees the chunk sees the count
                self.chunk_pub.put(chunk)
            except RequestError as e:
                self.node.rejects.reject(self.node.topics.action_chunk, e.cause, f" ({e})")
            except Exception:  # noqa: BLE001 - one bad request must not stop the server
                self.runtime.rejects["inference_error"] += 1
                self.log.exception("inference for request %d failed", req.request_id)
            finally:
                with self._cv:
                    self._busy = False

    def _run_benchmark(self, n: int, bench_id: int) -> None:
        try:
            result = {"state": "done", "id": bench_id, **self.runtime.benchmark(n)}
            self.log.info("benchmark: %d chunks, median %.0f ms, p90 %.0f ms", n, result["median_ms"], result["p90_ms"])
        except RequestError as e:
            result = {"state": "failed", "id": bench_id, "n": n, "cause": e.cause, "error": str(e)}
        except Exception as e:  # noqa: BLE001 - reported, never fatal to the server
            self.log.exception("benchmark failed")
            result = {"state": "failed", "id": bench_id, "n": n, "cause": "inference_error", "error": f"{type(e).__name__}: {e}"}
        with self._cv:
            self._busy = False
            if self._bench.get("id") == bench_id:  # not replaced by a newer call meanwhile
                self._bench = result

    def run(self, stop: threading.Event) -> None:
        self._worker = threading.Thread(target=self._work, name="policy-worker", daemon=True)
        self._worker.start()
        stop.wait()
        self._shutdown()

    def _shutdown(self) -> None:
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        if self._worker is not None:
            self._worker.join(timeout=30)

    def close(self) -> None:
        self._shutdown()

    def status_details(self) -> dict[str, Any]:
        s = self.runtime.status()
        with self._cv:
            s.update(published=self.published, busy=self._busy, pending=self._pending is not None,
                     benchmark=dict(self._bench))
        return s


def main(argv: list[str] | None = None) -> int:
    """``python -m services.policy.server --checkpoint DIR`` (bus settings from EGOSTEER_* env)."""
    from shared.bus.config import BusConfig
    from shared.service import run_service, setup_logging

    from services.policy.protocol import PREFIX_MODES

    ap = argparse.ArgumentParser(description="EgoSteer policy server")
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--dtype", default="auto")
    ap.add_argument("--num-steps", type=int, default=None)
    ap.add_argument("--max-frame-age-s", type=float, default=0.5)
    ap.add_argument("--cpu-threads", type=int, default=1)
    ap.add_argument("--noise-scale", type=float, default=None,
                    help="initial-noise scale in [0, 1] (0: deterministic chunks; default: the checkpoint's)")
    ap.add_argument("--prefix-mode", default="rtc", choices=PREFIX_MODES,
                    help="rtc: condition on the committed prefix (training-time RTC); naive: paste it over an "
                         "unconditioned chunk; guided: guide an unconditioned chunk toward it and the last plan")
    ap.add_argument("--connect", default=None)
    ap.add_argument("--robot-id", default=None)
    a = ap.parse_args(argv)
    setup_logging()
    from services.policy.model.checkpoint import REQUIRED_FILES, CheckpointError, read_config

    try:  # fail with one clear line before any bus or model work
        from pathlib import Path

        missing = [f for f in REQUIRED_FILES if not (Path(a.checkpoint) / f).is_file()]
        if missing:
            raise CheckpointError(f"{a.checkpoint}: missing {', '.join(missing)}")
        read_config(a.checkpoint)
    except CheckpointError as e:
        print(f"policy server: {e}", file=sys.stderr)
        return 2
    cfg = BusConfig.from_env(connect=a.connect, robot_id=a.robot_id)
    return run_service(
        PolicyService, cfg, checkpoint=a.checkpoint, device=a.device, dtype=a.dtype,
        num_steps=a.num_steps, max_frame_age_s=a.max_frame_age_s, cpu_threads=a.cpu_threads,
        noise_scale=a.noise_scale, prefix_mode=a.prefix_mode,
    )


if __name__ == "__main__":
    raise SystemExit(main())
