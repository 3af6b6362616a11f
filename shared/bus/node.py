"""Typed publish/subscribe/query helpers over one Zenoh session.

A :class:`Node` is what a service holds: it owns the session (opened by the factory), a
:class:`~shared.codec.RejectCounter`, and every declared entity, and undeclares them on close.
Subscriber callbacks receive validated messages only; anything malformed is dropped, counted
and logged once, and an exception in a user callback never propagates into Zenoh's thread.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any, Generic, TypeVar

import numpy as np

from shared import codec
from shared.bus.config import BusConfig
from shared.bus.session import open_session
from shared.bus.topics import Topics
from shared.schemas import CameraFrameMeta, Message, RpcReply, RpcRequest

log = logging.getLogger("egosteer.bus")
M = TypeVar("M", bound=Message)


class TypedPublisher(Generic[M]):
    def __init__(self, node: "Node", key: str, schema: type[M], express: bool = False):
        import zenoh

        self.key, self.schema = key, schema
        self._pub = node.session.declare_publisher(
            key,
            encoding=zenoh.Encoding(codec.encoding_for(schema)),
            congestion_control=zenoh.CongestionControl.DROP,
            express=express,
        )
        self.sent = 0

    def put(self, msg: M) -> None:
        if not isinstance(msg, self.schema):
            raise TypeError(f"{self.key} carries {self.schema.__name__}, not {type(msg).__name__}")
        self._pub.put(codec.encode(msg))
        self.sent += 1

    def undeclare(self) -> None:
        self._pub.undeclare()


class FramePublisher:
    """Raw frames as payload (in shared memory when enabled), metadata as msgpack attachment."""

    def __init__(self, node: "Node", key: str):
        import zenoh

        self.key = key
        self._node = node
        self._pub = node.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP)
        self.sent = 0

    def put(self, array: np.ndarray, meta: CameraFrameMeta) -> None:
        codec.check_frame(array, meta)
        data = np.ascontiguousarray(array)
        payload: Any
        provider = self._node.shm_provider()
        if provider is not None:
            import zenoh.shm as zshm

            try:
                buf = provider.alloc(data.nbytes, zshm.GarbageCollect(zshm.Defragment()))
                buf[:] = memoryview(data).cast("B")
                payload = buf
            except Exception as e:  # noqa: BLE001 - pool exhausted: fall back to a copy over TCP
                log.debug("shm alloc failed (%s); sending over the wire", e)
                payload = data.tobytes()
        else:
            payload = data.tobytes()
        import zenoh

        self._pub.put(payload, encoding=zenoh.Encoding(codec.frame_encoding(meta)), attachment=codec.encode_frame_meta(meta))
        self.sent += 1

    def undeclare(self) -> None:
        self._pub.undeclare()


class Node:
    """A service's handle on the bus."""

    def __init__(self, service: str, cfg: BusConfig | None = None, instance: str | None = None, session: Any = None):
        self.cfg = cfg or BusConfig.from_env()
        self.service = service
        self.instance = instance or f"{socket.gethostname()}-{os.getpid()}"
        self.topics = Topics(self.cfg.robot_id)
        self.session = session if session is not None else open_session(self.cfg)
        self._own_session = session is None
        self.rejects = codec.RejectCounter(logging.getLogger(f"egosteer.{service}"))
        self.handler_errors: Counter[str] = Counter()
        self._entities: list[Any] = []
        self._shm = None
        self._shm_lock = threading.Lock()
        self._closed = False

    # ------------------------------------------------------------------ publishing
    def publisher(self, key: str, schema: type[M], express: bool = False) -> TypedPublisher[M]:
        p = TypedPublisher(self, key, schema, express)
        self._entities.append(p)
        return p

    def frame_publisher(self, key: str) -> FramePublisher:
        p = FramePublisher(self, key)
        self._entities.append(p)
        return p

    def put_text(self, key: str, text: str) -> None:
        import zenoh

        self.session.put(key, text.encode("utf-8"), encoding=zenoh.Encoding.TEXT_PLAIN)

    def shm_provider(self):
        if not self.cfg.shm:
            return None
        with self._shm_lock:
            if self._shm is None:
                try:
                    import zenoh.shm as zshm

                    self._shm = zshm.ShmProvider.default_backend(self.cfg.shm_pool_bytes)
                except Exception as e:  # noqa: BLE001 - e.g. no /dev/shm in a container
                    log.warning("shared memory unavailable (%s); frames go over TCP", e)
                    self.cfg = self.cfg.with_(shm=False)
                    return None
            return self._shm

    # ------------------------------------------------------------------ subscribing
    def _guard(self, key: str, fn: Callable[..., None], *args: Any) -> None:
        try:
            fn(*args)
        except Exception:  # noqa: BLE001 - never let a handler kill Zenoh's callback thread
            self.handler_errors[key] += 1
            if self.handler_errors[key] == 1:
                log.exception("handler for %s raised; further errors are only counted", key)

    def subscribe(self, key: str, schema: type[M], callback: Callable[[M], None], max_bytes: int | None = None) -> Any:
        """Subscribe with validation: ``callback`` only ever sees a valid ``schema`` instance."""

        def on_sample(sample: Any) -> None:
            topic = str(sample.key_expr)
            try:
                msg = codec.decode(sample.payload.to_bytes(), schema, max_bytes)
            except codec.DecodeError as e:
                self.rejects.reject(topic, e)
                return
            self._guard(topic, callback, msg)

        sub = self.session.declare_subscriber(key, on_sample)
        self._entities.append(sub)
        return sub

    def subscribe_frames(self, key: str, callback: Callable[[np.ndarray, CameraFrameMeta, str], None]) -> Any:
        """``callback(array, meta, key)``; the array is a read-only view valid during the call."""

        def on_sample(sample: Any) -> None:
            topic = str(sample.key_expr)
            try:
                att = sample.attachment.to_bytes() if sample.attachment is not None else None
                arr, meta = codec.decode_frame(sample.payload.to_bytes(), att, str(sample.encoding))
            except codec.DecodeError as e:
                self.rejects.reject(topic, e)
                return
            self._guard(topic, callback, arr, meta, topic)

        sub = self.session.declare_subscriber(key, on_sample)
        self._entities.append(sub)
        return sub

    def subscribe_text(self, key: str, callback: Callable[[str], None], max_bytes: int = 8192) -> Any:
        def on_sample(sample: Any) -> None:
            topic = str(sample.key_expr)
            raw = sample.payload.to_bytes()
            if len(raw) > max_bytes:
                self.rejects.reject(topic, codec.DecodeError("oversize", f"{len(raw)} bytes"))
                return
            try:
                text = raw.decode("utf-8")
            except UnicodeDecodeError:
                self.rejects.reject(topic, codec.DecodeError("encoding", "not utf-8"))
                return
            self._guard(topic, callback, text)

        sub = self.session.declare_subscriber(key, on_sample)
        self._entities.append(sub)
        return sub

    # ------------------------------------------------------------------ rpc
    def queryable(self, key: str, handler: Callable[[RpcRequest], RpcReply]) -> Any:
        """Serve :class:`RpcRequest` -> :class:`RpcReply`; bad requests get an error reply, not silence."""

        def on_query(query: Any) -> None:
            # ``with query`` finalises the query right after the reply: if anything kept a
            # reference alive (e.g. an exception traceback held by a log handler), the caller
            # would otherwise wait for its timeout instead of getting the error reply.
            with query:
                topic = str(query.key_expr)
                try:
                    if query.payload is None:
                        req = RpcRequest(method="status")
                    else:
                        req = codec.decode(query.payload.to_bytes(), RpcRequest)
                except codec.DecodeError as e:
                    self.rejects.reject(topic, e)
                    query.reply(query.key_expr, codec.encode(RpcReply(ok=False, error=f"bad request: {e}")))
                    return
                try:
                    reply = handler(req)
                except Exception as e:  # noqa: BLE001
                    self.handler_errors[topic] += 1
                    log.error("rpc %s.%s failed: %s: %s", key, req.method, type(e).__name__, e)
                    reply = RpcReply(ok=False, error=f"{type(e).__name__}: {e}")
                query.reply(query.key_expr, codec.encode(reply))

        q = self.session.declare_queryable(key, on_query)
        self._entities.append(q)
        return q

    def rpc(self, key: str, method: str, params: dict[str, Any] | None = None, timeout: float = 5.0) -> RpcReply:
        """Call a queryable; raises TimeoutError when nobody answers."""
        payload = codec.encode(RpcRequest(method=method, params=params or {}))
        deadline = time.monotonic() + timeout
        # A get with no matching queryable returns at once (e.g. the service is still starting or
        # its declaration has not propagated yet), so retry until the deadline.
        while True:
            remaining = deadline - time.monotonic()
            for reply in self.session.get(key, payload=payload, timeout=max(remaining, 0.05)):
                if reply.ok is not None:
                    return codec.decode(reply.ok.payload.to_bytes(), RpcReply)
                raise RuntimeError(f"rpc {key}.{method}: error reply {reply.err.payload.to_bytes()[:200]!r}")
            if time.monotonic() + 0.05 >= deadline:
                break
            time.sleep(0.05)
        raise TimeoutError(f"no service answered {key} ({method}) within {timeout:.1f}s")

    # ------------------------------------------------------------------ liveliness
    def declare_alive(self) -> Any:
        token = self.session.liveliness().declare_token(self.topics.alive(self.service, self.instance))
        self._entities.append(token)
        return token

    def alive_services(self, timeout: float = 1.0) -> list[tuple[str, str]]:
        """(service, instance) of every live token in this namespace."""
        out = []
        for reply in self.session.liveliness().get(self.topics.alive_all, timeout=timeout):
            if reply.ok is not None:
                parsed = Topics.parse_alive(str(reply.ok.key_expr))
                if parsed:
                    out.append((parsed[1], parsed[2]))
        return sorted(set(out))

    def wait_for(self, services: list[str], timeout: float = 30.0) -> list[str]:
        """Block until every named service has a liveliness token; returns the missing ones."""
        deadline = time.monotonic() + timeout
        missing = list(services)
        while time.monotonic() < deadline:
            alive = {s for s, _ in self.alive_services(timeout=0.5)}
            missing = [s for s in services if s not in alive]
            if not missing:
                return []
            time.sleep(0.1)
        return missing

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for e in reversed(self._entities):
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001 - already gone with the session
                pass
        self._entities.clear()
        if self._own_session:
            try:
                self.session.close()
            except Exception:  # noqa: BLE001
                pass

    def __enter__(self) -> "Node":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
