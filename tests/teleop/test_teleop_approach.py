"""The scripted operator's ways onto a grasp: stop above it and pause ("hover"), one continuous
move that comes down onto it ("sweep"), or that move by an operator who never varies ("steady")."""

import numpy as np
import pytest

from services.simulator.core import Simulator
from services.teleop.recorder import EpisodeRecorder
from services.teleop.scripted.expert import Expert, Style
from services.teleop.scripted.tasks import task_side
from services.teleop.stack import RobotStack


def _reach(approach: str, task: str = "pick_up_object", seed: int = 5, ticks: int = 700) -> tuple[np.ndarray, np.ndarray]:
    """The task hand's commanded wrist positions and hand joints, tick by tick, from the expert alone."""
    sim = Simulator(image_size=None)
    sim.reset(task, seed)
    ex = Expert(sim, np.random.default_rng(seed), 0.01, approach=approach)
    side = task_side(ex, ex.info["roles"]["target"])
    ex.start()
    pos, hand = [], []
    for _ in range(ticks):
        if not ex.step():
            break
        pos.append(ex.wrist[side][:3, 3].copy())
        hand.append(ex.hand[side].copy())
    sim.close()
    return np.array(pos), np.array(hand)


def _approach_phase(pos: np.ndarray, hand: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Per-tick speeds from when the wrist leaves its start to when the hand starts closing, the
    wrist's height there (the grasp), and the path in between."""
    moved = np.flatnonzero(np.linalg.norm(pos - pos[0], axis=1) > 0.01)[0]
    flex = hand[:, 1:].sum(axis=1)  # the fingers' flexion (joint 0 turns the thumb into opposition)
    closing = moved + int(np.flatnonzero(flex[moved:] > flex[moved] + 0.05)[0])
    speed = np.linalg.norm(np.diff(pos[moved:closing], axis=0), axis=1)
    return speed, float(pos[closing, 2]), pos[moved:closing]


def test_unknown_approach_is_refused():
    with pytest.raises(ValueError, match="unknown approach"):
        Style.sample(np.random.default_rng(0), approach="dive")


def test_hover_stops_above_the_grasp_and_sweep_does_not():
    """Hover: the wrist stands still above the object before the descent. Sweep: it is moving all
    the way until it is at the grasp, and arrives from above (no horizontal offset once low)."""
    for approach in ("hover", "sweep", "steady"):
        pos, hand = _reach(approach)
        speed, z_grasp, path = _approach_phase(pos, hand)
        high = path[1:, 2] > z_grasp + 0.03  # more than 3 cm above where the hand closes
        still_high = (speed < 2e-4) & high
        if approach == "hover":
            assert still_high.sum() >= 3, "hover pauses at the pre-grasp height"
        else:
            assert not still_high.any(), f"sweep stopped {still_high.sum()} ticks above the grasp"
            low = path[:, 2] < z_grasp + 0.02
            end = path[-1, :2]
            assert np.linalg.norm(path[low, :2] - end, axis=1).max() < 0.01, "comes down from above"


def test_sweep_demonstrations_succeed_and_say_so():
    st = RobotStack(image_size=None)
    for task in ("pick_up_object", "press_button"):
        rec = EpisodeRecorder()
        r = st.run_episode(task, 5, recorder=rec, approach="sweep")
        assert r.success, f"{task}: {r.reason}"
        assert r.status["approach"] == "sweep"
    r = st.run_episode("pick_up_object", 5)
    assert r.success and r.status["approach"] == "hover"


def test_steady_operator_is_the_same_every_episode():
    """Steady: one style whatever the seed (no tempo, pause or height drawn); the varied operator's
    style differs between seeds."""
    a, b = (Style.sample(np.random.default_rng(s), approach="steady") for s in (1, 2))
    assert a == b and a.hesitation == (0.0, 0.0) and a.sweeps
    assert Style.sample(np.random.default_rng(1)) != Style.sample(np.random.default_rng(2))


def test_steady_demonstrations_succeed_and_say_so():
    st = RobotStack(image_size=None)
    for task in ("pick_up_object", "open_drawer"):
        r = st.run_episode(task, 7, recorder=EpisodeRecorder(), approach="steady")
        assert r.success, f"{task}: {r.reason}"
        assert r.status["approach"] == "steady"
