"""A hand closes on an object and lifts it without dropping it: a scripted grasp through joint targets only."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from services.simulator import robot_mjcf as rm
from services.simulator.core import Simulator
from services.simulator.kinematics import grasp_heading, solve_arm_ik, top_grasp_flange_pose, yaw_of
from shared import robot


def half_height(obj: dict) -> float:
    kind, size = obj["kind"], obj["size"]
    return size[2] if len(size) == 3 else (size[1] if len(size) == 2 else size[0])


def scripted_pick(sim: Simulator, lift: float = 0.15, hold_s: float = 2.0) -> dict[str, float]:
    """Reach above the target, descend, close, lift, hold: joint targets from IK on a scratch copy."""
    info = sim.privileged()
    side, target = info["hand"], info["roles"]["target"]
    obj = info["objects"][target]
    h = half_height(obj)
    centre = np.array(obj["pos"])
    box = len(obj["size"]) == 3  # boxes: pads on two opposite faces; round objects: any heading
    yaw = grasp_heading(side, centre[:2], np.pi / 2 if box else None, yaw_of(obj["quat"]))
    scratch = mujoco.MjData(sim.model)

    def arm_q(offset: np.ndarray) -> np.ndarray:
        p, R = top_grasp_flange_pose(centre + offset, h, yaw)
        scratch.qpos[:] = sim.data.qpos
        q, err = solve_arm_ik(sim.model, scratch, side, f"{side}_flange", p, R, iterations=200, rot_weight=1.0,
                              damping=1e-4, restarts=6)
        assert err < 2e-3, f"target out of reach ({err * 1000:.1f} mm)"
        return q

    targets = sim.joint_state().target.copy()
    arm, hand = robot.ARM_SLICES[side], robot.HAND_SLICES[side]

    def move(q_to: np.ndarray | None, hand_to: tuple[float, ...] | None, seconds: float) -> None:
        q_from, h_from = targets[arm].copy(), targets[hand].copy()
        n = int(seconds / sim.control_dt)
        for i in range(1, n + 1):
            a = i / n
            if q_to is not None:
                targets[arm] = q_from + a * (q_to - q_from)
            if hand_to is not None:
                targets[hand] = h_from + min(1.0, 1.5 * a) * (np.asarray(hand_to) - h_from)
            sim.step(targets)

    above = arm_q(np.array([0, 0, 0.08]))
    move(above, rm.HAND_PREGRASP, 1.2)
    move(arm_q(np.zeros(3)), None, 1.0)
    move(None, rm.HAND_CLOSED, 0.8)
    z0 = sim.object_pose(target)[0][2]
    move(arm_q(np.array([0, 0, lift])), None, 1.5)
    lifted = sim.object_pose(target)[0][2] - z0
    held_at_lift = sim.success()
    move(None, None, hold_s)
    return {"lift": lifted, "final_lift": sim.object_pose(target)[0][2] - z0, "success_at_lift": held_at_lift,
            "success": sim.success(), "touching": side in sim.world.hands_touching(target)}


@pytest.mark.parametrize("seed", [0, 1])  # seed 0: left hand, seed 1: right hand
def test_scripted_grasp_lifts_and_holds(sim_norender, seed):
    sim_norender.reset("pick_up_object", seed)
    r = scripted_pick(sim_norender)
    assert r["lift"] > 0.12 and r["final_lift"] > 0.12, r
    assert r["touching"] and r["success_at_lift"] and r["success"], r


@pytest.mark.slow
def test_scripted_grasp_over_many_seeds(sim_norender):
    """The same script on 12 random scenes (objects of every shape, both hands): how robust the hand is."""
    ok = []
    for seed in range(100, 112):
        sim_norender.reset("pick_up_object", seed)
        try:
            ok.append(scripted_pick(sim_norender, hold_s=1.0)["success"])
        except AssertionError:  # the naive top grasp is out of reach for this placement
            ok.append(False)
    assert np.mean(ok) >= 0.75, ok  # measured 25/30 on seeds 100-129 (misses: reach limits, squeeze-outs)
