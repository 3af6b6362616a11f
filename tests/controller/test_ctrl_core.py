"""The controller core: hand-eye calibration and forward shift applied once, staleness, bad targets."""

import numpy as np
import pytest

from services.controller.calibration import HandEyeCalibration
from services.controller.core import Controller, ControllerConfig
from services.simulator import robot_mjcf as rm
from shared.geometry import invert_transform, make_transform


@pytest.fixture(scope="module")
def ctrl(calibration, retargeter):
    return Controller(calibration, ControllerConfig(), retargeter)


def test_calibration_round_trip_and_shift(calibration):
    T = make_transform(p=np.array([0.05, 0.1, 0.6]))
    flange = calibration.flange_in_base(T)
    assert np.allclose(calibration.wrist_in_camera(flange), T, atol=1e-12)
    # the wrist frame sits WRIST_FORWARD_SHIFT ahead of the flange along its +z
    wrist_base = calibration.T_base_cam @ T
    assert np.allclose(flange[:3, 3] + flange[:3, 2] * rm.WRIST_FORWARD_SHIFT, wrist_base[:3, 3])
    d = HandEyeCalibration.from_dict(calibration.to_dict())
    assert np.allclose(d.T_base_cam, calibration.T_base_cam)
    with pytest.raises(ValueError):
        HandEyeCalibration(np.eye(4) * 2, 0.03)


def test_factory_calibration_matches_the_simulator_camera(calibration):
    from services.simulator.core import Simulator

    sim = Simulator(image_size=None)
    sim.reset("pick_up_object", 0)
    _, T_c_w = sim.camera_calibration("head")
    assert np.allclose(calibration.T_base_cam, invert_transform(T_c_w), atol=1e-9)


def test_camera_frame_target_is_reached(ctrl):
    ctrl.reset(np.concatenate([ctrl.ik.home(), np.zeros(12)]), 0.0)
    W = ctrl.commanded_wrist("left")
    goal = W.copy()
    goal[:3, 3] += [0.03, -0.02, 0.04]  # camera frame: right, up, farther
    t = 0.0
    for _ in range(200):
        ctrl.set_wrist_target("left", goal, t)
        ctrl.tick(t)
        t += 0.01
    assert np.linalg.norm(ctrl.commanded_wrist("left")[:3, 3] - goal[:3, 3]) < 0.002


def test_stale_targets_hold_the_last_pose(ctrl):
    ctrl.reset(np.concatenate([ctrl.ik.home(), np.zeros(12)]), 0.0)
    W = ctrl.commanded_wrist("right")
    goal = W.copy()
    goal[:3, 3] += [0.0, 0.0, 0.3]  # far: takes a while to get there
    ctrl.set_wrist_target("right", goal, 0.0)
    t = 0.0
    for _ in range(40):  # the target is never refreshed: it goes stale after 0.25 s
        ctrl.tick(t)
        t += 0.01
    held = ctrl.commanded_wrist("right")[:3, 3].copy()
    for _ in range(50):
        ctrl.tick(t)
        t += 0.01
    assert np.linalg.norm(ctrl.commanded_wrist("right")[:3, 3] - held) < 1e-3, "stopped where it was"
    assert np.linalg.norm(held - goal[:3, 3]) > 0.05, "did not keep chasing the old target"
    assert ctrl.counts["stale_wrist"] >= 1


def test_bad_targets_are_refused_and_counted(ctrl):
    ctrl.reset(np.concatenate([ctrl.ik.home(), np.zeros(12)]), 0.0)
    before = ctrl.command().copy()
    bad = np.eye(4)
    bad[0, 0] = 2.0  # not a rotation
    nan = np.eye(4)
    nan[0, 3] = np.nan
    assert not ctrl.set_wrist_target("left", bad, 0.0)
    assert not ctrl.set_wrist_target("left", nan, 0.0)
    assert not ctrl.set_hand_joints("left", np.full(6, np.nan), 0.0)
    assert not ctrl.set_hand_fingertips("left", np.ones((5, 3)) * 9.0, 0.0)
    assert not ctrl.set_glove("left", np.full(6, 5.0), 0.0)
    assert ctrl.rejects["wrist_target"] == 2 and ctrl.rejects["glove_range"] == 1
    ctrl.tick(0.0)
    assert np.allclose(ctrl.command(), before, atol=1e-6)


def test_hand_velocity_cap_and_glove_mapping(ctrl):
    ctrl.reset(np.concatenate([ctrl.ik.home(), np.zeros(12)]), 0.0)
    ctrl.set_glove("left", np.array(ctrl.glove.cal.closed), 0.0)
    t, q_prev = 0.0, ctrl.hand_joints("left")
    cap = ctrl.config.max_hand_velocity / ctrl.config.hand_hz
    for _ in range(40):
        ctrl.tick(t)
        q = ctrl.hand_joints("left")
        assert np.abs(q - q_prev).max() <= cap + 1e-9
        q_prev = q
        t += 0.01
    assert np.allclose(ctrl.hand_joints("left"), ctrl.hand_hi)  # a fist on the glove is a fist on the robot


def test_fingertip_targets_drive_the_hand(ctrl):
    ctrl.reset(np.concatenate([ctrl.ik.home(), np.zeros(12)]), 0.0)
    q_goal = np.array(rm.HAND_PREGRASP) * 0.5 + np.array([0, 0.3, 0.4, 0.5, 0.6, 0.7])
    tips = ctrl.retargeter.fk.tips("right", q_goal)
    t = 0.0
    for _ in range(60):
        ctrl.set_hand_fingertips("right", tips, t)
        ctrl.tick(t)
        t += 0.01
    assert np.abs(ctrl.hand_joints("right") - q_goal).max() < 0.02
