"""The stack checkpoint's build recipe runs end to end: demonstrations -> stages -> DAgger -> installed policy.

The committed recipe takes hours here; ``steps_scale`` runs the same chain (the same configs, data
mixture, DAgger round and stage hand-offs) with a handful of steps, so a broken stage fails in CI.
"""

import json

import pytest

# five stages and a DAgger round: 165 s here, and CI machines have run the suite 1.6-2.5x slower than
# this one, so the 300 s hang guard would cut a healthy run
pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


def _small(st: dict) -> dict:
    """One stage of a recipe with one attempt per DAgger round and one demonstration per demo set."""
    out = dict(st)
    if "dagger_round" in st:
        out["dagger_round"] = {**st["dagger_round"], "attempts": 1}
    if "demos" in st:
        out["demos"] = [{**d, "episodes": 1} for d in st["demos"]]
    return out


def test_the_staged_sim_recipe_builds_an_installable_policy(tmp_path):
    from services.evaluation.loop import SIM_RECIPE_V3, build_sim_checkpoint
    from services.policy.model.checkpoint import read_config

    recipe = {**SIM_RECIPE_V3, "tasks": ["press_button"], "demos": 1, "image_size": (64, 48),
              "stages": [_small(st) for st in SIM_RECIPE_V3["stages"]]}
    said = []
    out = build_sim_checkpoint(tmp_path / "model", tmp_path / "work", recipe=recipe, say=said.append, steps_scale=0.001)
    cfg = read_config(out)
    assert cfg.flow.inference_noise_scale == 0.0, "served with the noise scale every measurement used"
    built = json.loads((out / "recipe.json").read_text())["built"]
    stages = [b["stage"] for b in built if "steps" in b]
    assert stages == ["posttrain", "continue", "dagger", "act_point", "history"]
    assert [b["steps"] for b in built if "steps" in b] == [6, 7, 3, 3, 2]
    own = [b["demo_shards"] for b in built if "demo_shards" in b]  # the last two stages' clean + disturbed sets
    assert len(own) == 2 and own[0] == own[1], "stages asking for the same demonstrations share one collection"
    assert {p.split("/")[0] for p in own[0]} == {"demos_s0_n1_p0", "demos_s1000_n1_p0.015"}
    assert cfg.act_point.enabled and cfg.act_point.reach_fraction and cfg.act_point.reach_site == "fingertips"
    assert cfg.inputs.history_fps == 10.0, "the last stage's 0.1 s history is what is installed"
    rounds = [b for b in built if "dagger_round" in b]
    assert len(rounds) == 1 and rounds[0]["dagger_round"]["interventions"] >= 0
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["recipe"] == "dagger", "the installed policy is the last stage's"
    shard = next((tmp_path / "work" / "demos_s1000_n1_p0.015").glob("*.tar"))
    import tarfile

    with tarfile.open(shard) as tf:
        robot = json.loads(tf.extractfile(next(n for n in tf.getnames() if n.endswith(".robot.json"))).read())
    assert robot["perturbation_sigma_m"] == 0.015, "the second set is disturbed (DART) and says so"
    assert any("DAgger round" in s for s in said)
