"""Wire codec: msgpack for structured messages, raw bytes + msgpack attachment for frames.

Decoding is strict: a size limit checked before parsing, msgpack with bounded containers, the
schema tag checked, then full pydantic validation (shape, dtype, finiteness). Every failure is a
:class:`DecodeError` with a ``cause`` from :data:`CAUSES`, which :class:`RejectCounter` counts and
logs once per (topic, cause). No pickle, ever.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from typing import Any, TypeVar

import msgpack
import numpy as np
from pydantic import ValidationError

from shared.arrays import ArrayError
from shared.schemas import CameraFrameMeta, Message

log = logging.getLogger("egosteer.codec")

M = TypeVar("M", bound=Message)

#: Why a message was rejected. Stable strings: they are metric labels.
CAUSES = ("oversize", "msgpack", "schema_tag", "schema", "shape", "dtype", "nonfinite", "frame_size", "encoding", "empty")

MSGPACK_ENCODING = "application/msgpack"
FRAME_ENCODING_PREFIX = "image/x-egosteer"


class DecodeError(ValueError):
    def __init__(self, cause: str, msg: str):
        assert cause in CAUSES, cause
        super().__init__(f"{cause}: {msg}")
        self.cause = cause


def encoding_for(schema: type[Message]) -> str:
    """Zenoh encoding string of a structured message: ``application/msgpack;JointState``."""
    return f"{MSGPACK_ENCODING};{schema.__name__}"


def encode(msg: Message) -> bytes:
    """Message -> msgpack bytes ``[schema_name, fields]``."""
    return msgpack.packb([type(msg).__name__, msg.model_dump(mode="python")], use_bin_type=True)


def _unpack(data: bytes, max_bytes: int) -> Any:
    if len(data) == 0:
        raise DecodeError("empty", "empty payload")
    if len(data) > max_bytes:
        raise DecodeError("oversize", f"{len(data)} bytes > limit {max_bytes}")
    try:
        return msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            max_bin_len=max_bytes,
            max_str_len=max_bytes,
            max_array_len=1_000_000,
            max_map_len=100_000,
            max_ext_len=0,
        )
    except Exception as e:  # noqa: BLE001 - truncated, extra data, bad types: all one cause
        raise DecodeError("msgpack", f"{type(e).__name__}: {e}") from None


def _validation_cause(e: ValidationError) -> str:
    for err in e.errors():
        inner = (err.get("ctx") or {}).get("error")
        if isinstance(inner, ArrayError):
            return inner.cause
    return "schema"


def validate(schema: type[M], fields: Any) -> M:
    if not isinstance(fields, dict):
        raise DecodeError("schema", f"expected a map of fields, got {type(fields).__name__}")
    try:
        return schema.model_validate(fields)
    except ValidationError as e:
        raise DecodeError(_validation_cause(e), str(e).splitlines()[0] + ": " + "; ".join(
            f"{'.'.join(map(str, x['loc']))}: {x['msg']}" for x in e.errors()[:3])) from None


def decode(data: bytes | bytearray | memoryview, schema: type[M], max_bytes: int | None = None) -> M:
    """msgpack bytes -> validated message of ``schema``; raises :class:`DecodeError`."""
    obj = _unpack(bytes(data), max_bytes or schema.MAX_BYTES)
    if not (isinstance(obj, list) and len(obj) == 2 and isinstance(obj[0], str)):
        raise DecodeError("schema_tag", "payload is not [schema, fields]")
    if obj[0] != schema.__name__:
        raise DecodeError("schema_tag", f"expected {schema.__name__}, got {obj[0][:64]!r}")
    return validate(schema, obj[1])


def decode_any(data: bytes, schemas: dict[str, type[Message]], max_bytes: int = 4 * 1024 * 1024) -> Message:
    """Decode a message whose schema is named by its own tag (used by the monitor and echo)."""
    obj = _unpack(bytes(data), max_bytes)
    if not (isinstance(obj, list) and len(obj) == 2 and isinstance(obj[0], str)):
        raise DecodeError("schema_tag", "payload is not [schema, fields]")
    schema = schemas.get(obj[0])
    if schema is None:
        raise DecodeError("schema_tag", f"unknown schema {obj[0][:64]!r}")
    return validate(schema, obj[1])


# ------------------------------------------------------------------------------- frames
def frame_encoding(meta: CameraFrameMeta) -> str:
    return f"{FRAME_ENCODING_PREFIX};{meta.encoding}"


def encode_frame_meta(meta: CameraFrameMeta) -> bytes:
    return encode(meta)


def check_frame(array: np.ndarray, meta: CameraFrameMeta) -> None:
    shape = (meta.height, meta.width) if meta.channels == 1 else (meta.height, meta.width, meta.channels)
    if array.dtype != meta.dtype or array.shape not in (shape, (meta.height, meta.width, 1)):
        raise ValueError(f"frame {array.shape} {array.dtype} does not match meta {shape} {meta.dtype}")


def decode_frame(payload: bytes | memoryview, attachment: bytes | None, encoding: str | None = None) -> tuple[np.ndarray, CameraFrameMeta]:
    """Raw payload + msgpack attachment -> (array view, metadata); raises :class:`DecodeError`."""
    if not attachment:
        raise DecodeError("schema", "frame without metadata attachment")
    meta = decode(attachment, CameraFrameMeta)
    if encoding is not None and not encoding.endswith(meta.encoding):
        raise DecodeError("encoding", f"payload encoding {encoding!r} disagrees with meta {meta.encoding!r}")
    if len(payload) != meta.nbytes:
        raise DecodeError("frame_size", f"{len(payload)} bytes, meta says {meta.nbytes}")
    arr = np.frombuffer(payload, dtype=meta.dtype)
    shape = (meta.height, meta.width) if meta.channels == 1 else (meta.height, meta.width, meta.channels)
    arr = arr.reshape(shape)
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        # Depth may legitimately be inf for "no return"; only NaN is garbage.
        if np.isnan(arr).any():
            raise DecodeError("nonfinite", "depth frame contains NaN")
    return arr, meta


# ------------------------------------------------------------------------------- rejects
class RejectCounter:
    """Thread-safe counts of rejected messages by (topic, cause); logs each pair once."""

    def __init__(self, logger: logging.Logger | None = None):
        self._counts: Counter[tuple[str, str]] = Counter()
        self._lock = threading.Lock()
        self._log = logger or log

    def reject(self, topic: str, err: DecodeError | str, detail: str = "") -> None:
        cause = err.cause if isinstance(err, DecodeError) else str(err)
        with self._lock:
            self._counts[(topic, cause)] += 1
            first = self._counts[(topic, cause)] == 1
        if first:
            self._log.warning("dropping message on %s (%s): %s%s", topic, cause, err if isinstance(err, DecodeError) else "", detail)

    def by_cause(self) -> dict[str, int]:
        with self._lock:
            out: Counter[str] = Counter()
            for (_, cause), n in self._counts.items():
                out[cause] += n
            return dict(out)

    def by_topic(self) -> dict[str, dict[str, int]]:
        with self._lock:
            out: dict[str, dict[str, int]] = {}
            for (topic, cause), n in self._counts.items():
                out.setdefault(topic, {})[cause] = n
            return out

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())
