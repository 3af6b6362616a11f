"""The stack checkpoint's build recipe runs end to end: demonstrations -> stages -> DAgger -> installed policy.

The committed recipe takes hours here; ``steps_scale`` runs the same chain (the same configs, data
mixture, DAgger round and stage hand-offs) with a handful of steps, so a broken stage fails in CI.
"""

import json

import pytest

pytestmark = pytest.mark.slow


def test_the_staged_sim_recipe_builds_an_installable_policy(tmp_path):
    from services.evaluation.loop import SIM_RECIPE_V2, build_sim_checkpoint
    from services.policy.model.checkpoint import read_config

    recipe = {**SIM_RECIPE_V2, "tasks": ["press_button"], "demos": 1, "image_size": (64, 48),
              "stages": [{**st, **({"dagger_round": {**st["dagger_round"], "attempts": 1}} if "dagger_round" in st else {})}
                         for st in SIM_RECIPE_V2["stages"]]}
    said = []
    out = build_sim_checkpoint(tmp_path / "model", tmp_path / "work", recipe=recipe, say=said.append, steps_scale=0.001)
    cfg = read_config(out)
    assert cfg.flow.inference_noise_scale == 0.0, "served with the noise scale every measurement used"
    built = json.loads((out / "recipe.json").read_text())["built"]
    stages = [b["stage"] for b in built if "steps" in b]
    assert stages == ["posttrain", "continue", "dagger"]
    assert [b["steps"] for b in built if "steps" in b] == [6, 7, 3]
    rounds = [b for b in built if "dagger_round" in b]
    assert len(rounds) == 1 and rounds[0]["dagger_round"]["interventions"] >= 0
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["recipe"] == "dagger", "the installed policy is the last stage's"
    assert any("DAgger round" in s for s in said)
