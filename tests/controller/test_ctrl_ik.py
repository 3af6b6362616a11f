"""Arm IK (mink): reaches reachable targets, respects limits, never collides the arms, never jumps."""

import numpy as np
import pytest

from services.controller.ik import ArmIK, IKConfig
from shared.geometry import axis_angle_to_matrix


def _random_reachable(ik: ArmIK, rng: np.random.Generator, spread: float = 0.5) -> np.ndarray:
    """A configuration near home (a target that is reachable by construction)."""
    q = ik.home() + rng.uniform(-spread, spread, 14)
    return np.clip(q, ik.lower + 0.05, ik.upper - 0.05)


def test_reaches_reachable_targets_within_5mm_and_3deg():
    ik = ArmIK(IKConfig(collision_avoidance=False))
    rng = np.random.default_rng(0)
    worst_p, worst_r = 0.0, 0.0
    for _ in range(12):
        q_goal = _random_reachable(ik, rng)
        targets = {s: ik.flange_pose(s, q_goal) for s in ("left", "right")}
        ik.sync(ik.home())
        for s, T in targets.items():
            ik.set_target(s, T)
        for _ in range(400):
            ik.step()
        for s, T in targets.items():
            dp, da = ik.errors(s, T)
            worst_p, worst_r = max(worst_p, dp), max(worst_r, da)
    assert worst_p < 0.005 and np.degrees(worst_r) < 3.0, (worst_p, np.degrees(worst_r))


def test_respects_joint_limits_and_the_per_step_cap():
    ik = ArmIK()
    far = ik.flange_pose("left")
    far[:3, 3] += [0.6, -0.8, 0.5]  # far out of reach
    far[:3, :3] = axis_angle_to_matrix([1, 0, 0], 2.5) @ far[:3, :3]
    ik.set_target("left", far)
    q_prev = ik.q
    for _ in range(300):
        q = ik.step()
        assert np.all(q >= ik.lower - 1e-9) and np.all(q <= ik.upper + 1e-9)
        assert np.all(np.abs(q - q_prev) <= ik.max_step + 1e-9), "a step exceeded the joint velocity cap"
        q_prev = q


def test_unreachable_target_is_approached_never_jumped_to():
    ik = ArmIK()
    start = ik.flange_pose("right")
    goal = start.copy()
    goal[:3, 3] += [1.5, 0.0, 0.0]  # 1.5 m ahead: unreachable
    ik.set_target("right", goal)
    d = [np.linalg.norm(ik.flange_pose("right")[:3, 3] - goal[:3, 3])]
    for _ in range(200):
        ik.step()
        d.append(np.linalg.norm(ik.flange_pose("right")[:3, 3] - goal[:3, 3]))
    d = np.array(d)
    assert d[-1] < d[0] - 0.1, "the arm moved toward the target"
    assert np.max(np.abs(np.diff(d))) < 0.03, "no jump larger than 3 cm in one 10 ms tick"
    assert np.all(np.isfinite(ik.q))


@pytest.mark.parametrize("seed", range(3))
def test_never_collides_the_arms_even_when_targets_cross(seed):
    ik = ArmIK()
    rng = np.random.default_rng(seed)
    L, R = ik.flange_pose("left"), ik.flange_pose("right")
    worst = np.inf
    for _ in range(4):  # targets that pull the hands through each other
        y = rng.uniform(-0.05, 0.05)
        TL, TR = L.copy(), R.copy()
        TL[:3, 3] = [rng.uniform(0.4, 0.55), y - 0.12, rng.uniform(0.9, 1.05)]
        TR[:3, 3] = [TL[0, 3] + rng.uniform(-0.03, 0.03), y + 0.12, TL[2, 3] + rng.uniform(-0.03, 0.03)]
        ik.set_target("left", TL)
        ik.set_target("right", TR)
        for _ in range(150):
            ik.step()
            worst = min(worst, ik.min_distances()["arms"])
    assert worst > 0.0, f"arms touched (closest {worst * 1000:.1f} mm)"
    assert ik.stats.solver_failures == 0


def test_keeps_forearms_and_palms_off_the_table():
    ik = ArmIK()
    T = ik.flange_pose("left")
    T[:3, 3] += [0.05, -0.05, -0.35]  # well below the table top
    ik.set_target("left", T)
    worst = np.inf
    for _ in range(300):
        ik.step()
        worst = min(worst, ik.min_distances()["table"])
    assert worst > -0.002, f"palm went {-worst * 1000:.1f} mm into the table"


def test_step_time_is_well_inside_the_10ms_period():
    import time

    ik = ArmIK()
    T = ik.flange_pose("left")
    ts = []
    for k in range(300):
        T2 = T.copy()
        T2[:3, 3] += 0.05 * np.array([np.sin(k / 30), np.cos(k / 30) - 1, 0.0])
        ik.set_target("left", T2)
        t0 = time.perf_counter()
        ik.step()
        ts.append(time.perf_counter() - t0)
    assert np.median(ts) < 0.005
