"""Rigid-body geometry with the project's conventions (DESIGN.md section 3).

- Quaternions are (w, x, y, z), unit norm.
- ``T_a_b`` is a 4x4 homogeneous transform mapping points in frame b into frame a.
- 6D rotation: the first two columns of R stacked column by column (Zhou et al. 2019).
- Wrist frame: origin at the wrist, +z toward the middle-finger knuckle, +x out of the back
  of the hand, +y = z cross x.

All functions accept leading batch dimensions where that is natural (``(..., 3, 3)``).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.floating]

_EPS = 1e-12


# ---------------------------------------------------------------------------- quaternions
def quat_normalize(q: FloatArray) -> FloatArray:
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < _EPS):
        raise ValueError("cannot normalize a zero quaternion")
    return q / n


def quat_multiply(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product a * b (rotation b first, then a)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conjugate(q: FloatArray) -> FloatArray:
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_to_matrix(q: FloatArray) -> FloatArray:
    q = quat_normalize(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    r = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return r.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R: FloatArray) -> FloatArray:
    """Rotation matrix to unit quaternion (w >= 0), numerically stable (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    batch = R.shape[:-2]
    m = R.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    for i, r in enumerate(m):
        tr = r[0, 0] + r[1, 1] + r[2, 2]
        if tr > 0:
            s = np.sqrt(tr + 1.0) * 2
            q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
        elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
            s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
            q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
        elif r[1, 1] > r[2, 2]:
            s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
            q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
        else:
            s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
            q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
        q = np.asarray(q)
        q /= np.linalg.norm(q)
        out[i] = q if q[0] >= 0 else -q
    return out.reshape(batch + (4,))


def axis_angle_to_matrix(axis: FloatArray, angle: float) -> FloatArray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / max(np.linalg.norm(axis), _EPS)
    K = skew(axis)
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def skew(v: FloatArray) -> FloatArray:
    x, y, z = np.asarray(v, dtype=np.float64)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotation_angle(R: FloatArray) -> FloatArray:
    """Geodesic angle of a rotation matrix in radians, in [0, pi]."""
    R = np.asarray(R, dtype=np.float64)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def project_to_so3(R: FloatArray) -> FloatArray:
    """Nearest rotation matrix (SVD), for matrices that drifted numerically."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    D = np.ones(U.shape[:-1])
    D[..., -1] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


# ---------------------------------------------------------------------------- 6D rotation
def matrix_to_rot6d(R: FloatArray) -> FloatArray:
    """First two columns, column by column: [R00, R10, R20, R01, R11, R21]."""
    R = np.asarray(R, dtype=np.float64)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def rot6d_to_matrix(d6: FloatArray) -> FloatArray:
    """Gram-Schmidt back to a rotation matrix; robust to unnormalised network outputs."""
    d6 = np.asarray(d6, dtype=np.float64)
    a1, a2 = d6[..., 0:3], d6[..., 3:6]
    n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
    if np.any(n1 < _EPS):
        raise ValueError("degenerate 6D rotation: first column is zero")
    b1 = a1 / n1
    a2p = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    n2 = np.linalg.norm(a2p, axis=-1, keepdims=True)
    if np.any(n2 < _EPS):
        raise ValueError("degenerate 6D rotation: columns are parallel")
    b2 = a2p / n2
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


# ---------------------------------------------------------------------------- SE(3)
def make_transform(R: FloatArray | None = None, p: FloatArray | None = None) -> FloatArray:
    R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
    p = np.zeros(R.shape[:-2] + (3,)) if p is None else np.asarray(p, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def invert_transform(T: FloatArray) -> FloatArray:
    """Closed-form inverse of a rigid transform (no general matrix inverse)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    p = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_transform(Rt, -np.einsum("...ij,...j->...i", Rt, p))


def compose(*Ts: FloatArray) -> FloatArray:
    """compose(A, B, C) = A @ B @ C."""
    out = np.asarray(Ts[0], dtype=np.float64)
    for T in Ts[1:]:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def relative_transform(T_a: FloatArray, T_b: FloatArray) -> FloatArray:
    """inv(T_a) @ T_b: the motion from pose a to pose b, expressed in frame a."""
    return invert_transform(T_a) @ np.asarray(T_b, dtype=np.float64)


def transform_points(T: FloatArray, pts: FloatArray) -> FloatArray:
    """Apply T (4x4) to points (..., 3)."""
    T = np.asarray(T, dtype=np.float64)
    pts = np.asarray(pts, dtype=np.float64)
    return pts @ T[:3, :3].T + T[:3, 3]


def pose_to_transform(position: FloatArray, quat_wxyz: FloatArray) -> FloatArray:
    return make_transform(quat_to_matrix(quat_wxyz), position)


def transform_to_pose(T: FloatArray) -> tuple[FloatArray, FloatArray]:
    T = np.asarray(T, dtype=np.float64)
    return T[..., :3, 3].copy(), matrix_to_quat(T[..., :3, :3])


def is_rigid_transform(T: FloatArray, atol: float = 1e-6) -> bool:
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[..., :3, :3]
    ok_r = np.allclose(np.swapaxes(R, -1, -2) @ R, np.eye(3), atol=atol)
    ok_det = np.allclose(np.linalg.det(R), 1.0, atol=atol)
    ok_row = np.allclose(T[..., 3, :], [0, 0, 0, 1], atol=atol)
    return bool(ok_r and ok_det and ok_row)


def world_from_camera_points(T_c_w: FloatArray, x_cam: FloatArray) -> FloatArray:
    """The paper's x_world = R^T (x_cam - p), with T_c_w = [R | p] the world-to-camera extrinsics."""
    T_c_w = np.asarray(T_c_w, dtype=np.float64)
    R, p = T_c_w[:3, :3], T_c_w[:3, 3]
    return (np.asarray(x_cam, dtype=np.float64) - p) @ R


def project_pinhole(p_world: FloatArray, K: FloatArray, T_c_w: FloatArray) -> tuple[float, float, float] | None:
    """(u, v, depth) of a world point in an OpenCV pinhole camera (pixel centres at integers), or None
    when it is not in front of the camera. Whether it lands on the image is the caller's to decide."""
    T_c_w = np.asarray(T_c_w, dtype=np.float64)
    pc = T_c_w[:3, :3] @ np.asarray(p_world, dtype=np.float64) + T_c_w[:3, 3]
    if not np.all(np.isfinite(pc)) or pc[2] <= 1e-6:
        return None
    return float(K[0, 0] * pc[0] / pc[2] + K[0, 2]), float(K[1, 1] * pc[1] / pc[2] + K[1, 2]), float(pc[2])


# ---------------------------------------------------------------------------- hands
# MediaPipe landmark indices used for the wrist frame and the fingertips.
MP_WRIST = 0
MP_INDEX_MCP = 5
MP_MIDDLE_MCP = 9
MP_PINKY_MCP = 17
MP_FINGERTIPS = (4, 8, 12, 16, 20)  # thumb, index, middle, ring, little

Handedness = Literal["left", "right"]


def wrist_frame_from_keypoints(
    wrist: FloatArray,
    index_mcp: FloatArray,
    middle_mcp: FloatArray,
    pinky_mcp: FloatArray,
    hand: Handedness,
) -> FloatArray:
    """Pose T_ref_wrist of the wrist frame from keypoints given in any frame ``ref``.

    +z points from the wrist to the middle knuckle; +x is the back-of-hand normal of the palm
    plane spanned by the index and little knuckles (its sign depends on handedness); +y = z x x.
    """
    wrist = np.asarray(wrist, dtype=np.float64)
    z = np.asarray(middle_mcp, dtype=np.float64) - wrist
    nz = np.linalg.norm(z)
    if nz < 1e-6:
        raise ValueError("wrist and middle knuckle coincide")
    z /= nz
    v_index = np.asarray(index_mcp, dtype=np.float64) - wrist
    v_pinky = np.asarray(pinky_mcp, dtype=np.float64) - wrist
    # Right hand palm-down with fingers forward: index on the left, little on the right, so
    # pinky x index points up, out of the back of the hand. A left hand is its mirror image.
    back = np.cross(v_pinky, v_index) if hand == "right" else np.cross(v_index, v_pinky)
    x = back - np.dot(back, z) * z
    nx = np.linalg.norm(x)
    if nx < 1e-9:
        raise ValueError("degenerate palm: knuckles are collinear with the wrist")
    x /= nx
    y = np.cross(z, x)
    return make_transform(np.stack([x, y, z], axis=-1), wrist)


def wrist_frame_from_landmarks(landmarks21: FloatArray, hand: Handedness) -> FloatArray:
    """Wrist pose from 21 MediaPipe-ordered keypoints (21, 3)."""
    k = np.asarray(landmarks21, dtype=np.float64)
    if k.shape != (21, 3):
        raise ValueError(f"expected (21, 3) keypoints, got {k.shape}")
    return wrist_frame_from_keypoints(k[MP_WRIST], k[MP_INDEX_MCP], k[MP_MIDDLE_MCP], k[MP_PINKY_MCP], hand)
