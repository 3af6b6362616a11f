"""Every schema round-trips through the codec (property-based), and validation bites."""

from __future__ import annotations

import types
import typing
from typing import Any, Literal, get_args, get_origin

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from shared import codec, schemas
from shared.arrays import ArraySpec

FIXED = {  # fields whose validity depends on other fields or on geometry
    "quat_wxyz": st.just(np.array([1.0, 0.0, 0.0, 0.0])) | st.just(np.array([0.5, 0.5, -0.5, 0.5])),
    "T_c_w": st.none() | st.just(np.eye(4)),
}


def _array(spec: ArraySpec, fill_none: int = 3) -> st.SearchStrategy:
    """Arrays from a drawn seed and scale: property-based without hypothesis drawing every element
    (a (32, 48) chunk element by element exceeds its data budget)."""
    shape = tuple(s if s is not None else fill_none for s in spec.shape)
    dt = np.dtype(spec.dtype)

    def make(args: tuple[int, float]) -> np.ndarray:
        seed, scale = args
        rng = np.random.default_rng(seed)
        if dt.kind == "f":
            return (rng.standard_normal(shape) * scale).astype(dt)
        if dt.kind == "b":
            return rng.random(shape) < 0.5
        return rng.integers(0, 256, shape).astype(dt)

    return st.tuples(st.integers(0, 2**32 - 1), st.sampled_from([0.0, 1e-6, 1.0, 1e3])).map(make)


def strategy_for(annotation: Any) -> st.SearchStrategy:
    origin = get_origin(annotation)
    if origin is typing.Annotated:
        base, *meta = get_args(annotation)
        spec = next((m for m in meta if isinstance(m, ArraySpec)), None)
        if spec is not None:
            return _array(spec)
        return strategy_for(base)
    if origin in (typing.Union, types.UnionType):
        return st.one_of([strategy_for(a) for a in get_args(annotation)])
    if origin is Literal:
        return st.sampled_from(get_args(annotation))
    if origin is list:
        return st.lists(strategy_for(get_args(annotation)[0]), max_size=3)
    if origin is tuple:
        return st.tuples(*[strategy_for(a) for a in get_args(annotation)])
    if origin is dict:
        k, v = get_args(annotation)
        return st.dictionaries(st.text(min_size=1, max_size=8), strategy_for(v), max_size=3)
    if annotation is type(None):
        return st.none()
    if annotation is bool:
        return st.booleans()
    if annotation is int:
        return st.integers(0, 2**62)
    if annotation is float:
        return st.floats(0, 1, allow_nan=False)
    if annotation is str:
        return st.text(max_size=20)
    if annotation is Any:
        return st.one_of(st.integers(-100, 100), st.text(max_size=5), st.booleans(), st.lists(st.integers(0, 9), max_size=3))
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return model_strategy(annotation)
    raise NotImplementedError(annotation)


def bounded(tp: type, metadata: list) -> st.SearchStrategy:
    """Strategy for an int/float/str field honouring its Field(ge=, gt=, le=, max_length=) bounds."""
    import annotated_types as at

    lo, hi, max_len = None, None, 20
    for m in metadata:
        if isinstance(m, at.Ge):
            lo = m.ge
        elif isinstance(m, at.Gt):
            lo = m.gt + (1 if tp is int else 1e-6)
        elif isinstance(m, at.Le):
            hi = m.le
        elif isinstance(m, at.Lt):
            hi = m.lt - (1 if tp is int else 1e-6)
        elif isinstance(m, at.MaxLen):
            max_len = min(max_len, m.max_length)
    if tp is str:
        return st.text(max_size=max_len)
    if tp is int:
        return st.integers(lo if lo is not None else -(2**40), hi if hi is not None else 2**62)
    return st.floats(lo if lo is not None else -1e6, hi if hi is not None else 1e6, allow_nan=False)


def model_strategy(cls: type[BaseModel]) -> st.SearchStrategy:
    fields = {}
    for name, f in cls.model_fields.items():
        if name in FIXED:
            fields[name] = FIXED[name]
        elif f.annotation in (int, float, str) and f.metadata:
            fields[name] = bounded(f.annotation, f.metadata)
        elif any(isinstance(m, ArraySpec) for m in f.metadata):
            fields[name] = _array(next(m for m in f.metadata if isinstance(m, ArraySpec)))
        else:
            fields[name] = strategy_for(f.annotation)
    if cls is schemas.ActionChunk:
        @st.composite
        def chunk(draw):
            h = draw(st.integers(1, 32))
            d = draw(st.integers(0, h))
            arr = lambda n: _array(ArraySpec((n, 48), "float32"))
            return cls(chunk_id=draw(st.integers(0, 10**9)), start_step=draw(st.integers(0, 10**9)), delay=d, horizon=h,
                       actions=draw(arr(h)), prefix=draw(arr(d)), reference_state=draw(_array(ArraySpec((48,), "float32"))),
                       instruction=draw(st.text(max_size=30)), model_id="m")
        return chunk()
    if cls is schemas.HandTarget:
        return st.builds(cls, side=st.sampled_from(["left", "right"]), joints=_array(ArraySpec((6,)))) | st.builds(
            cls, side=st.sampled_from(["left", "right"]), fingertips=_array(ArraySpec((5, 3))))
    return st.fixed_dictionaries(fields).map(lambda kw: cls(**kw))


def test_catalogue_lists_every_message_class():
    subclasses = {c.__name__ for c in schemas.Message.__subclasses__()}
    assert subclasses <= set(schemas.SCHEMAS)


@pytest.mark.parametrize("name", sorted(schemas.SCHEMAS))
def test_round_trip(name):
    cls = schemas.SCHEMAS[name]

    @settings(max_examples=25, suppress_health_check=[HealthCheck.too_slow], deadline=None)
    @given(model_strategy(cls))
    def check(msg):
        data = codec.encode(msg)
        back = codec.decode(data, cls)
        assert back == msg
        assert codec.decode_any(data, schemas.SCHEMAS) == msg
        # JSON mode (for HTTP APIs) is also valid input
        assert cls.model_validate(msg.model_dump(mode="json")) == msg

    check()


def test_validation_rejects_bad_arrays_and_poses():
    with pytest.raises(ValueError, match="NaN"):
        schemas.JointCommand(position=[np.nan] + [0.0] * 25)
    with pytest.raises(ValueError, match="shape"):
        schemas.JointCommand(position=[0.0] * 25)
    with pytest.raises(ValueError, match="unit norm"):
        schemas.TrackerPose(side="left", position=[0, 0, 0], quat_wxyz=[2, 0, 0, 0])
    with pytest.raises(ValueError, match="rigid"):
        schemas.CameraFrameMeta(camera="head", width=4, height=4, encoding="rgb8", K=np.eye(3), T_c_w=np.ones((4, 4)))
    with pytest.raises(ValueError, match="exactly one"):
        schemas.HandTarget(side="left")
    with pytest.raises(ValueError, match="prefix"):
        schemas.ActionChunk(chunk_id=0, start_step=0, delay=4, horizon=32, actions=np.zeros((32, 48), np.float32),
                            prefix=np.zeros((3, 48), np.float32), reference_state=np.zeros(48, np.float32))
    with pytest.raises(ValueError):
        schemas.JointState(position=np.zeros(26), velocity=np.zeros(26), unknown_field=1)
