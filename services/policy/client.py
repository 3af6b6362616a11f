"""Robot-side client of the policy server. Needs neither torch nor the model (numpy and the bus only).

    client = PolicyClient(node)                      # node: the robot process's shared.bus.Node
    client.set_instruction("stack the cups")
    rid = client.request(step=t, state=s_t, delay=4, prefix=committed)   # returns at once
    chunk = client.wait_chunk(start_step=t, timeout=1.0)                 # ActionChunk or None
    targets = chunk_to_absolute(chunk)               # (32, 48) absolute targets in the camera frame

The executor (the arbiter) decides when to ask and what it is committed to; helpers here do the
bookkeeping of the real-time-chunking schedule (:func:`committed_prefix`).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import numpy as np

from shared.bus.node import Node
from shared.layout import STATE_DIM, to_absolute
from shared.schemas import ActionChunk
from services.policy.protocol import (BENCHMARK_METHOD, INFER_METHOD, RESET_METHOD, SERVICE_NAME, InferenceRequest,
                                     RequestError)


class PolicyRefused(RuntimeError):
    """The server refused a request; ``cause`` is one of ``protocol.REJECT_CAUSES``."""

    def __init__(self, cause: str, error: str) -> None:
        super().__init__(error or cause)
        self.cause = cause


def chunk_to_absolute(chunk: ActionChunk) -> np.ndarray:
    """(horizon, 48) absolute actions in the camera frame of the chunk's reference state."""
    return to_absolute(chunk.reference_state.astype(np.float64), chunk.actions.astype(np.float64))


def committed_prefix(chunk: ActionChunk, step: int, delay: int) -> np.ndarray:
    """Absolute actions of ``chunk`` for steps ``step .. step+delay-1``: what the robot will execute
    while the next chunk is computed, i.e. the prefix of the next request. Raises if the chunk does
    not cover those steps (the executor would have nothing to run: an execution pause)."""
    i0 = step - chunk.start_step
    if i0 < 0 or i0 + delay > chunk.horizon:
        raise ValueError(f"chunk {chunk.chunk_id} covers steps {chunk.start_step}..{chunk.start_step + chunk.horizon - 1}, "
                         f"not {step}..{step + delay - 1}")
    return chunk_to_absolute(chunk)[i0 : i0 + delay]


class PolicyClient:
    def __init__(self, node: Node, *, timeout: float = 2.0, keep: int = 16,
                 on_chunk: Callable[[ActionChunk], None] | None = None) -> None:
        self.node = node
        self.timeout = timeout
        self.robot_id = node.cfg.robot_id
        self._rpc_key = node.topics.rpc(SERVICE_NAME)
        self._chunks: OrderedDict[int, ActionChunk] = OrderedDict()  # by start_step
        self._keep = keep
        self._cv = threading.Condition()
        self._next_id = 1
        self._on_chunk = on_chunk
        self.received = 0
        node.subscribe(node.topics.action_chunk, ActionChunk, self._on_msg)

    def _on_msg(self, chunk: ActionChunk) -> None:
        with self._cv:
            self._chunks[chunk.start_step] = chunk
            self._chunks.move_to_end(chunk.start_step)
            while len(self._chunks) > self._keep:
                self._chunks.popitem(last=False)
            self.received += 1
            self._cv.notify_all()
        if self._on_chunk is not None:
            self._on_chunk(chunk)

    def set_instruction(self, text: str) -> None:
        self.node.put_text(self.node.topics.instruction, text)

    def request(
        self,
        step: int,
        state: np.ndarray,
        delay: int = 0,
        prefix: np.ndarray | None = None,
        instruction: str | None = None,
        stamp_ns: int = 0,
    ) -> int:
        """Ask for a chunk starting at ``step``; returns the request id once the server queued it."""
        with self._cv:
            rid = self._next_id
            self._next_id += 1
        try:
            req = InferenceRequest(
                robot_id=self.robot_id, step=step, state=state, delay=delay,
                prefix=np.zeros((0, STATE_DIM)) if prefix is None else prefix,
                instruction=instruction, request_id=rid, stamp_ns=stamp_ns,
            )
        except RequestError as e:
            raise PolicyRefused(e.cause, str(e)) from None
        reply = self.node.rpc(self._rpc_key, INFER_METHOD, req.to_params(), timeout=self.timeout)
        if not reply.ok:
            raise PolicyRefused("bad_request", reply.error)
        if not reply.result.get("accepted"):
            raise PolicyRefused(str(reply.result.get("cause", "")), str(reply.result.get("error", "")))
        return rid

    def wait_chunk(self, start_step: int | None = None, timeout: float | None = None) -> ActionChunk | None:
        """The chunk for ``start_step`` (or the next new chunk if None), or None on timeout."""
        t = self.timeout if timeout is None else timeout
        with self._cv:
            seen = self.received
            ok = self._cv.wait_for(
                lambda: (start_step in self._chunks) if start_step is not None else self.received > seen, timeout=t
            )
            if not ok:
                return None
            return self._chunks[start_step] if start_step is not None else next(reversed(self._chunks.values()))

    def latest(self) -> ActionChunk | None:
        with self._cv:
            return next(reversed(self._chunks.values())) if self._chunks else None

    def status(self) -> dict[str, Any]:
        reply = self.node.rpc(self._rpc_key, "status", timeout=self.timeout)
        if not reply.ok:
            raise RuntimeError(reply.error)
        return reply.result

    def benchmark(self, n: int = 5, timeout: float = 60.0, poll_s: float = 0.2) -> dict[str, Any]:
        """Time ``n`` chunks on the server, under its current load (nothing is published or served).

        Returns the server's result: ``median_ms``, ``p90_ms``, ``max_ms``, ``total_ms`` (each chunk).
        Raises :class:`PolicyRefused` if the server refuses or the run fails, TimeoutError if it does
        not finish within ``timeout`` seconds."""
        reply = self.node.rpc(self._rpc_key, BENCHMARK_METHOD, {"n": n}, timeout=self.timeout)
        if not reply.ok:
            raise PolicyRefused("bad_request", reply.error)
        if not reply.result.get("accepted"):
            raise PolicyRefused(str(reply.result.get("cause", "")), str(reply.result.get("error", "")))
        bench_id = reply.result["id"]
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            b = (self.status().get("details") or {}).get("benchmark") or {}
            if b.get("id") == bench_id and b.get("state") == "done":
                return b
            if b.get("id") == bench_id and b.get("state") == "failed":
                raise PolicyRefused(str(b.get("cause", "")), str(b.get("error", "")))
            time.sleep(poll_s)
        raise TimeoutError(f"the policy server's benchmark of {n} chunks did not finish within {timeout:.0f}s")

    def reset(self) -> None:
        self.node.rpc(self._rpc_key, RESET_METHOD, timeout=self.timeout)
        with self._cv:
            self._chunks.clear()
