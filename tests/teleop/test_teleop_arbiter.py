"""The arbiter core: who drives, relative mapping, RTC execution, bad operator and policy input."""

import numpy as np
import pytest

from services.teleop.arbiter import Arbiter, ArbiterConfig, Mode, RobotView
from services.teleop.policy_drivers import FunctionPolicy
from shared.geometry import axis_angle_to_matrix, make_transform, transform_to_pose
from shared.layout import CHUNK_HORIZON, hand_pose, state_vector
from shared.schemas import ActionChunk, GloveState, PedalEvent, TrackerPose

SIDES = ("left", "right")
TIPS = np.tile(np.array([0.0, 0.0, 0.18]), (5, 1))


def robot_state(dx: float = 0.0) -> np.ndarray:
    L = make_transform(axis_angle_to_matrix([1, 0, 0], 2.0), [0.1 + dx, 0.2, 0.6])
    R = make_transform(axis_angle_to_matrix([1, 0, 0], 2.2), [-0.1 + dx, 0.2, 0.6])
    return state_vector(L, TIPS, R, TIPS)


def view(state: np.ndarray | None = None, q: float = 0.3) -> RobotView:
    s = robot_state() if state is None else state
    return RobotView.from_state(s, {side: np.full(6, q) for side in SIDES})


def operator(arb: Arbiter, t: float, offset=(0.0, 0.0, 0.0), glove: float = 0.2) -> None:
    for side in SIDES:
        T = make_transform(axis_angle_to_matrix([0, 0, 1], 0.5), np.array([1.0, 2.0, 1.0]) + np.asarray(offset))
        p, q = transform_to_pose(T)
        arb.on_message(TrackerPose(side=side, position=p, quat_wxyz=q), t)
        arb.on_message(GloveState(side=side, angles=np.full(6, glove)), t)


def test_teleop_follows_the_operators_relative_motion():
    arb = Arbiter()
    v = view()
    arb.start("teleop", 0.0, v)
    operator(arb, 0.0)
    out = arb.tick(0.0, v)
    for s in SIDES:  # engaged at the first sample: the command is the robot's own pose
        assert np.allclose(out.wrist[s], v.wrist(s), atol=1e-9)
        assert np.allclose(out.hand[s].joints, 0.3)
    operator(arb, 0.01, offset=(0.01, 0.0, 0.0), glove=0.3)
    out = arb.tick(0.01, v)
    moved = np.linalg.norm(out.wrist["left"][:3, 3] - v.wrist("left")[:3, 3])
    assert abs(moved - 0.01) < 1e-9  # the hand moved 1 cm, so does the robot (rigid relative mapping)
    assert out.hand["left"].joints[2] > 0.3 and not out.intervention and out.mode == Mode.TELEOP


def test_tracker_nan_and_jumps_are_rejected_and_the_robot_holds():
    arb = Arbiter()
    v = view()
    arb.start("teleop", 0.0, v)
    operator(arb, 0.0)
    first = arb.tick(0.0, v).wrist["left"].copy()
    assert not arb.on_tracker("left", np.full((4, 4), np.nan), 0.01)
    with pytest.raises(ValueError):  # NaN never even becomes a message
        TrackerPose(side="left", position=np.array([np.nan, 0, 0]), quat_wxyz=np.array([1.0, 0, 0, 0]))
    jumped = make_transform(axis_angle_to_matrix([0, 0, 1], 0.5), [1.5, 2.0, 1.0])  # 50 cm in 10 ms
    assert not arb.on_tracker("left", jumped, 0.01)
    out = arb.tick(0.01, v)
    assert np.allclose(out.wrist["left"], first), "held the last good pose"
    assert arb.guard.rejects["tracker_jump"] == 1 and arb.guard.rejects["tracker_nonfinite"] == 1
    # a tracker that re-acquired (stays at the new place) is re-anchored: no jump of the robot
    for k in range(12):
        arb.on_tracker("left", jumped, 0.02 + 0.01 * k)
    out = arb.tick(0.2, v)
    assert arb.counts["reanchors"] == 1
    assert np.allclose(out.wrist["left"], v.wrist("left"), atol=1e-9)


def test_glove_out_of_range_is_rejected():
    arb = Arbiter()
    v = view()
    arb.start("teleop", 0.0, v)
    operator(arb, 0.0)
    arb.tick(0.0, v)
    assert not arb.on_glove("left", np.full(6, 4.0), 0.01)
    assert not arb.on_glove("left", np.array([0.1, 0.1, np.inf, 0.1, 0.1, 0.1]), 0.01)
    assert arb.guard.rejects["glove_range"] == 2
    out = arb.tick(0.01, v)
    assert np.allclose(out.hand["left"].joints, 0.3)


def _fn_policy(latency: int = 4) -> FunctionPolicy:
    def fn(step, state, prefix):
        out = np.repeat(state[None], CHUNK_HORIZON, 0)
        for k in range(CHUNK_HORIZON):
            out[k, 0] = state[0] + 0.001 * (step + k)  # the left wrist's x encodes the step
        out[: len(prefix)] = prefix
        return out

    return FunctionPolicy(fn, latency_steps=latency)


def test_policy_chunks_keep_the_rtc_schedule_with_an_inference_delay_of_4():
    pol = _fn_policy(4)
    arb = Arbiter(policy=pol)
    v = view()
    arb.start("policy", 0.0, v)
    xs = []
    t = 0.0
    while t < 5.0:
        out = arb.tick(t, v)
        xs.append((arb.action_step_at(t), out.wrist["left"][0, 3]))
        t = round(t + 0.01, 10)
    ex = arb.executor.stats
    assert ex.idle_ticks == 0 and ex.late_chunks == 0 and ex.fallback_steps == 0 and ex.bad_chunks == 0
    assert ex.startup_ticks == 4
    # after startup every action step executes its own planned value once, in order
    by_step = {}
    for step, x in xs:
        by_step.setdefault(step, set()).add(round(x, 9))
    steps = sorted(s for s in by_step if s >= 4)
    assert steps == list(range(4, steps[-1] + 1)), "no skipped action steps"
    assert all(len(by_step[s]) == 1 for s in steps), "one target per step"
    vals = [by_step[s].pop() for s in steps]
    assert np.all(np.diff(vals) > 0), "no repeated steps"


def test_bad_and_stale_chunks_are_rejected_and_execution_continues():
    pol = _fn_policy(4)
    arb = Arbiter(policy=pol)
    v = view()
    arb.start("policy", 0.0, v)
    for k in range(30):
        arb.tick(k * 0.01, v)
    before = arb.executor.stats.chunks
    assert not arb.on_chunk((999, np.zeros((32, 48))), 0.3)  # nobody asked for step 999
    assert not arb.on_chunk((8, np.zeros((32, 47))), 0.3)  # wrong shape
    ref = robot_state()
    rel = np.zeros((32, 48), np.float32)
    rel[:, 3] = rel[:, 7] = rel[:, 27] = rel[:, 31] = 1.0  # identity rot6d
    chunk = ActionChunk(chunk_id=1, start_step=0, delay=4, actions=rel, reference_state=ref.astype(np.float32),
                        prefix=rel[:4])
    assert not arb.on_chunk(chunk, 0.3)  # start step 0 was answered long ago: stale
    assert arb.rejects["chunk_stale"] == 2 and arb.rejects["chunk_shape"] + arb.rejects["chunk_rejected"] >= 1
    for k in range(30, 90):
        out = arb.tick(k * 0.01, v)
    assert arb.executor.stats.chunks > before and np.all(np.isfinite(out.wrist["left"]))
    # a chunk computed from frames 2 s old is refused by its observation stamp
    old = ActionChunk(chunk_id=3, start_step=arb.executor._next_request or 0, delay=4, actions=rel,
                      reference_state=ref.astype(np.float32), prefix=rel[:4], obs_stamp_ns=1_000_000_000)
    assert not arb.on_chunk(old, 0.9, now_ns=3_000_000_000)
    assert arb.rejects["chunk_stale_timestamp"] == 1
    with pytest.raises(ValueError):  # a wrong-shaped chunk cannot even be a message
        ActionChunk(chunk_id=2, start_step=8, delay=4, actions=rel[:20], reference_state=ref.astype(np.float32),
                    prefix=rel[:4])


def test_pedal_storm_toggles_at_most_once_per_debounce_interval():
    pol = _fn_policy(4)
    arb = Arbiter(policy=pol)
    v = view()
    arb.start("policy", 0.0, v)
    operator(arb, 0.0)
    arb.tick(0.0, v)
    for k in range(50):  # 50 presses within 50 ms
        arb.on_message(PedalEvent(pressed=True), 0.01 + 0.001 * k)
        arb.on_message(PedalEvent(pressed=False), 0.0105 + 0.001 * k)
    out = arb.tick(0.07, v)
    assert arb.mode == Mode.INTERVENTION and out.intervention
    assert arb.guard.rejects["pedal_debounce"] == 49
    assert [e[0] for e in out.events] == ["start"]
    arb.on_pedal(True, 0.5)
    out = arb.tick(0.5, v)
    assert arb.mode == Mode.POLICY and [e[0] for e in out.events] == ["end"]
    assert arb.intervention_steps and arb.intervention_steps[0][1] >= arb.intervention_steps[0][0]


def test_intervention_without_operator_signal_is_refused():
    arb = Arbiter(policy=_fn_policy(4))
    v = view()
    arb.start("policy", 0.0, v)
    arb.on_pedal(True, 0.1)
    arb.tick(0.1, v)
    assert arb.mode == Mode.POLICY and arb.rejects["intervene_without_tracker"] == 1


def test_handback_restarts_the_policy_from_the_commanded_state():
    arb = Arbiter(policy=_fn_policy(4))
    v = view()
    arb.start("policy", 0.0, v)
    operator(arb, 0.0)
    for k in range(20):
        arb.tick(k * 0.01, v)
    arb.on_pedal(True, 0.2)
    arb.tick(0.2, v)
    moved = view(robot_state(dx=0.05))
    arb.on_pedal(True, 0.6)
    out = arb.tick(0.6, moved)
    assert arb.mode == Mode.POLICY
    assert np.allclose(out.wrist["left"][:3, 3], hand_pose(moved.command_state, "left")[0][:3, 3])
