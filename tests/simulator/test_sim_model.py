"""The robot model: joints, actuators, sites and frames match the project's contracts."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from services.simulator import robot_mjcf as rm
from services.simulator.scene import PHYSICS_DT, SceneBuilder
from shared import robot
from shared.geometry import is_rigid_transform


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return SceneBuilder().compile()


def test_compiles_with_2x7_arm_and_2x6_hand_joints(model):
    hinge = mujoco.mjtJoint.mjJNT_HINGE
    for side in ("left", "right"):
        for name in robot.ARM_JOINT_NAMES[side] + robot.HAND_JOINT_NAMES[side]:
            assert model.jnt_type[model.joint(name).id] == hinge
    # one position actuator per commanded joint, in shared.robot order
    assert model.nu == robot.NUM_JOINTS == 2 * 7 + 2 * 6
    for i, name in enumerate(robot.JOINT_NAMES):
        assert model.actuator(i).name == name
        assert model.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT
        assert model.actuator_trnid[i, 0] == model.joint(name).id
    # distal joints are coupled by equality constraints, not commanded
    assert model.neq == 10
    assert model.opt.timestep == PHYSICS_DT == 0.002


def test_sites_and_cameras_exist(model):
    for side in ("left", "right"):
        model.site(robot.WRIST_SITE[side])
        for s in robot.FINGERTIP_SITES[side]:
            model.site(s)
    for cam in robot.CAMERAS:
        model.camera(cam)
    assert not model.light_castshadow.any() and model.vis.quality.offsamples == 0


def test_joint_limits_match_model(model):
    lo, hi = rm.joint_limits()
    np.testing.assert_allclose(model.actuator_ctrlrange[:, 0], lo)
    np.testing.assert_allclose(model.actuator_ctrlrange[:, 1], hi)
    for i, name in enumerate(robot.JOINT_NAMES):
        np.testing.assert_allclose(model.jnt_range[model.joint(name).id], (lo[i], hi[i]))
    np.testing.assert_allclose(hi[:7], np.radians([178, 130, 178, 135, 178, 128, 360]))


def _posed(model: mujoco.MjModel, hand: tuple[float, ...] = rm.HAND_HOME) -> mujoco.MjData:
    data = mujoco.MjData(model)
    for side in ("left", "right"):
        for n, q in zip(robot.ARM_JOINT_NAMES[side], rm.HOME_ARM_Q[side], strict=True):
            data.qpos[model.joint(n).qposadr[0]] = q
        for n, q in zip(robot.HAND_JOINT_NAMES[side], hand, strict=True):
            data.qpos[model.joint(n).qposadr[0]] = q
    mujoco.mj_kinematics(model, data)
    return data


def test_home_pose_inside_limits_and_over_the_table(model):
    data = _posed(model)
    lo, hi = rm.joint_limits()
    home = np.concatenate([rm.HOME_ARM_Q["left"], rm.HOME_ARM_Q["right"]])
    margin = np.minimum(home - lo[:14], hi[:14] - home) / (hi[:14] - lo[:14])
    assert margin.min() > 0.15
    for side, sign in (("left", 1), ("right", -1)):
        p = data.site(robot.WRIST_SITE[side]).xpos
        assert 0.4 < p[0] < 0.6 and sign * p[1] > 0.1 and p[2] > rm.TABLE_HEIGHT + 0.2
    # mirror symmetry of the two arms
    pl, pr = data.site("left_wrist").xpos, data.site("right_wrist").xpos
    np.testing.assert_allclose(pl * [1, -1, 1], pr, atol=1e-9)


def test_wrist_frame_convention_and_forward_shift(model):
    """+z to the middle knuckle, +x out of the back of the hand, y = z x x; shift matches a human hand."""
    data = _posed(model)
    for side in ("left", "right"):
        w = model.site(robot.WRIST_SITE[side]).id
        R, p = data.site_xmat[w].reshape(3, 3), data.site_xpos[w]
        assert is_rigid_transform(np.block([[R, p[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]))
        tip = R.T @ (data.site(f"{side}_tip_middle").xpos - p)
        # straight fingers: the middle fingertip is straight ahead at a human hand's length
        np.testing.assert_allclose(tip, [0, 0, rm.HUMAN_HAND_LENGTH], atol=2e-3)
        # the thumb sits on the +y side of a left hand and the -y side of a right hand
        thumb = R.T @ (data.site(f"{side}_tip_thumb").xpos - p)
        assert np.sign(thumb[1]) == rm.thumb_sign(side)
        # the flange is WRIST_FORWARD_SHIFT behind the wrist site along -z
        f = data.site(f"{side}_flange").xpos
        np.testing.assert_allclose(R.T @ (p - f), [0, 0, rm.WRIST_FORWARD_SHIFT], atol=1e-9)
    # flexing the fingers moves the tips to the palm side (-x)
    closed = _posed(model, rm.HAND_CLOSED)
    for side in ("left", "right"):
        w = model.site(robot.WRIST_SITE[side]).id
        R, p = closed.site_xmat[w].reshape(3, 3), closed.site_xpos[w]
        for f in ("index", "middle", "ring", "little"):
            assert (R.T @ (closed.site(f"{side}_tip_{f}").xpos - p))[0] < -0.03


def test_thumb_opposes_fingers_when_closed(model):
    data = _posed(model, rm.HAND_CLOSED)
    for side in ("left", "right"):
        t = data.site(f"{side}_tip_thumb").xpos
        i = data.site(f"{side}_tip_index").xpos
        assert np.linalg.norm(t - i) < 0.06  # a pinch: tips within a few centimetres


def test_mjcf_is_deterministic():
    assert SceneBuilder().xml() == SceneBuilder().xml()
