"""The whole in-process path: scripted demonstrations, a policy with the operator watching, handover."""

import numpy as np
import pytest

from services.teleop.policy_drivers import FunctionPolicy
from services.teleop.scripted.operator import InterventionPlan
from services.teleop.stack import RobotStack
from shared.layout import CHUNK_HORIZON, LEFT, RIGHT


@pytest.fixture(scope="module")
def stack():
    return RobotStack(image_size=None)


def drifting_policy(latency: int = 4) -> FunctionPolicy:
    """A stand-in for a model: keeps the hands still except a slow drift of both wrists."""

    def fn(step, state, prefix):
        base = prefix[-1] if len(prefix) else state
        out = np.repeat(base[None], CHUNK_HORIZON, 0)
        for k in range(len(prefix), CHUNK_HORIZON):
            out[k, LEFT.wrist_pos] += (k - len(prefix) + 1) * np.array([0.0, 0.0006, 0.0005])
            out[k, RIGHT.wrist_pos] += (k - len(prefix) + 1) * np.array([0.0, 0.0006, 0.0005])
        out[: len(prefix)] = prefix
        return out

    return FunctionPolicy(fn, latency_steps=latency)


def test_handover_mid_task_is_continuous():
    """Policy drives, the operator presses the pedal at 2 s and finishes the task: no jump at the press."""
    st = RobotStack(image_size=None, policy=drifting_policy())
    log = []

    def on_tick(s, out):
        log.append((out.mode.value, {side: s.sim.gt.wrist_pose(s.sim.data, side)[:3, 3].copy() for side in ("left", "right")},
                    {side: s.controller.commanded_wrist(side)[:3, 3].copy() for side in ("left", "right")},
                    np.concatenate([s.controller.hand_joints("left"), s.controller.hand_joints("right")])))

    r = st.run_episode("pick_up_object", 1, driver="policy", plan=InterventionPlan(at=(2.0,)), on_tick=on_tick)
    modes = [m for m, *_ in log]
    k = modes.index("intervention")
    assert k > 150, "the policy drove first"
    for i in range(k - 1, k + 3):  # the ticks around the press
        for side in ("left", "right"):
            assert np.linalg.norm(log[i + 1][1][side] - log[i][1][side]) < 0.005, "end-effector jump < 5 mm"
            assert np.linalg.norm(log[i + 1][2][side] - log[i][2][side]) < 0.005, "commanded jump < 5 mm"
        assert np.abs(log[i + 1][3] - log[i][3]).max() < 0.02, "hand joints < 0.02 rad"
    assert r.interventions and r.interventions[0][0] > 0
    assert r.success, "the operator completed the task after taking over"
    ex = r.status["arbiter"]["executor"]
    assert ex["idle_ticks"] == 0 and ex["late_chunks"] == 0


def test_watching_operator_hands_back_and_the_policy_continues():
    st = RobotStack(image_size=None, policy=drifting_policy())
    r = st.run_episode("press_button", 2, driver="policy", plan=InterventionPlan(at=(1.0,), handback_after=1.0),
                       max_time=4.0)
    assert len(r.interventions) == 1
    start, end = r.interventions[0]
    assert end > start and (end - start) >= 25, "about 1 s of correction, then back to the policy"
    assert r.status["arbiter"]["mode"] == "policy"


def test_same_seed_same_demonstration_different_seeds_differ(stack):
    a = stack.run_episode("press_button", 3)
    b = stack.run_episode("press_button", 3)
    c = stack.run_episode("press_button", 4)
    assert a.success and b.success
    assert a.ticks == b.ticks, "a seed fully determines the demonstration"
    assert a.ticks != c.ticks, "natural variation across seeds"


@pytest.mark.slow
@pytest.mark.parametrize("task", ["pick_up_object", "stack_cubes", "press_button", "lift_box"])
def test_scripted_operator_solves_tasks_through_the_full_path(stack, task):
    ok = sum(stack.run_episode(task, seed).success for seed in range(3))
    assert ok >= 2, f"{task}: {ok}/3"


def test_takeover_reaches_at_once_and_parks_the_idle_hand_beside_it():
    """After the pedal the working hand moves within a third of a second (the script's own start),
    not after the idle hand has been parked (which put ~1.25 s of a still working hand at the head
    of every one-handed DAgger segment); the idle hand the policy let drift goes back to its
    parking place meanwhile, and not a step further out."""
    st = RobotStack(image_size=None, policy=drifting_policy())
    log = []

    def on_tick(s, out):
        log.append((s.sim.time, out.mode.value, {side: s.sim.gt.wrist_pose(s.sim.data, side)[:3, 3].copy()
                                                 for side in ("left", "right")}))

    r = st.run_episode("pick_up_object", 1, driver="policy", plan=InterventionPlan(at=(2.0,)), on_tick=on_tick,
                       max_time=5.0)
    hand = st.sim.privileged()["hand"]
    idle = "right" if hand == "left" else "left"
    k = [m for _, m, _ in log].index("intervention")
    t0, _, w0 = log[k]
    moved = next(t for t, _, w in log[k:] if np.linalg.norm(w[hand] - w0[hand]) > 0.01) - t0
    assert moved < 0.5, f"the working hand waited {moved:.2f} s after the takeover"
    idle_moved = next(t for t, _, w in log[k:] if np.linalg.norm(w[idle] - w0[idle]) > 0.01) - t0
    assert idle_moved < 0.5, "the drifted idle hand is parked at the same time"
    home = log[0][2][idle]
    s = 1.0 if idle == "left" else -1.0
    park = home + np.array([-0.08, s * 0.12, 0.02])
    assert np.linalg.norm(log[-1][2][idle] - park) < 0.03, "parked where the demonstrations park it"
    assert r.interventions
