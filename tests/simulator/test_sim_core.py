"""The library core: stepping, bad commands, observations and ground truth in the episode format."""

from __future__ import annotations

import numpy as np
import pytest

from services.simulator import robot_mjcf as rm
from services.simulator.core import InvalidCommand, NotReset, Simulator
from shared import layout, robot
from shared.geometry import invert_transform, rot6d_to_matrix


def test_step_before_reset_is_an_error():
    with pytest.raises(NotReset):
        Simulator(image_size=None).step()


def test_one_control_step_is_10_ms_of_5_physics_steps(sim_norender):
    sim_norender.reset("pick_up_object", 0)
    assert sim_norender.substeps == 5 and sim_norender.time == 0.0
    sim_norender.step(n=3)
    assert sim_norender.time == pytest.approx(0.03)
    with pytest.raises(ValueError):
        Simulator(image_size=None, control_dt=0.003)


def test_joint_targets_are_tracked(sim_norender):
    sim = sim_norender
    sim.reset("press_button", 0)
    q = sim.joint_state().position.copy()
    target = q.copy()
    target[robot.LEFT_ARM] += 0.15
    target[robot.RIGHT_HAND] = [1.0, 0.4, 0.8, 0.8, 0.8, 0.8]
    sim.step(target, n=150)
    js = sim.joint_state()
    np.testing.assert_allclose(js.position[robot.LEFT_ARM], target[robot.LEFT_ARM], atol=0.01)
    np.testing.assert_allclose(js.position[robot.RIGHT_HAND], target[robot.RIGHT_HAND], atol=0.03)
    np.testing.assert_array_equal(js.target, target)


@pytest.mark.parametrize(
    "bad,cause",
    [
        (np.full(26, np.nan), "non_finite"),
        (np.r_[np.zeros(25), np.inf], "non_finite"),
        (np.zeros(25), "shape"),
        (np.zeros((2, 26)), "shape"),
        (["a"] * 26, "type"),
        (None, "shape"),
    ],
)
def test_bad_commands_are_rejected_counted_and_harmless(sim_norender, bad, cause):
    sim = sim_norender
    sim.reset("pick_up_object", 1)
    before = sim.data.ctrl.copy()
    n0 = sim.stats.rejected[cause]
    with pytest.raises(InvalidCommand) as e:
        sim.set_targets(bad)
    assert e.value.cause == cause and isinstance(e.value, ValueError)
    assert sim.stats.rejected[cause] == n0 + 1
    np.testing.assert_array_equal(sim.data.ctrl, before)  # nothing applied
    sim.step(n=10)  # physics unaffected
    assert np.isfinite(sim.data.qpos).all()


def test_out_of_limit_targets_are_clamped_and_counted(sim_norender):
    sim = sim_norender
    sim.reset("pick_up_object", 1)
    lo, hi = rm.joint_limits()
    q = sim.home_targets()
    q[0], q[20] = 100.0, -5.0
    c0, j0 = sim.stats.clamped_commands, sim.stats.clamped_joints
    assert sim.set_targets(q) == 2
    assert sim.stats.clamped_commands == c0 + 1 and sim.stats.clamped_joints == j0 + 2
    assert sim.data.ctrl[0] == hi[0] and sim.data.ctrl[20] == lo[20]
    sim.step(n=100)
    assert np.isfinite(sim.data.qpos).all() and sim.stats.physics_warnings == 0


def test_same_seed_and_commands_give_the_same_trajectory():
    runs = []
    for _ in range(2):
        s = Simulator(image_size=None)
        s.reset("handover", 5)
        rng = np.random.default_rng(0)
        for _ in range(20):
            s.step(s.home_targets() + rng.normal(0, 0.05, 26), n=5)
        runs.append(s.data.qpos.copy())
    np.testing.assert_array_equal(runs[0], runs[1])


def test_ground_truth_state_matches_sites(sim_norender):
    sim = sim_norender
    obs = sim.reset("stack_cubes", 3)
    assert obs.state.shape == (layout.STATE_DIM,) and obs.frames == {}
    assert obs.joints.position.shape == (26,) and obs.joints.names == robot.JOINT_NAMES
    for side in ("left", "right"):
        T, tips = layout.hand_pose(obs.state, side)
        site = sim.data.site(robot.WRIST_SITE[side])
        np.testing.assert_allclose(T[:3, 3], site.xpos, atol=1e-12)
        np.testing.assert_allclose(T[:3, :3], site.xmat.reshape(3, 3), atol=1e-9)
        # fingertips are in the wrist frame: mapping them back gives the tip sites
        world = tips @ T[:3, :3].T + T[:3, 3]
        for k, name in enumerate(robot.FINGERTIP_SITES[side]):
            np.testing.assert_allclose(world[k], sim.data.site(name).xpos, atol=1e-12)
        # straight fingers at home: the middle tip is a human hand's length ahead of the wrist
        assert tips[2] == pytest.approx([0, 0, rm.HUMAN_HAND_LENGTH], abs=3e-3)
        np.testing.assert_allclose(rot6d_to_matrix(obs.state[layout.HAND_SLICES[side].wrist_rot6d]), T[:3, :3])


def test_observation_with_frames_is_an_episode_frame(sim_render):
    obs = sim_render.reset("open_drawer", 2)
    assert set(obs.frames) == set(robot.CAMERAS)
    for f in obs.frames.values():
        assert f.time_ns == obs.time_ns == 0
        # state in the camera frame, as a training sample sees it (layout.change_frame with T_c_w)
        s_cam = layout.change_frame(obs.state, f.T_c_w)
        p_cam = s_cam[layout.LEFT.wrist_pos]
        np.testing.assert_allclose(invert_transform(f.T_c_w)[:3, :3] @ p_cam + invert_transform(f.T_c_w)[:3, 3],
                                   obs.state[layout.LEFT.wrist_pos], atol=1e-9)
    sim_render.step(n=4)
    obs2 = sim_render.observe(render=False)
    assert obs2.time_ns == 40_000_000 and obs2.step == 4 and obs2.frames == {}
    K, T = sim_render.camera_calibration("head")
    np.testing.assert_allclose(K, obs.frames["head"].K)


def test_privileged_info_for_a_scripted_expert(sim_norender):
    sim_norender.reset("place_in_bowl", 9)
    info = sim_norender.privileged()
    target = info["roles"]["target"]
    pos, quat = sim_norender.object_pose(target)
    np.testing.assert_allclose(info["objects"][target]["pos"], pos)
    assert info["goal"]["inner_radius"] > 0 and len(info["goal"]["center"]) == 3
    assert info["sites"]["left"]["wrist"] == "left_wrist" and info["wrist_forward_shift"] == rm.WRIST_FORWARD_SHIFT
