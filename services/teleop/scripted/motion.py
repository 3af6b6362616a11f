"""Human-like motion primitives for the scripted operator: minimum-jerk reaches, slerped rotations.

A person's point-to-point hand motion is well described by the minimum-jerk profile (Flash and
Hogan 1985): bell-shaped speed, no jerk at the ends. Durations follow from distance and a peak
speed drawn per operator and per movement, so episodes differ in tempo the way people do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.geometry import make_transform, matrix_to_quat, quat_to_matrix, rotation_angle


def min_jerk(s: float) -> float:
    """Position fraction of a minimum-jerk move at normalised time s in [0, 1]."""
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(d)
    return (np.sin((1 - u) * th) * q0 + np.sin(u * th) * q1) / np.sin(th)


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, u: float) -> np.ndarray:
    """Pose a fraction ``u`` of the way from T0 to T1 (straight line, slerp)."""
    p = (1 - u) * T0[:3, 3] + u * T1[:3, 3]
    q = slerp(matrix_to_quat(T0[:3, :3]), matrix_to_quat(T1[:3, :3]), u)
    return make_transform(quat_to_matrix(q), p)


@dataclass
class Tempo:
    """An operator's pace: peak hand speed (m/s), turning speed (rad/s), minimum move time (s)."""

    speed: float = 0.35
    turn_speed: float = 2.0
    min_duration: float = 0.35

    def duration(self, T0: np.ndarray, T1: np.ndarray, speed_scale: float = 1.0) -> float:
        # minimum jerk peaks at 1.875x the mean speed: duration = 1.875 * distance / peak speed
        dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        ang = float(rotation_angle(T0[:3, :3].T @ T1[:3, :3]))
        v = self.speed * speed_scale
        w = self.turn_speed * speed_scale
        return max(self.min_duration, 1.875 * dist / max(v, 1e-3), 1.875 * ang / max(w, 1e-3))
