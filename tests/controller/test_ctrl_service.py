"""The controller service on a real router: joint commands at 100 Hz toward camera-frame targets."""

import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from shared import schemas
from shared.geometry import transform_to_pose

pytestmark = [pytest.mark.bus, pytest.mark.slow]


def test_controller_service_tracks_targets_and_survives_bad_ones(bus_cfg, node):
    from services.controller.service import ControllerService
    from services.simulator.core import Simulator
    from shared.service import run_service

    stop = threading.Event()
    th = threading.Thread(target=run_service, args=(ControllerService, bus_cfg, stop, False), daemon=True)
    th.start()
    try:
        assert not node.wait_for(["controller"], timeout=30)
        sim = Simulator(image_size=None)
        sim.reset("pick_up_object", 0)
        cmds: list[schemas.JointCommand] = []
        node.subscribe(node.topics.joint_command, schemas.JointCommand, cmds.append)
        pub_state = node.publisher(node.topics.joint_state, schemas.JointState)
        pub_wrist = node.publisher(node.topics.wrist_target("left"), schemas.WristTarget)
        js = sim.joint_state()
        pub_state.put(schemas.JointState(position=js.position, velocity=js.velocity, sim_time=0.0))
        time.sleep(0.3)
        from services.controller.calibration import HandEyeCalibration

        cal = HandEyeCalibration.factory()
        W = cal.base_to_camera(sim.gt.wrist_pose(sim.data, "left"))
        goal = W.copy()
        goal[:3, 3] += [0.0, 0.04, 0.03]
        p, q = transform_to_pose(goal)
        # garbage on the target topic first: dropped by the codec, counted, the service keeps going
        node.session.put(node.topics.wrist_target("left"), msgpack.packb(["WristTarget", {"junk": 1}]),
                         congestion_control=zenoh.CongestionControl.BLOCK)
        t0 = time.monotonic()
        n0 = len(cmds)
        while time.monotonic() - t0 < 1.0:
            pub_wrist.put(schemas.WristTarget(side="left", position=p, quat_wxyz=q))
            time.sleep(0.02)
        rate = (len(cmds) - n0) / (time.monotonic() - t0)
        assert rate > 60, f"joint commands at {rate:.0f} Hz"
        # FK of the last command: the left wrist reached the camera-frame goal
        from services.controller.robot_model import RobotFK
        from shared.layout import change_frame, hand_pose

        state = change_frame(RobotFK().state(cmds[-1].position), cal.T_cam_base)
        assert np.linalg.norm(hand_pose(state, "left")[0][:3, 3] - goal[:3, 3]) < 0.005
        st = node.rpc(node.topics.rpc("controller"), "status").result
        assert st["rejects"].get("schema", 0) + st["rejects"].get("msgpack", 0) >= 1
        d = st["details"]
        assert d["ticks"] > 50
        # the loop reports how it is scheduled and what it missed (root here: SCHED_FIFO)
        assert d["scheduling"] in ("fifo", "nice", "normal") and d["deadline_misses"] <= d["ticks"]
        assert d["late_starts"] >= 0
    finally:
        stop.set()
        th.join(10)


def test_controller_on_the_sim_clock_commands_once_per_10_ms_of_simulated_time(bus_cfg, node):
    """``clock=sim``: the simulator sets the pace. States at a quarter of real time give one command
    per 10 ms of *simulated* time (not 100 per wall second), and none while simulated time stands."""
    from services.controller.service import ControllerService
    from services.simulator.core import Simulator
    from shared.service import run_service

    stop = threading.Event()
    th = threading.Thread(target=run_service, args=(ControllerService, bus_cfg, stop, False),
                          kwargs={"clock": "sim"}, daemon=True)
    th.start()
    try:
        assert not node.wait_for(["controller"], timeout=30)
        sim = Simulator(image_size=None)
        sim.reset("pick_up_object", 0)
        js = sim.joint_state()
        cmds: list[schemas.JointCommand] = []
        node.subscribe(node.topics.joint_command, schemas.JointCommand, cmds.append)
        pub_state = node.publisher(node.topics.joint_state, schemas.JointState)
        for i in range(51):  # 0.5 s simulated in 2 s of wall time
            pub_state.put(schemas.JointState(position=js.position, velocity=js.velocity, sim_time=0.01 * i))
            time.sleep(0.04)
        time.sleep(0.3)
        n = len(cmds)
        assert 45 <= n <= 52, f"{n} commands for 51 states 10 ms apart (wall-clocked would give ~230)"
        time.sleep(0.5)  # simulated time stands still
        assert len(cmds) == n
        st = node.rpc(node.topics.rpc("controller"), "status").result
        assert st["details"]["clock"] == "sim"
    finally:
        stop.set()
        th.join(10)
