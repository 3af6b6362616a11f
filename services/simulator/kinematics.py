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
) -> tuple[np.ndarray, float]:
    """Move one arm's joints in ``data.qpos`` so that ``site`` reaches the target pose.

    Returns (arm joint values, final position error in m). Joint limits are enforced by clipping.
    """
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
