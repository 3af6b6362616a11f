"""The task suite: registry, seeding, success predicates, instructions and privileged info."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.simulator.core import Simulator
from services.simulator.scene import SceneBuilder
from services.simulator.tasks import TASKS, Category, InvalidSeed, UnknownTask, make_task

TASK_NAMES = sorted(TASKS)


def test_registry_covers_the_seven_categories():
    assert len(TASKS) >= 12
    assert {cls.category for cls in TASKS.values()} == set(Category)
    for name, cls in TASKS.items():
        assert cls.name == name and cls.time_limit > 0 and cls.success_rule and cls.summary


def test_unknown_task_and_bad_seeds_give_clear_errors(sim_norender):
    with pytest.raises(UnknownTask) as e:
        sim_norender.reset("make_coffee", 0)
    msg = str(e.value)
    assert "make_coffee" in msg and all(n in msg for n in TASK_NAMES)
    for seed in (-1, 1.5, "3", True, None, 2**63, [1]):
        with pytest.raises(InvalidSeed, match="seed must be an integer"):
            sim_norender.reset("pick_up_object", seed)  # type: ignore[arg-type]
    sim_norender.reset("pick_up_object", np.int64(5))  # numpy integers are fine


@pytest.mark.parametrize("name", TASK_NAMES)
def test_seed_determines_the_initial_state(name):
    a, b, c = Simulator(image_size=None), Simulator(image_size=None), Simulator(image_size=None)
    a.reset(name, 11)
    b.reset(name, 11)
    c.reset(name, 12)
    np.testing.assert_array_equal(a.data.qpos, b.data.qpos)
    np.testing.assert_array_equal(a.data.qvel, b.data.qvel)
    assert a.instruction == b.instruction
    assert a.model.nq != c.model.nq or not np.array_equal(a.data.qpos, c.data.qpos)
    # the scene description itself is reproducible
    xmls = []
    for _ in range(2):
        t = make_task(name, 3)
        scene = SceneBuilder(**t.scene_kwargs())
        t.build(scene)
        xmls.append(scene.xml())
    assert xmls[0] == xmls[1]


@pytest.mark.parametrize("name", TASK_NAMES)
def test_success_false_at_reset_and_when_idle_true_when_arranged(sim_norender, name):
    sim = sim_norender
    sim.reset(name, 7)
    state = sim.task_state()
    assert not sim.success() and not state.success and not state.failure
    assert 0.0 <= state.progress < 1.0
    # doing nothing (holding the reset targets) until the time limit never succeeds
    hold = sim.joint_state().target
    steps = int(round(sim.task.time_limit / sim.control_dt))
    for _ in range(steps // 50):
        r = sim.step(hold, n=50)
        assert not r.success and not r.failure
    assert sim.time == pytest.approx(sim.task.time_limit, abs=0.6)
    state = sim.task_state()
    assert state.timed_out and state.done and not state.success
    # a state set up to satisfy the predicate does
    sim.task.arrange_success(sim.world)
    assert sim.success(), f"{name}: arranged state does not satisfy the success predicate"
    assert sim.task_state().progress == 1.0


@pytest.mark.parametrize("name", TASK_NAMES)
def test_instructions_three_levels_and_privileged_info(sim_norender, name):
    sim = sim_norender
    sim.reset(name, 4)
    ins = sim.task.instructions()
    limits = {1: 20, 2: 40, 3: 70}  # word limits of the paper's labelling prompt (appendix B)
    for level in (1, 2, 3):
        texts = ins.level(level)
        assert len(texts) >= 2 and len(set(texts)) == len(texts)
        for t in texts:
            assert t[0].isupper() and t.endswith(".") and len(t.split()) < limits[level], t
            # the labelling prompt's vocabulary rule: no 'robot', 'gripper', 'finger', 'human'
            assert not any(w in t.lower() for w in ("robot", "gripper", "finger", "human")), t
    assert sim.instruction in ins.all()
    hand = sim.task.hand
    if hand in ("left", "right"):  # a hand-specific task names its hand at every level
        assert all(f"{hand} hand" in t for t in ins.all())
    info = sim.privileged()
    json.dumps(info)  # plain data, ready for an RPC reply
    assert info["task"] == name and info["hand"] == hand and info["instruction"] == sim.instruction
    for role, value in info["roles"].items():
        for body in [value] if isinstance(value, str) else value:
            if role in ("giver", "receiver", "joint", "handle"):
                continue
            sim.model.body(body)  # every role names a body of the scene
    assert info["objects"] and all(len(o["pos"]) == 3 and len(o["quat"]) == 4 for o in info["objects"].values())


def test_instruction_level_can_be_chosen(sim_norender):
    for level in (1, 2, 3):
        sim_norender.reset("stack_cubes", 2, instruction_level=level)
        assert sim_norender.instruction in sim_norender.task.instructions().level(level)
    with pytest.raises(ValueError):
        sim_norender.reset("stack_cubes", 2, instruction_level=4)


def test_scenes_are_cluttered_and_disambiguated_by_language(sim_norender):
    """The target always has a look-alike of the same noun in another colour (pick_up_object)."""
    for seed in range(6):
        sim_norender.reset("pick_up_object", seed)
        t = sim_norender.task
        objs = sim_norender.task.objects
        assert len([o for o in objs.values() if o.movable]) >= 3
        same_noun = [n for n, o in objs.items() if o.extra.get("noun") == t.noun and n != t.target]
        same_color = [n for n, o in objs.items() if o.color == t.color and n != t.target]
        assert same_noun or same_color
