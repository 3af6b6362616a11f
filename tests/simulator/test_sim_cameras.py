"""Head and chest cameras: images are real, depth is metric and agrees with the geometry, K and T_c_w are right."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from services.simulator import robot_mjcf as rm
from services.simulator.cameras import CameraRenderer, intrinsics
from shared.geometry import invert_transform, is_rigid_transform, world_from_camera_points

VISIBLE_GROUPS = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)  # what mjv renders by default


@pytest.fixture(scope="module")
def frames(sim_render):
    sim_render.reset("place_in_bowl", 2)
    return sim_render.render()


def test_both_cameras_give_non_degenerate_images(frames):
    assert set(frames) == {"head", "chest"}
    for f in frames.values():
        assert f.rgb.shape == (240, 320, 3) and f.rgb.dtype == np.uint8
        assert f.rgb.std() > 15
        assert len(np.unique(f.rgb.reshape(-1, 3), axis=0)) > 200
        assert f.depth.shape == (240, 320) and f.depth.dtype == np.float32
        hit = f.depth > 0  # 0 marks "no return" (background beyond the floor)
        assert np.isfinite(f.depth).all() and hit.mean() > 0.8
        assert 0.2 < f.depth[hit].min() and f.depth[hit].max() < 10 and f.depth[hit].std() > 0.05
        assert is_rigid_transform(f.T_c_w)
    assert not np.array_equal(frames["head"].rgb, frames["chest"].rgb)


def test_intrinsics_are_d455_like():
    model = __import__("services.simulator.scene", fromlist=["SceneBuilder"]).SceneBuilder().compile()
    k = intrinsics(model, "head", 640, 480)
    assert k.fx == k.fy == pytest.approx(240 / math.tan(math.radians(29)), rel=1e-9)  # 433 px
    assert (k.cx, k.cy) == (319.5, 239.5)
    hfov = 2 * math.degrees(math.atan(320 / k.fx))
    assert 70 < hfov < 76  # the 4:3 crop of the D455's 87 x 58 deg
    small = intrinsics(model, "chest", 320, 240)
    assert small.fx == pytest.approx(k.fx / 2)


def test_depth_matches_ray_casting(sim_render, frames):
    """Per pixel, planar depth equals the distance MuJoCo's ray caster finds along that pixel's ray."""
    m, d = sim_render.model, sim_render.data
    rng = np.random.default_rng(0)
    for f in frames.values():
        T_w_c = invert_transform(f.T_c_w)
        Kinv = np.linalg.inv(f.K)
        errs = []
        for _ in range(200):
            u, v = int(rng.integers(0, 320)), int(rng.integers(0, 240))
            ray = T_w_c[:3, :3] @ (Kinv @ [u, v, 1.0])  # z = 1 in the camera: ray length = depth
            hit = mujoco.mj_ray(m, d, T_w_c[:3, 3], ray, VISIBLE_GROUPS, 1, -1, np.array([-1], np.int32))
            if hit > 0:
                errs.append(abs(float(f.depth[v, u]) - hit))
        errs = np.asarray(errs)
        assert len(errs) > 150
        assert np.median(errs) < 1e-4  # exact away from depth edges
        assert np.percentile(errs, 85) < 3e-3  # edges: a pixel's ray and its neighbour's surface


def test_table_centre_depth_and_projection(sim_render):
    """With the table cleared, the pixel each camera is aimed at sees the table at the known distance."""
    sim_render.reset("pick_up_object", 0)
    world = sim_render.world
    for i, name in enumerate(o for o, info in sim_render.task.objects.items() if info.movable):
        world.set_free_pose(name, [-1.0 - 0.2 * i, 1.0, 0.05])
    world.forward()
    frames = sim_render.render()
    for cam, f in frames.items():
        spec = rm.CAMERA_SPECS[cam]
        target = np.array(spec.target)
        pc = (f.T_c_w @ np.append(target, 1.0))[:3]
        u, v = (f.K @ pc)[:2] / pc[2]
        assert abs(u - 159.5) < 1e-6 and abs(v - 119.5) < 1e-6  # the optical axis hits the target
        expected = float(np.linalg.norm(target - np.array(spec.pos)))
        assert pc[2] == pytest.approx(expected, abs=1e-9)
        centre = f.depth[119:121, 159:161]  # the four pixels around the principal point
        assert np.all(np.abs(centre - expected) < 0.01)
        # back-projected table pixels land on the table top
        vs, us = np.mgrid[100:140:4, 130:190:4]
        z = f.depth[vs, us].ravel()
        x_cam = (np.linalg.inv(f.K) @ np.stack([us.ravel(), vs.ravel(), np.ones(us.size)])).T * z[:, None]
        pts = world_from_camera_points(f.T_c_w, x_cam)
        np.testing.assert_allclose(pts[:, 2], rm.TABLE_HEIGHT, atol=2e-3)


def test_renders_640x480_and_smaller(sim_render):
    sim_render.reset("press_button", 1)
    r = CameraRenderer(640, 480)
    try:
        for w, h in ((640, 480), (320, 240), (160, 120)):
            rgb, depth = r.render(sim_render.model, sim_render.data, "head", w, h)
            assert rgb.shape == (h, w, 3) and depth.shape == (h, w) and rgb.std() > 10
        with pytest.raises(ValueError):
            r.render(sim_render.model, sim_render.data, "head", 1280, 720)
    finally:
        r.close()
