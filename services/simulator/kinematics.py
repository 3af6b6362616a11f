"""Small damped-least-squares IK on the simulator's own model.

Not the controller (issue 4 uses mink with limits, collision avoidance and velocity caps); this
is what the simulator itself needs: finding the home pose, setting up task states that satisfy a
success predicate, and the scripted-grasp test. It works on a scratch ``MjData`` and never steps.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from shared import robot


def arm_qpos_indices(model: mujoco.MjModel, side: str) -> np.ndarray:
    return np.array([model.joint(n).qposadr[0] for n in robot.ARM_JOINT_NAMES[side]])


def arm_dof_indices(model: mujoco.MjModel, side: str) -> np.ndarray:
    return np.array([model.joint(n).dofadr[0] for n in robot.ARM_JOINT_NAMES[side]])


def _rot_error(R_target: np.ndarray, R: np.ndarray) -> np.ndarray:
    """World-frame rotation vector taking R to R_target."""
    Re = R_target @ R.T
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, Re.ravel())
    v = np.empty(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


def solve_arm_ik(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    side: str,
    site: str,
    target_pos: np.ndarray,
    target_R: np.ndarray | None = None,
    *,
    iterations: int = 200,
    damping: float = 1e-3,
    rot_weight: float = 0.3,
    posture: Sequence[float] | None = None,
    posture_weight: float = 1e-3,
    tol: float = 1e-4,
    restarts: int = 0,
) -> tuple[np.ndarray, float]:
    """Move one arm's joints in ``data.qpos`` so that ``site`` reaches the target pose.

    Returns (arm joint values, final position error in m). Joint limits are enforced by clipping.
    With ``restarts``, an unconverged solve is retried from seeded perturbations of the start
    (damped least squares can stall near a singularity) and the best solution is kept.
    """
    if restarts:
        qadr = arm_qpos_indices(model, side)
        start = data.qpos[qadr].copy()
        rng = np.random.default_rng(0)
        best: tuple[np.ndarray, float] | None = None
        for k in range(restarts + 1):
            data.qpos[qadr] = start if k == 0 else start + rng.normal(0.0, 0.4, len(qadr))
            q, err = solve_arm_ik(model, data, side, site, target_pos, target_R, iterations=iterations,
                                  damping=damping, rot_weight=rot_weight, posture=posture,
                                  posture_weight=posture_weight, tol=tol)
            if best is None or err < best[1]:
                best = (q, err)
            if err < 1e-3:
                break
        data.qpos[qadr] = best[0]
        mujoco.mj_kinematics(model, data)
        return best
    qadr = arm_qpos_indices(model, side)
    dadr = arm_dof_indices(model, side)
    lo = model.jnt_range[[model.joint(n).id for n in robot.ARM_JOINT_NAMES[side]], 0]
    hi = model.jnt_range[[model.joint(n).id for n in robot.ARM_JOINT_NAMES[side]], 1]
    sid = model.site(site).id
    jacp = np.zeros((3, model.nv))
    jacr = np.zeros((3, model.nv))
    q_post = None if posture is None else np.asarray(posture, float)
    err_p = np.inf
    for _ in range(iterations):
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        p = data.site_xpos[sid]
        R = data.site_xmat[sid].reshape(3, 3)
        e = [np.asarray(target_pos) - p]
        mujoco.mj_jacSite(model, data, jacp, jacr, sid)
        J = [jacp[:, dadr]]
        if target_R is not None:
            e.append(rot_weight * _rot_error(np.asarray(target_R), R))
            J.append(rot_weight * jacr[:, dadr])
        err = np.concatenate(e)
        Jm = np.vstack(J)
        err_p = float(np.linalg.norm(e[0]))
        if np.linalg.norm(err) < tol:
            break
        H = Jm.T @ Jm + damping * np.eye(len(dadr))
        g = Jm.T @ err
        if q_post is not None:
            H += posture_weight * np.eye(len(dadr))
            g += posture_weight * (q_post - data.qpos[qadr])
        dq = np.linalg.solve(H, g)
        n = np.linalg.norm(dq)
        if n > 0.3:
            dq *= 0.3 / n
        data.qpos[qadr] = np.clip(data.qpos[qadr] + dq, lo, hi)
    mujoco.mj_kinematics(model, data)
    return data.qpos[qadr].copy(), float(np.linalg.norm(np.asarray(target_pos) - data.site_xpos[sid]))


def wrist_rotation(fingers: Sequence[float], back: Sequence[float]) -> np.ndarray:
    """Wrist-frame rotation (columns x, y, z) from the finger direction (+z) and back-of-hand normal (+x)."""
    z = np.asarray(fingers, float)
    z = z / np.linalg.norm(z)
    x = np.asarray(back, float)
    x = x - np.dot(x, z) * z
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=-1)


def yaw_of(quat_wxyz: Sequence[float]) -> float:
    """Heading (rotation about world z) of a body's local +x."""
    w, x, y, z = (float(v) for v in quat_wxyz)
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def top_grasp_flange_pose(center: Sequence[float], half_height: float, yaw: float = 0.0,
                          pitch: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Flange pose (position, rotation) of the top grasp of ``robot_mjcf`` around an object centre.

    Fingers point along the heading ``yaw`` and ``pitch`` down, back of the hand up; the object's
    centre lands at :func:`services.simulator.robot_mjcf.grasp_point`. For a box, pass its yaw
    folded into [-pi/4, pi/4] (:func:`fold_box_yaw`) so the pads meet two faces.
    """
    from services.simulator import robot_mjcf as rm

    p = rm.GRASP_PITCH if pitch is None else pitch
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    R = Rz @ wrist_rotation([np.cos(p), 0.0, -np.sin(p)], [np.sin(p), 0.0, np.cos(p)])
    return np.asarray(center, float) - R @ np.asarray(rm.grasp_point(half_height)), R


def fold_box_yaw(yaw: float) -> float:
    """A box looks the same every quarter turn: the equivalent heading in [-pi/4, pi/4]."""
    return float((yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4)


def shoulder_position(side: str) -> np.ndarray:
    """World position of the shoulder (joint 2) of one arm, from the mounting constants."""
    from services.simulator import robot_mjcf as rm

    s = 1.0 if side == "left" else -1.0
    axis = np.array([0.0, s * np.cos(rm.ARM_MOUNT_TILT), -np.sin(rm.ARM_MOUNT_TILT)])
    return np.array([rm.ARM_MOUNT_X, s * rm.ARM_MOUNT_Y, rm.ARM_MOUNT_Z]) + rm.ARM_D1 * axis


def grasp_heading(side: str, xy: Sequence[float], symmetry: float | None = None, yaw: float = 0.0) -> float:
    """A comfortable finger heading for a top grasp at ``xy``: pointing away from the shoulder.

    With ``symmetry`` (e.g. pi/2 for a box of heading ``yaw``) the heading is snapped to the
    nearest of the object's equivalent headings, so the pads meet its faces.
    """
    sh = shoulder_position(side)
    h = float(np.arctan2(xy[1] - sh[1], xy[0] - sh[0]))
    if symmetry is None:
        return h
    k = np.round((h - yaw) / symmetry)
    return float(yaw + k * symmetry)
