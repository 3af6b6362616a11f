"""A pydantic field type for numpy arrays with a declared shape and dtype.

On the wire (msgpack) an array is ``{"nd": [dtype, shape], "b": raw bytes}``: compact, no pickle,
and exact. Validation accepts that form, a numpy array or nested lists, then checks dtype, shape
(``None`` matches any size on that axis) and finiteness, so a NaN pose never reaches the robot.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from pydantic import GetCoreSchemaHandler
from pydantic_core import core_schema

_ALLOWED_DTYPES = {"float32", "float64", "uint8", "uint16", "int32", "int64", "bool"}
MAX_ARRAY_BYTES = 64 * 1024 * 1024


class ArrayError(ValueError):
    """Raised for arrays of the wrong shape, dtype or with non-finite values."""

    def __init__(self, cause: str, msg: str):
        super().__init__(msg)
        self.cause = cause


@dataclass(frozen=True)
class ArraySpec:
    shape: tuple[int | None, ...]
    dtype: str = "float64"
    finite: bool = True

    def coerce(self, value: Any) -> np.ndarray:
        if isinstance(value, dict) and "nd" in value and "b" in value:
            try:
                dtype_s, shape = value["nd"]
                dtype = np.dtype(dtype_s)
                shape = tuple(int(s) for s in shape)
            except Exception as e:  # noqa: BLE001 - any malformed header is one cause
                raise ArrayError("shape", f"malformed array header: {e}") from None
            if dtype.name not in _ALLOWED_DTYPES:
                raise ArrayError("dtype", f"dtype {dtype.name} not allowed")
            raw = value["b"]
            if not isinstance(raw, (bytes, bytearray, memoryview)):
                raise ArrayError("shape", "array payload is not bytes")
            n = int(np.prod(shape)) if shape else 1
            if any(s < 0 for s in shape) or n * dtype.itemsize != len(raw) or len(raw) > MAX_ARRAY_BYTES:
                raise ArrayError("shape", f"array bytes ({len(raw)}) do not match {shape} {dtype.name}")
            arr = np.frombuffer(bytes(raw), dtype=dtype).reshape(shape)
        else:
            try:
                arr = np.asarray(value)
            except Exception as e:  # noqa: BLE001
                raise ArrayError("shape", f"not an array: {e}") from None
            if arr.dtype == object:
                raise ArrayError("shape", "ragged or non-numeric array")
        if arr.size == 0 and arr.ndim == 1 and len(self.shape) > 1 and all(s is not None for s in self.shape[1:]):
            arr = arr.reshape((0, *self.shape[1:]))  # JSON/lists lose the shape of an empty array
        want = np.dtype(self.dtype)
        if arr.dtype != want:
            if arr.dtype.kind not in "biuf" or (want.kind in "iu" and arr.dtype.kind == "f"):
                raise ArrayError("dtype", f"expected {want.name}, got {arr.dtype.name}")
            arr = arr.astype(want)
        if arr.ndim != len(self.shape) or any(s is not None and s != a for s, a in zip(self.shape, arr.shape)):
            raise ArrayError("shape", f"expected shape {self.shape}, got {arr.shape}")
        if self.finite and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise ArrayError("nonfinite", "array contains NaN or Inf")
        return arr

    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> core_schema.CoreSchema:
        def validate(v: Any) -> np.ndarray:
            return self.coerce(v)

        def serialize(arr: np.ndarray, info: core_schema.SerializationInfo) -> Any:
            if info.mode == "json":
                return arr.tolist()
            a = np.ascontiguousarray(arr)
            return {"nd": [a.dtype.str, list(a.shape)], "b": a.tobytes()}

        return core_schema.no_info_plain_validator_function(
            validate,
            serialization=core_schema.plain_serializer_function_ser_schema(serialize, info_arg=True),
            json_schema_input_schema=core_schema.list_schema(),
        )


def Array(*shape: int | None, dtype: str = "float64", finite: bool = True) -> Any:
    """``Array(3)`` -> a float64 vector of 3; ``Array(None, 48, dtype="float32")`` -> (n, 48)."""
    return Annotated[np.ndarray, ArraySpec(tuple(shape), dtype, finite)]
