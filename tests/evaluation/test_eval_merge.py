"""`egosteer eval-merge`: shards of one evaluation (split by seeds or tasks across processes) give the
table one process gives; shards of different evaluations, or one trial with two outcomes, are refused."""

import json
import shutil

import pytest
from typer.testing import CliRunner

from services.cli import _mount_subapps, app

pytestmark = pytest.mark.slow

EVAL = ["--tasks", "press_button", "--max-time-s", "1", "--width", "64", "--height", "64"]


def _run(args: list[str]):
    _mount_subapps()
    return CliRunner().invoke(app, args)


def _eval(checkpoint, out, *extra: str) -> None:
    r = _run(["eval", "--checkpoint", str(checkpoint), *EVAL, "--out", str(out), *extra])
    assert r.exit_code == 0, r.output


def _trials(d) -> list[tuple]:
    return [(t["task"], t["seed"], t["reason"], round(t["progress"], 6))
            for t in json.loads((d / "results.json").read_text())["trials"]]


@pytest.fixture(scope="module")
def shards(fixed_checkpoint, tmp_path_factory):
    """One 3-trial evaluation, and the same trials as two shards split by --seed0."""
    root = tmp_path_factory.mktemp("merge")
    _eval(fixed_checkpoint, root / "whole", "--trials", "3")
    _eval(fixed_checkpoint, root / "a", "--trials", "2")
    _eval(fixed_checkpoint, root / "b", "--trials", "1", "--seed0", "10002")
    return root


def test_merged_shards_equal_one_process(shards, tmp_path):
    run = json.loads((shards / "a" / "run.json").read_text())
    assert run["weights_sha256"] and run["seed0"] == 10000 and run["image_size"] == [64, 64]
    r = _run(["eval-merge", str(shards / "b"), str(shards / "a"), "--out", str(tmp_path / "m")])
    assert r.exit_code == 0, r.output
    assert sorted(_trials(tmp_path / "m")) == sorted(_trials(shards / "whole"))
    merged = json.loads((tmp_path / "m" / "results.json").read_text())["summary"]
    whole = json.loads((shards / "whole" / "results.json").read_text())["summary"]
    for key in ("tasks", "overall"):
        m, w = merged[key], whole[key]
        if key == "tasks":
            m, w = m["press_button"], w["press_button"]
        assert {k: v for k, v in m.items() if k != "category"} == pytest.approx(
            {k: v for k, v in w.items() if k != "category"}, nan_ok=True)
    assert merged["execution"] == pytest.approx(whole["execution"])
    # the merged directory is itself a shard (trials.jsonl + run.json)
    r = _run(["eval-merge", str(tmp_path / "m"), str(shards / "b"), "--out", str(tmp_path / "m2")])
    assert r.exit_code == 0, r.output
    assert "1 trials in more than one shard" in r.output
    assert sorted(_trials(tmp_path / "m2")) == sorted(_trials(shards / "whole"))


def test_a_trial_in_two_shards_counts_once_or_is_refused(shards, tmp_path):
    r = _run(["eval-merge", str(shards / "a"), str(shards / "whole"), "--out", str(tmp_path / "m")])
    assert r.exit_code == 0, r.output
    assert "counted once" in r.output and len(_trials(tmp_path / "m")) == 3
    forged = tmp_path / "forged"
    shutil.copytree(shards / "b", forged)
    rec = json.loads((forged / "trials.jsonl").read_text())
    rec["progress"] = rec["progress"] + 0.5
    (forged / "trials.jsonl").write_text(json.dumps(rec) + "\n")
    r = _run(["eval-merge", str(shards / "whole"), str(forged), "--out", str(tmp_path / "m3")])
    assert r.exit_code == 2 and "press_button seed 10002" in r.output, r.output


def test_shards_of_another_evaluation_are_refused(shards, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(shards / "b", other)
    run = json.loads((other / "run.json").read_text())
    (other / "run.json").write_text(json.dumps({**run, "blend_steps": 12}))
    r = _run(["eval-merge", str(shards / "a"), str(other), "--out", str(tmp_path / "m")])
    assert r.exit_code == 2 and "blend_steps 12 vs 0" in r.output, r.output
    (other / "run.json").write_text(json.dumps({**run, "weights_sha256": "0" * 64}))
    r = _run(["eval-merge", str(shards / "a"), str(other), "--out", str(tmp_path / "m")])
    assert r.exit_code == 2 and "weights_sha256" in r.output, r.output
    r = _run(["eval-merge", str(tmp_path / "nothing"), "--out", str(tmp_path / "m")])
    assert r.exit_code == 2 and "no trials.jsonl" in r.output, r.output


def test_a_shard_killed_mid_write_counts_what_it_finished(shards, tmp_path):
    dead = tmp_path / "dead"
    shutil.copytree(shards / "whole", dead)
    (dead / "results.json").unlink()
    lines = (dead / "trials.jsonl").read_text().splitlines()
    (dead / "trials.jsonl").write_text("\n".join(lines[:2]) + "\n" + lines[2][:40])
    r = _run(["eval-merge", str(dead), "--out", str(tmp_path / "m")])
    assert r.exit_code == 0, r.output
    assert _trials(tmp_path / "m") == _trials(shards / "whole")[:2]


def test_shards_from_another_cpu_merge_with_a_warning_and_compare_with_one(shards, tmp_path):
    """Every run records its machine (CPU, torch's kernels, versions): shards may come from several
    machines, but a trial can end differently on another CPU type, so the merge and the comparison say so."""
    run = json.loads((shards / "a" / "run.json").read_text())
    assert run["machine"]["cpu"] and run["machine"]["torch"] and "mujoco" in run["machine"]
    other = tmp_path / "other"
    shutil.copytree(shards / "b", other)
    (other / "run.json").write_text(json.dumps({**run, "seed0": 10002, "trials": 1,
                                                "machine": {**run["machine"], "cpu": "Some Other CPU"}}))
    r = _run(["eval-merge", str(shards / "a"), str(other), "--out", str(tmp_path / "m")])
    assert r.exit_code == 0, r.output
    assert "different machines" in r.output and "Some Other CPU" in r.output
    r = _run(["eval-compare", str(shards / "b"), str(other)])
    assert r.exit_code == 0, r.output
    assert "the runs differ in machine" in r.output
    r = _run(["eval-compare", str(shards / "a"), str(shards / "whole")])
    assert r.exit_code == 0 and "differ in machine" not in r.output, r.output
