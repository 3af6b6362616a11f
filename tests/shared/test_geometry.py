import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared import geometry as g

unit = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1)
vec3 = st.lists(st.floats(-5, 5, allow_nan=False), min_size=3, max_size=3)


@given(unit)
def test_quat_matrix_round_trip(q):
    q = g.quat_normalize(np.array(q))
    R = g.quat_to_matrix(q)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1)
    q2 = g.matrix_to_quat(R)
    assert q2[0] >= 0 and (np.allclose(q2, q, atol=1e-7) or np.allclose(q2, -q, atol=1e-7))  # q ~ -q


def test_quat_conventions_w_first():
    # 90 degrees about z: (w, x, y, z) = (cos45, 0, 0, sin45) maps x to y.
    q = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    assert np.allclose(g.quat_to_matrix(q) @ [1, 0, 0], [0, 1, 0])
    a, b = g.quat_normalize(np.array([1, 2, 3, 4.0])), g.quat_normalize(np.array([0.3, -1, 0.2, 0.5]))
    assert np.allclose(g.quat_to_matrix(g.quat_multiply(a, b)), g.quat_to_matrix(a) @ g.quat_to_matrix(b))
    assert np.allclose(g.quat_multiply(a, g.quat_conjugate(a)), [1, 0, 0, 0])


@given(unit)
def test_rot6d_round_trip_and_layout(q):
    R = g.quat_to_matrix(np.array(q))
    d6 = g.matrix_to_rot6d(R)
    assert np.allclose(d6[:3], R[:, 0]) and np.allclose(d6[3:], R[:, 1])  # column by column
    assert np.allclose(g.rot6d_to_matrix(d6), R, atol=1e-9)


def test_rot6d_normalises_noisy_input():
    R = g.axis_angle_to_matrix([1, 2, 3], 0.7)
    d6 = g.matrix_to_rot6d(R) * 3.0 + 1e-3
    R2 = g.rot6d_to_matrix(d6)
    assert np.allclose(R2.T @ R2, np.eye(3), atol=1e-9)
    assert g.rotation_angle(R.T @ R2) < 1e-2
    with pytest.raises(ValueError):
        g.rot6d_to_matrix(np.zeros(6))


@settings(max_examples=50)
@given(unit, vec3, unit, vec3)
def test_se3_inverse_compose_relative(q1, p1, q2, p2):
    A = g.pose_to_transform(np.array(p1), np.array(q1))
    B = g.pose_to_transform(np.array(p2), np.array(q2))
    assert np.allclose(g.invert_transform(A) @ A, np.eye(4), atol=1e-9)
    rel = g.relative_transform(A, B)
    assert np.allclose(A @ rel, B, atol=1e-9)
    pts = np.random.default_rng(0).normal(size=(5, 3))
    assert np.allclose(g.transform_points(g.compose(A, B), pts), g.transform_points(A, g.transform_points(B, pts)))
    assert g.is_rigid_transform(rel)


def test_world_from_camera_points_matches_paper():
    T_w_c = g.make_transform(g.axis_angle_to_matrix([0, 1, 0], 0.4), [0.1, -0.2, 1.5])
    T_c_w = g.invert_transform(T_w_c)
    x_world = np.array([[0.3, 0.1, 0.5], [-0.2, 0.0, 0.9]])
    x_cam = g.transform_points(T_c_w, x_world)
    R, p = T_c_w[:3, :3], T_c_w[:3, 3]
    assert np.allclose(g.world_from_camera_points(T_c_w, x_cam), x_world)
    assert np.allclose((R.T @ (x_cam[0] - p)), x_world[0])


def _palm_down_hand(side: str):
    """Hand on a table (world z up), fingers along +y; thumb side toward the body midline."""
    sgn = -1.0 if side == "right" else 1.0  # right hand: index on the left (-x)
    wrist = np.array([0.0, 0.0, 0.0])
    index = np.array([sgn * 0.03, 0.09, 0.0])
    middle = np.array([sgn * 0.01, 0.095, 0.0])
    pinky = np.array([-sgn * 0.03, 0.08, 0.0])
    return wrist, index, middle, pinky


@pytest.mark.parametrize("side", ["left", "right"])
def test_wrist_frame_axes(side):
    w, i, m, p = _palm_down_hand(side)
    T = g.wrist_frame_from_keypoints(w, i, m, p, side)
    x, y, z = T[:3, 0], T[:3, 1], T[:3, 2]
    assert np.allclose(z, (m - w) / np.linalg.norm(m - w))  # toward the middle knuckle
    assert x[2] > 0.99  # out of the back of the hand (up, palm down)
    assert np.allclose(y, np.cross(z, x)) and g.is_rigid_transform(T)


def test_wrist_frame_degenerate():
    with pytest.raises(ValueError):
        g.wrist_frame_from_keypoints(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), "left")
