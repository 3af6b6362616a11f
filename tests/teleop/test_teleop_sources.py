"""Operator sources: replay, a human episode's motion, the keyboard, and the UDP device adapter."""

import json
import time

import numpy as np
import pytest

from services.teleop import sources as src
from services.teleop.scripted.operator import OperatorSignals
from shared.geometry import axis_angle_to_matrix, make_transform


def _signals(t: float) -> OperatorSignals:
    T = {s: make_transform(axis_angle_to_matrix([0, 0, 1], t), [t, 0.1 * (s == "left"), 1.0]) for s in ("left", "right")}
    return OperatorSignals(t, tracker=T, glove={s: np.full(6, 0.1 + t) for s in ("left", "right")}, pedal=[])


def test_recorded_stream_replays_the_motion(tmp_path):
    rec = src.StreamRecorder()
    for k in range(50):
        rec.add(_signals(k * 0.01))
    path = tmp_path / "op.npz"
    rec.stream().save(str(path))
    replay = src.ReplaySource(src.OperatorStream.load(str(path)))
    replay.begin(True)
    for k in range(0, 49, 7):
        sig = replay.step(10.0 + k * 0.01)
        assert np.allclose(sig.tracker["left"], _signals(k * 0.01).tracker["left"], atol=1e-9)
    sig = replay.step(10.0 + 0.005)  # between samples: interpolated
    assert np.allclose(sig.tracker["right"][:3, 3], [0.005, 0.0, 1.0], atol=1e-9)
    replay.step(11.0)
    assert replay.finished


def test_human_episode_becomes_an_operator_stream():
    from services.controller.hand import HandFK, GloveMapper
    from shared.layout import state_vector

    fk = HandFK()
    q = np.array([1.2, 0.5, 0.7, 0.8, 0.9, 1.0])
    tips = {s: fk.tips(s, q) for s in ("left", "right")}

    class Ep:
        fps = 30.0
        timestamps_ns = np.arange(5) * int(1e9 / 30)
        T_c_w = np.stack([np.eye(4)] * 5)
        state = np.stack([state_vector(make_transform(p=[0.1 * k, 0, 0.5]), tips["left"],
                                       make_transform(p=[-0.1, 0, 0.5]), tips["right"]) for k in range(5)])

    stream = src.OperatorStream.from_human_episode(Ep())
    assert np.allclose(stream.tracker["left"][3][:3, 3], [0.3, 0, 0.5])
    assert np.allclose(GloveMapper().to_joints(stream.glove["left"][0]), q, atol=0.02)


def test_udp_adapter_round_trip_and_malformed_datagrams():
    adapter = src.UdpAdapter(0)
    stand_in = src.UdpStandIn(adapter.port)
    source = src.AdapterSource(adapter)
    try:
        sig = _signals(0.3)
        sig.pedal = [True, False]
        stand_in.send(sig)
        for bad in (b"not json", json.dumps({"v": 1, "type": "tracker", "side": "left", "p": [0, 0], "q": [1, 0, 0, 0]}).encode(),
                    json.dumps({"v": 1, "type": "tracker", "side": "left", "p": [np.nan, 0, 0], "q": [1, 0, 0, 0]}).encode()
                    .replace(b"NaN", b"NaN"), json.dumps({"v": 1, "type": "glove", "side": "left", "angles": [1] * 5}).encode(),
                    b"x" * 4096, json.dumps({"v": 2}).encode()):
            stand_in.send_raw(bad)
        deadline = time.monotonic() + 2
        got = OperatorSignals(0.0)
        while time.monotonic() < deadline:
            s = source.step(0.0)
            got.tracker.update(s.tracker)
            got.glove.update(s.glove)
            got.pedal += s.pedal
            if len(got.tracker) == 2 and len(got.glove) == 2 and len(got.pedal) == 2 and adapter.rejects["malformed"] >= 5:
                break
            time.sleep(0.01)
        assert np.allclose(got.tracker["left"], sig.tracker["left"], atol=1e-9)
        assert np.allclose(got.glove["right"], sig.glove["right"])
        assert got.pedal == [True, False]
        assert adapter.rejects["malformed"] >= 5
    finally:
        stand_in.close()
        adapter.close()


def test_udp_adapter_refuses_non_loopback():
    with pytest.raises(ValueError):
        src.UdpAdapter(0, host="0.0.0.0")


def test_keyboard_source_moves_grasps_and_presses():
    kb = src.KeyboardSource(step_m=0.01)
    start = kb.step(0.0).tracker["right"].copy()
    kb.feed("wwwrg")
    sig = kb.step(0.01)
    assert np.allclose(sig.tracker["right"][:3, 3] - start[:3, 3], [0.03, 0, 0.01])
    assert np.allclose(sig.glove["right"], kb.closed)
    kb.feed("\tp")
    sig = kb.step(0.02)
    assert kb.side == "left" and sig.pedal == [True, False]
