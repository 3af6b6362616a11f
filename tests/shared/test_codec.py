"""Strict decoding: every kind of garbage is rejected with its cause, counted, logged once."""

import logging

import msgpack
import numpy as np
import pytest

from shared import codec
from shared.schemas import CameraFrameMeta, JointCommand, JointState, TrackerPose


def good_cmd() -> bytes:
    return codec.encode(JointCommand(position=np.zeros(26)))


def cause_of(data: bytes, schema=JointCommand) -> str:
    with pytest.raises(codec.DecodeError) as e:
        codec.decode(data, schema)
    return e.value.cause


def test_good_message_decodes():
    assert codec.decode(good_cmd(), JointCommand).position.shape == (26,)


def test_rejects_by_cause():
    data = good_cmd()
    assert cause_of(b"") == "empty"
    assert cause_of(b"\xc1\xff garbage") == "msgpack"
    assert cause_of(data[: len(data) // 2]) == "msgpack"  # truncated
    assert cause_of(data + b"\x00") == "msgpack"  # trailing bytes
    assert cause_of(codec.encode(JointState(position=np.zeros(26), velocity=np.zeros(26)))) == "schema_tag"
    assert cause_of(msgpack.packb({"not": "a message"})) == "schema_tag"
    assert cause_of(msgpack.packb(["JointCommand", {"position": "x"}])) in ("shape", "dtype", "schema")
    fields = JointCommand(position=np.zeros(26)).model_dump()
    fields["position"] = {"nd": ["<f8", [25]], "b": np.zeros(25).tobytes()}
    assert cause_of(msgpack.packb(["JointCommand", fields])) == "shape"
    fields["position"] = {"nd": ["<f8", [26]], "b": np.zeros(25).tobytes()}  # header lies about size
    assert cause_of(msgpack.packb(["JointCommand", fields])) == "shape"
    fields["position"] = {"nd": ["|O", [26]], "b": b"\x00" * 208}
    assert cause_of(msgpack.packb(["JointCommand", fields])) in ("dtype", "shape")
    fields["position"] = {"nd": ["<f8", [26]], "b": np.full(26, np.nan).tobytes()}
    assert cause_of(msgpack.packb(["JointCommand", fields])) == "nonfinite"
    assert cause_of(b"\x92" + b"\x00" * (JointCommand.MAX_BYTES + 1)) == "oversize"
    bad_pose = TrackerPose(side="left", position=np.zeros(3), quat_wxyz=np.array([1.0, 0, 0, 0])).model_dump()
    bad_pose["position"] = {"nd": ["<f8", [3]], "b": np.array([0, np.inf, 0.0]).tobytes()}
    assert cause_of(msgpack.packb(["TrackerPose", bad_pose]), TrackerPose) == "nonfinite"


def test_decoder_refuses_pickle_and_ext_types():
    import pickle

    assert cause_of(pickle.dumps({"position": [0.0] * 26})) in ("msgpack", "schema_tag")
    assert cause_of(msgpack.packb(msgpack.ExtType(1, b"x"))) == "msgpack"


def frame(h=4, w=6, enc="rgb8"):
    meta = CameraFrameMeta(camera="head", width=w, height=h, encoding=enc, K=np.eye(3))
    arr = np.zeros((h, w, 3), np.uint8) if enc == "rgb8" else np.ones((h, w), np.float32)
    return arr, meta


def test_frames_round_trip_and_rejects():
    arr, meta = frame()
    out, meta2 = codec.decode_frame(arr.tobytes(), codec.encode(meta), codec.frame_encoding(meta))
    assert out.shape == (4, 6, 3) and meta2 == meta
    with pytest.raises(codec.DecodeError, match="frame_size"):
        codec.decode_frame(arr.tobytes()[:-1], codec.encode(meta))
    with pytest.raises(codec.DecodeError):
        codec.decode_frame(arr.tobytes(), None)
    with pytest.raises(codec.DecodeError, match="encoding"):
        codec.decode_frame(arr.tobytes(), codec.encode(meta), "image/x-egosteer;depth32f")
    d, dmeta = frame(enc="depth32f")
    d[0, 0] = np.nan
    with pytest.raises(codec.DecodeError, match="nonfinite"):
        codec.decode_frame(d.tobytes(), codec.encode(dmeta))
    with pytest.raises(ValueError):
        codec.check_frame(np.zeros((4, 6), np.uint8), meta)


def test_reject_counter_counts_and_logs_once(caplog):
    rc = codec.RejectCounter(logging.getLogger("t"))
    with caplog.at_level(logging.WARNING):
        for _ in range(5):
            rc.reject("a", codec.DecodeError("msgpack", "x"))
        rc.reject("a", codec.DecodeError("nonfinite", "y"))
        rc.reject("b", codec.DecodeError("msgpack", "z"))
    assert rc.by_cause() == {"msgpack": 6, "nonfinite": 1}
    assert rc.by_topic() == {"a": {"msgpack": 5, "nonfinite": 1}, "b": {"msgpack": 1}}
    assert rc.total == 7
    assert len([r for r in caplog.records if "dropping" in r.message]) == 3
