"""Over the bus in real time: simulator, controller, arbiter and recorder services, scripted operator."""

import pytest

pytestmark = [pytest.mark.bus, pytest.mark.slow]


def test_bus_collect_records_a_successful_demonstration(tmp_path):
    from services.teleop.bus_collect import collect_bus
    from services.teleop.recorder import read_robot_shard

    s = collect_bus(["press_button"], 1, seed0=2, out_dir=tmp_path, image_size=(96, 72), keep_failures=True)
    assert len(s.results) == 1
    assert s.shards, "the recorder service wrote a shard"
    ep = read_robot_shard(s.shards[0])[0]
    assert len(ep.episode) > 20 and ep.joint_position.shape[1] == 26
    assert s.results[0].success, s.results[0]


def test_bridge_service_publishes_udp_device_readings(bus_cfg, node):
    import threading
    import time

    import numpy as np

    from services.teleop import sources as src
    from services.teleop.scripted.operator import OperatorSignals
    from services.teleop.service import GloveBridgeService
    from shared import schemas
    from shared.geometry import make_transform
    from shared.service import run_service

    port = src.UdpAdapter(0)
    p = port.port
    port.close()
    stop = threading.Event()
    th = threading.Thread(target=run_service, args=(GloveBridgeService, bus_cfg, stop, False), kwargs={"source": "udp", "port": p},
                          daemon=True)
    th.start()
    got: list = []
    try:
        assert not node.wait_for(["teleop"], timeout=30)
        node.subscribe(node.topics.tracker("left"), schemas.TrackerPose, got.append)
        node.subscribe(node.topics.pedal, schemas.PedalEvent, got.append)
        dev = src.UdpStandIn(p)
        sig = OperatorSignals(0.0, tracker={"left": make_transform(p=[0.1, 0.2, 0.3]), "right": np.eye(4)},
                              glove={"left": np.zeros(6)}, pedal=[True])
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not any(isinstance(g, schemas.PedalEvent) for g in got):
            dev.send(sig)
            time.sleep(0.05)
        dev.send_raw(b"garbage")
        time.sleep(0.2)
        poses = [g for g in got if isinstance(g, schemas.TrackerPose)]
        assert poses and np.allclose(poses[-1].position, [0.1, 0.2, 0.3])
        assert any(isinstance(g, schemas.PedalEvent) for g in got)
        st = node.rpc(node.topics.rpc("teleop"), "status").result
        assert st["details"]["udp"]["rejects"].get("malformed", 0) >= 1
    finally:
        stop.set()
        th.join(10)
