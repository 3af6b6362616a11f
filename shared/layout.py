"""The 48-D state and action layout shared by human and robot data (DESIGN.md section 3).

Per hand (24 numbers): wrist xyz (3), wrist rotation 6D (6), five fingertips xyz in the wrist
frame (15, thumb..little). Left hand first, then right hand.

Actions are chunks of ``h`` future states; the model sees them *relative* to the state at time t:
the wrist as relative SE(3) ``inv(T_t) @ T_{t+k}`` (translation and 6D), fingertips as coordinate
displacements. :func:`to_relative` / :func:`to_absolute` are exact inverses and are used by the
trainer (to build targets) and by the arbiter (to execute predictions), so they live here once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from shared.geometry import make_transform, matrix_to_rot6d, rot6d_to_matrix

STATE_DIM = 48
HAND_DIM = 24
HANDS = ("left", "right")
FINGERS = ("thumb", "index", "middle", "ring", "little")
CHUNK_HORIZON = 32
CONTROL_HZ = 30.0


@dataclass(frozen=True)
class HandSlices:
    wrist_pos: slice
    wrist_rot6d: slice
    fingertips: slice
    all: slice


def _hand(offset: int) -> HandSlices:
    return HandSlices(
        wrist_pos=slice(offset + 0, offset + 3),
        wrist_rot6d=slice(offset + 3, offset + 9),
        fingertips=slice(offset + 9, offset + 24),
        all=slice(offset, offset + 24),
    )


LEFT = _hand(0)
RIGHT = _hand(HAND_DIM)
HAND_SLICES = {"left": LEFT, "right": RIGHT}

#: Boolean mask over the 48 dims: True where the dimension is a wrist rotation (not normalised).
ROTATION_MASK = np.zeros(STATE_DIM, dtype=bool)
ROTATION_MASK[LEFT.wrist_rot6d] = True
ROTATION_MASK[RIGHT.wrist_rot6d] = True

#: The six wrist-position dimensions, left then right (the order of ``NormStats.wrist_pos_scale``).
WRIST_POS_DIMS = np.r_[np.arange(STATE_DIM)[LEFT.wrist_pos], np.arange(STATE_DIM)[RIGHT.wrist_pos]]

#: Human-readable name of every dimension, e.g. ``right.fingertip.index.y``.
DIM_NAMES: tuple[str, ...] = tuple(
    f"{hand}.{part}"
    for hand in HANDS
    for part in (
        [f"wrist.pos.{a}" for a in "xyz"]
        + [f"wrist.rot6d.{i}" for i in range(6)]
        + [f"fingertip.{f}.{a}" for f in FINGERS for a in "xyz"]
    )
)


def hand_vector(T_ref_wrist: NDArray, fingertips_wrist: NDArray) -> NDArray:
    """24 numbers for one hand from its wrist pose in ``ref`` and fingertips (5, 3) in the wrist frame."""
    T = np.asarray(T_ref_wrist, dtype=np.float64)
    tips = np.asarray(fingertips_wrist, dtype=np.float64).reshape(5, 3)
    return np.concatenate([T[:3, 3], matrix_to_rot6d(T[:3, :3]), tips.reshape(15)])


def state_vector(
    T_ref_left: NDArray, tips_left: NDArray, T_ref_right: NDArray, tips_right: NDArray
) -> NDArray:
    return np.concatenate([hand_vector(T_ref_left, tips_left), hand_vector(T_ref_right, tips_right)])


def hand_pose(state: NDArray, hand: str) -> tuple[NDArray, NDArray]:
    """(T_ref_wrist 4x4, fingertips (5, 3) in the wrist frame) of one hand from a 48-D vector."""
    s = HAND_SLICES[hand]
    v = np.asarray(state, dtype=np.float64)
    T = make_transform(rot6d_to_matrix(v[s.wrist_rot6d]), v[s.wrist_pos])
    return T, v[s.fingertips].reshape(5, 3)


def change_frame(states: NDArray, T_new_ref: NDArray) -> NDArray:
    """Re-express wrist poses of (..., 48) states given in ``ref`` in a new frame.

    Fingertips are in the wrist frame and do not change. Used to put world-frame states into the
    current camera frame ``c_t`` (``T_new_ref = T_c_w``).
    """
    S = np.array(states, dtype=np.float64, copy=True)
    flat = S.reshape(-1, STATE_DIM)
    T_new_ref = np.asarray(T_new_ref, dtype=np.float64)
    R, p = T_new_ref[:3, :3], T_new_ref[:3, 3]
    for s in (LEFT, RIGHT):
        flat[:, s.wrist_pos] = flat[:, s.wrist_pos] @ R.T + p
        Rw = rot6d_to_matrix(flat[:, s.wrist_rot6d])
        flat[:, s.wrist_rot6d] = matrix_to_rot6d(R @ Rw)
    return flat.reshape(S.shape)


def relative_stay() -> NDArray:
    """(48,) the relative action that holds the current pose: no translation, identity rotations, the
    fingertips where they are (``to_relative(s, s[None])[0]`` for every state s)."""
    out = np.zeros(STATE_DIM)
    for s in (LEFT, RIGHT):
        out[s.all] = hand_vector(np.eye(4), np.zeros((5, 3)))
    return out


def to_relative(state_t: NDArray, future: NDArray) -> NDArray:
    """Relative action chunk (h, 48) from the current state (48,) and future absolute states (h, 48)."""
    s0 = np.asarray(state_t, dtype=np.float64)
    fut = np.asarray(future, dtype=np.float64)
    out = np.empty_like(fut)
    for s in (LEFT, RIGHT):
        R0 = rot6d_to_matrix(s0[s.wrist_rot6d])
        p0 = s0[s.wrist_pos]
        Rf = rot6d_to_matrix(fut[:, s.wrist_rot6d])
        out[:, s.wrist_pos] = (fut[:, s.wrist_pos] - p0) @ R0  # R0^T (p_f - p0)
        out[:, s.wrist_rot6d] = matrix_to_rot6d(R0.T @ Rf)
        out[:, s.fingertips] = fut[:, s.fingertips] - s0[s.fingertips]
    return out


def to_absolute(state_t: NDArray, relative: NDArray) -> NDArray:
    """Inverse of :func:`to_relative`: absolute future states (h, 48)."""
    s0 = np.asarray(state_t, dtype=np.float64)
    rel = np.asarray(relative, dtype=np.float64)
    out = np.empty_like(rel)
    for s in (LEFT, RIGHT):
        R0 = rot6d_to_matrix(s0[s.wrist_rot6d])
        p0 = s0[s.wrist_pos]
        out[:, s.wrist_pos] = rel[:, s.wrist_pos] @ R0.T + p0
        out[:, s.wrist_rot6d] = matrix_to_rot6d(R0 @ rot6d_to_matrix(rel[:, s.wrist_rot6d]))
        out[:, s.fingertips] = rel[:, s.fingertips] + s0[s.fingertips]
    return out
