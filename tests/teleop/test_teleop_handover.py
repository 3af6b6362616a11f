"""Relative motion mapping: exactly the paper's equations, continuous at the press."""

import numpy as np

from services.teleop.handover import RelativeMotionMapper
from shared import geometry as g


def pose(axis, angle, p):
    return g.make_transform(g.axis_angle_to_matrix(axis, angle), p)


def test_handover_is_continuous_and_follows_relative_motion():
    T_R = {"left": pose([0, 0, 1], 0.3, [0.3, 0.2, 0.5]), "right": pose([1, 0, 0], -0.4, [-0.3, 0.1, 0.6])}
    T_H = {"left": pose([0, 1, 0], 1.2, [1.0, 2.0, 1.1]), "right": pose([1, 1, 0], 0.7, [1.4, 2.1, 1.0])}
    q_R = {"left": np.full(6, 0.2), "right": np.full(6, 0.5)}
    q_H = {"left": np.full(6, 1.0), "right": np.full(6, 0.1)}
    m = RelativeMotionMapper(q_low=np.zeros(6), q_high=np.full(6, 1.5))
    m.engage(T_R, T_H, q_R, q_H)
    for side in ("left", "right"):
        # at the press: the command equals the robot's own pose and joints
        assert np.allclose(m.wrist(side, T_H[side]), T_R[side], atol=1e-12)
        assert np.allclose(m.hand(side, q_H[side]), q_R[side])
        # after a motion: T_R(t') = T_R(t) inv(T_H(t)) T_H(t')
        delta = pose([0.2, 0.1, 1.0], 0.25, [0.02, -0.01, 0.05])
        T_H2 = T_H[side] @ delta
        assert np.allclose(m.wrist(side, T_H2), T_R[side] @ delta, atol=1e-12)
        assert np.allclose(m.hand(side, q_H[side] + 0.1), np.clip(q_R[side] + 0.1, 0, 1.5))
    assert np.allclose(m.hand("left", np.full(6, 5.0)), 1.5)  # clamped to joint limits
    m.release()
    assert not m.engaged
