"""Watch the bus: per-topic rate, bandwidth, latency, decode errors, and the services alive.

:class:`BusMonitor` is the library core (no terminal); ``egosteer monitor`` renders it with rich,
``--once`` prints one snapshot for scripts, ``egosteer echo`` prints decoded messages, and
``--rerun FILE.rrd`` logs frames and poses to a Rerun recording.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from shared import codec
from shared.bus.node import Node
from shared.bus.topics import Topics, spec_for
from shared.schemas import SCHEMAS, CameraFrameMeta, Message, ServiceStatus
from shared.service import Service

WINDOW_S = 5.0
TEXT_MAX_BYTES = 8192


@dataclass
class TopicStats:
    key: str
    count: int = 0
    bytes: int = 0
    errors: int = 0
    last_error: str = ""
    schema: str = ""
    first_seen: float = 0.0
    last_seen: float = 0.0
    window: deque = field(default_factory=lambda: deque(maxlen=4096))  # (t_mono, nbytes, latency_s | None)

    def snapshot(self, now: float) -> dict[str, Any]:
        recent = [w for w in self.window if now - w[0] <= WINDOW_S]
        span = min(WINDOW_S, max(now - self.first_seen, 1e-3))
        lats = [w[2] for w in recent if w[2] is not None]
        return {
            "topic": self.key,
            "schema": self.schema,
            "count": self.count,
            "rate_hz": len(recent) / span,
            "bytes_per_s": sum(w[1] for w in recent) / span,
            "latency_p50_ms": float(np.percentile(lats, 50)) * 1e3 if lats else None,
            "latency_p99_ms": float(np.percentile(lats, 99)) * 1e3 if lats else None,
            "last_seen_s": now - self.last_seen,
            "errors": self.errors,
            "last_error": self.last_error,
        }


@dataclass
class ServiceInfo:
    service: str
    instance: str
    alive: bool
    since: float
    status: ServiceStatus | None = None


class BusMonitor:
    """Subscribes to everything in one namespace and keeps statistics; thread-safe snapshots."""

    def __init__(self, node: Node, on_message: Callable[[str, Any, Any], None] | None = None):
        self.node = node
        self._lock = threading.Lock()
        self.topics: dict[str, TopicStats] = {}
        self.services: dict[tuple[str, str], ServiceInfo] = {}
        self._on_message = on_message
        t = node.topics
        node.session.declare_subscriber(t.everything, self._on_sample)
        self._alive_sub = node.session.liveliness().declare_subscriber(t.alive_all, self._on_alive, history=True)

    # --------------------------------------------------------------- callbacks
    def _decode(self, key: str, sample: Any) -> tuple[str, Any, int | None]:
        """(schema name, decoded object, stamp_ns) or raises DecodeError."""
        enc = str(sample.encoding)
        payload = sample.payload.to_bytes()
        if enc.startswith(codec.FRAME_ENCODING_PREFIX):
            att = sample.attachment.to_bytes() if sample.attachment is not None else None
            arr, meta = codec.decode_frame(payload, att, enc)
            return "frame:" + meta.encoding, (arr, meta), meta.stamp_ns
        spec = spec_for(key)
        if spec is not None and spec.schema is None and spec.kind == "msg":
            if len(payload) > TEXT_MAX_BYTES:
                raise codec.DecodeError("oversize", f"{len(payload)} bytes of text")
            try:
                return "text", payload.decode("utf-8"), None
            except UnicodeDecodeError:
                raise codec.DecodeError("encoding", "not utf-8") from None
        if spec is not None and spec.schema is not None and spec.kind == "msg":
            msg = codec.decode(payload, spec.schema)  # the topic's own schema and size limit
        else:
            msg = codec.decode_any(payload, SCHEMAS)
        return type(msg).__name__, msg, msg.stamp_ns

    def _on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        now = time.monotonic()
        nbytes = len(sample.payload)
        schema, obj, lat = "", None, None
        err = None
        try:
            schema, obj, stamp = self._decode(key, sample)
            if stamp:
                lat = max(0.0, (time.time_ns() - stamp) / 1e9)
        except codec.DecodeError as e:
            err = e
            self.node.rejects.reject(key, e)
        with self._lock:
            st = self.topics.get(key)
            if st is None:
                st = self.topics[key] = TopicStats(key=key, first_seen=now)
            st.count += 1
            st.bytes += nbytes
            st.last_seen = now
            st.window.append((now, nbytes, lat))
            if err is not None:
                st.errors += 1
                st.last_error = err.cause
            else:
                st.schema = schema
            if isinstance(obj, ServiceStatus):
                info = self.services.get((obj.service, obj.instance))
                if info is not None:
                    info.status = obj
        if err is None and self._on_message is not None:
            try:
                self._on_message(key, schema, obj)
            except Exception:  # noqa: BLE001
                self.node.handler_errors[key] += 1

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        parsed = Topics.parse_alive(str(sample.key_expr))
        if not parsed:
            return
        _, service, instance = parsed
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            info = self.services.get((service, instance))
            if info is None:
                self.services[(service, instance)] = ServiceInfo(service, instance, alive, time.monotonic())
            else:
                info.alive, info.since = alive, time.monotonic()

    # --------------------------------------------------------------- snapshots
    def snapshot(self) -> dict[str, Any]:
        now = time.monotonic()
        with self._lock:
            topics = [st.snapshot(now) for st in sorted(self.topics.values(), key=lambda s: s.key)]
            services = [
                {
                    "service": i.service,
                    "instance": i.instance,
                    "alive": i.alive,
                    "for_s": now - i.since,
                    "state": i.status.state if i.status else "",
                    "rejects": sum(i.status.rejects.values()) if i.status else 0,
                    "rejects_by_cause": dict(i.status.rejects) if i.status else {},
                }
                for i in sorted(self.services.values(), key=lambda i: (i.service, i.instance))
            ]
        return {"topics": topics, "services": services, "decode_errors": self.node.rejects.by_cause()}


def _fmt_rate(b: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if b < 1024 or unit == "GB":
            return f"{b:.0f} {unit}/s" if unit == "B" else f"{b:.1f} {unit}/s"
        b /= 1024
    return ""


def render(snap: dict[str, Any], prefix: str = "") -> Any:
    """A rich renderable of a snapshot: services then topics."""
    from rich.console import Group
    from rich.table import Table

    svc = Table(title="services", expand=False)
    for col in ("service", "instance", "alive", "for", "state", "rejects"):
        svc.add_column(col)
    for s in snap["services"]:
        svc.add_row(s["service"], s["instance"], "[green]yes[/]" if s["alive"] else "[red]gone[/]",
                    f"{s['for_s']:.0f}s", s["state"], str(s["rejects"]))
    top = Table(title="topics", expand=False)
    for col in ("topic", "schema", "rate", "bandwidth", "latency p50", "p99", "last seen", "errors"):
        top.add_column(col, justify="right" if col not in ("topic", "schema") else "left")
    for t in snap["topics"]:
        lat = f"{t['latency_p50_ms']:.2f} ms" if t["latency_p50_ms"] is not None else "-"
        p99 = f"{t['latency_p99_ms']:.2f} ms" if t["latency_p99_ms"] is not None else "-"
        err = f"[red]{t['errors']} ({t['last_error']})[/]" if t["errors"] else "0"
        top.add_row(t["topic"].removeprefix(prefix), t["schema"], f"{t['rate_hz']:.1f} Hz", _fmt_rate(t["bytes_per_s"]),
                    lat, p99, f"{t['last_seen_s']:.1f}s", err)
    return Group(svc, top)


def render_text(snap: dict[str, Any], prefix: str = "") -> str:
    """Plain-text snapshot for ``--once`` in scripts (stable, grep-able)."""
    lines = ["SERVICES"]
    for s in snap["services"]:
        causes = ", ".join(f"{k.rsplit('/', 1)[-1]} {v}" for k, v in sorted(s.get("rejects_by_cause", {}).items()))
        lines.append(f"  {s['service']:<16} {s['instance']:<28} {'alive' if s['alive'] else 'gone':<6} {s['state']:<9} "
                     f"rejects={s['rejects']}" + (f" ({causes})" if causes else ""))
    lines.append("TOPICS")
    for t in snap["topics"]:
        lat = f"{t['latency_p50_ms']:.2f}ms" if t["latency_p50_ms"] is not None else "-"
        lines.append(f"  {t['topic'].removeprefix(prefix):<34} {t['schema']:<16} {t['rate_hz']:7.1f}Hz {_fmt_rate(t['bytes_per_s']):>12} p50={lat:<9} errors={t['errors']}")
    return "\n".join(lines)


def summarize(obj: Any) -> Any:
    """Human-readable form of a decoded message for ``egosteer echo``."""
    if isinstance(obj, tuple) and len(obj) == 2 and isinstance(obj[1], CameraFrameMeta):
        arr, meta = obj
        return {"frame": f"{meta.camera} {meta.encoding} {meta.width}x{meta.height}", "seq": meta.seq,
                "min": float(np.min(arr)), "max": float(np.max(arr))}
    if isinstance(obj, Message):
        out = {}
        for k, v in obj.__dict__.items():
            if isinstance(v, np.ndarray):
                out[k] = np.round(v, 4).tolist() if v.size <= 16 else f"array{v.shape} {v.dtype} [{v.min():.3g}, {v.max():.3g}]"
            elif isinstance(v, Message):
                out[k] = summarize(v)
            else:
                out[k] = v
        return out
    return obj


class RerunLogger:
    """Logs frames, poses, joint states and action chunks to a .rrd file (throttled per topic)."""

    def __init__(self, path: str, max_hz: float = 10.0):
        import rerun as rr

        self.rr = rr
        rr.init("egosteer_monitor", spawn=False)
        rr.save(path)
        self._last: dict[str, float] = {}
        self._period = 1.0 / max_hz
        self._lock = threading.Lock()

    def __call__(self, key: str, schema: str, obj: Any) -> None:
        rr = self.rr
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(key, 0.0) < self._period:
                return
            self._last[key] = now
            path = key.split("/", 2)[-1]
            rr.set_time("wall", timestamp=time.time())
            if schema.startswith("frame:"):
                arr, meta = obj
                if meta.encoding in ("rgb8", "bgr8"):
                    rr.log(path, rr.Image(arr if meta.encoding == "rgb8" else arr[..., ::-1]))
                else:
                    rr.log(path, rr.DepthImage(arr, meter=1.0 if meta.encoding == "depth32f" else 1000.0))
            elif schema in ("TrackerPose", "WristTarget"):
                w, x, y, z = obj.quat_wxyz
                rr.log(path, rr.Transform3D(translation=obj.position, quaternion=rr.Quaternion(xyzw=[x, y, z, w])))
            elif schema == "JointState":
                rr.log(path, rr.Scalars(obj.position))
            elif schema == "ActionChunk":
                from shared.layout import LEFT, RIGHT, to_absolute

                absolute = to_absolute(obj.reference_state, obj.actions)
                rr.log(path, rr.LineStrips3D([absolute[:, LEFT.wrist_pos], absolute[:, RIGHT.wrist_pos]]))


class MonitorService(Service):
    """Headless monitor in the stack: keeps statistics, serves them on ``rpc/monitor``, optional Rerun log."""

    name = "monitor"

    def start(self) -> None:
        rrd = self.options.get("rerun")
        self.monitor = BusMonitor(self.node, on_message=RerunLogger(rrd) if rrd else None)

    def status_details(self) -> dict[str, Any]:
        snap = self.monitor.snapshot()
        return {"topics": len(snap["topics"]), "services_alive": sum(s["alive"] for s in snap["services"]),
                "decode_errors": snap["decode_errors"]}

    def rpc_methods(self):
        return {"snapshot": lambda params: self.monitor.snapshot()}
