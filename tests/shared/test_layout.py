import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from shared import geometry as g
from shared import layout as L


def random_state(rng) -> np.ndarray:
    hands = []
    for _ in range(2):
        T = g.make_transform(g.axis_angle_to_matrix(rng.normal(size=3), rng.uniform(0, np.pi)), rng.normal(size=3))
        hands.append((T, rng.normal(scale=0.05, size=(5, 3))))
    return L.state_vector(hands[0][0], hands[0][1], hands[1][0], hands[1][1])


def test_layout_slices_cover_48_dims():
    assert L.STATE_DIM == 48 and len(L.DIM_NAMES) == 48 and len(set(L.DIM_NAMES)) == 48
    covered = np.zeros(48, int)
    for s in (L.LEFT, L.RIGHT):
        for part in (s.wrist_pos, s.wrist_rot6d, s.fingertips):
            covered[part] += 1
    assert (covered == 1).all()
    assert L.ROTATION_MASK.sum() == 12 and L.DIM_NAMES[L.RIGHT.wrist_rot6d.start] == "right.wrist.rot6d.0"


def test_hand_pose_round_trip():
    rng = np.random.default_rng(1)
    s = random_state(rng)
    T, tips = L.hand_pose(s, "right")
    assert np.allclose(L.hand_vector(T, tips), s[L.RIGHT.all])


@settings(max_examples=30)
@given(st.integers(0, 10_000))
def test_relative_absolute_are_inverse(seed):
    rng = np.random.default_rng(seed)
    s0 = random_state(rng)
    fut = np.stack([random_state(rng) for _ in range(L.CHUNK_HORIZON)])
    rel = L.to_relative(s0, fut)
    assert np.allclose(L.to_absolute(s0, rel), fut, atol=1e-9)


def test_relative_of_current_state_is_identity():
    s0 = random_state(np.random.default_rng(2))
    rel = L.to_relative(s0, s0[None].repeat(3, 0))
    ident = L.hand_vector(np.eye(4), np.zeros((5, 3)))
    assert np.allclose(rel[:, L.LEFT.all], ident) and np.allclose(rel[:, L.RIGHT.all], ident)


def test_relative_stay_holds_any_state():
    rng = np.random.default_rng(3)
    for _ in range(5):
        s0 = random_state(rng)
        assert np.allclose(L.relative_stay(), L.to_relative(s0, s0[None])[0], atol=1e-9)
        assert np.allclose(L.to_absolute(s0, L.relative_stay()[None])[0], s0, atol=1e-9)


def test_relative_is_invariant_to_the_reference_frame():
    """Relative wrist motion does not depend on which frame the states are written in."""
    rng = np.random.default_rng(3)
    s0, fut = random_state(rng), np.stack([random_state(rng) for _ in range(4)])
    T = g.make_transform(g.axis_angle_to_matrix([0.2, 1, 0], 1.1), [0.5, -0.1, 2.0])
    a = L.to_relative(s0, fut)
    b = L.to_relative(L.change_frame(s0, T), L.change_frame(fut, T))
    assert np.allclose(a, b, atol=1e-9)


def test_change_frame_moves_wrists_not_fingertips():
    s = random_state(np.random.default_rng(4))
    T = g.make_transform(g.axis_angle_to_matrix([1, 0, 0], 0.5), [1, 2, 3])
    s2 = L.change_frame(s, T)
    assert np.allclose(s2[L.LEFT.fingertips], s[L.LEFT.fingertips])
    T_l, _ = L.hand_pose(s, "left")
    T_l2, _ = L.hand_pose(s2, "left")
    assert np.allclose(T @ T_l, T_l2)
