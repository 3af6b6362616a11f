"""Unseen paraphrases: never a training template, always naming the same target and hand."""

import re

import pytest

from services.evaluation.paraphrase import ParaphraseError, candidates, unseen_paraphrase

KEEP = {"left", "right", "both", "red", "green", "blue", "yellow", "orange", "purple", "pink", "white", "black",
        "top", "bottom", "ball", "cube", "block", "box", "button", "drawer", "laptop", "bottle", "can", "peg", "bowl",
        "plate", "bucket", "stain", "sponge", "cup"}


def _words(s: str) -> set[str]:
    return set(re.findall(r"[a-z]+", s.lower()))


def test_every_task_gets_an_unseen_paraphrase_that_names_the_same_target():
    from services.simulator.core import Simulator
    from services.simulator.tasks import TASKS

    sim = Simulator(image_size=None)
    for task in sorted(TASKS):
        for seed in (10_000, 10_001, 10_002):
            sim.reset(task, seed)
            seen = sim.task.instructions().all()
            p = unseen_paraphrase(sim.instruction, seed, seen)
            assert p not in seen and p.lower().rstrip(".?") not in {s.lower().rstrip(".?") for s in seen}
            kept = _words(sim.instruction) & KEEP
            assert kept <= _words(p), f"{task}: {sim.instruction!r} -> {p!r} lost {kept - _words(p)}"
            assert unseen_paraphrase(sim.instruction, seed, seen) == p, "deterministic in (instruction, seed)"


def test_seeds_vary_the_phrasing_and_templates_are_skipped():
    instr = "Pick up the red cube with the left hand."
    assert len({unseen_paraphrase(instr, s, [instr]) for s in range(10)}) > 2
    first = candidates(instr, 0)[0]
    assert unseen_paraphrase(instr, 0, [instr, first]) != first
    with pytest.raises(ParaphraseError):
        unseen_paraphrase(instr, 0, candidates(instr, 0))
