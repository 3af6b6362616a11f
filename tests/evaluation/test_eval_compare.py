"""`egosteer eval-compare`: two evaluations paired on the seeds both ran, with the sign test on the
trials only one solved, so that a refinement's gain is not read off seed luck."""

import json
from dataclasses import replace

import pytest
from typer.testing import CliRunner

from services.cli import _mount_subapps, app
from services.evaluation.compare import compare_trials, sign_test_p
from services.evaluation.report import Trial, read_shard, trial_line, write_run


def _run(args: list[str]):
    _mount_subapps()
    return CliRunner().invoke(app, args)


def _trial(task: str, seed: int, success: bool, kind: str = "template") -> Trial:
    return Trial(task=task, category="Bimanual" if task == "lift_box" else "Non-prehensile", seed=seed,
                 success=success, progress=1.0 if success else 0.3, time_to_success_s=5.0 if success else None,
                 reason="success" if success else "timeout", instruction_kind=kind)


def _write(d, trials, run: dict | None = None) -> None:
    d.mkdir(parents=True)
    (d / "trials.jsonl").write_text("".join(trial_line(t) for t in trials))
    write_run(d, run or {"checkpoint": str(d), "latency_steps": 4, "image_size": [128, 96], "noise_scale": 0.0})


def test_sign_test_is_the_exact_binomial():
    assert sign_test_p(0, 0) == 1.0
    assert sign_test_p(9, 3) == pytest.approx(2 * (1 + 12 + 66 + 220) / 4096)  # 0.146
    assert sign_test_p(3, 9) == sign_test_p(9, 3)
    assert sign_test_p(10, 0) == pytest.approx(2 / 1024)
    assert sign_test_p(5, 5) == 1.0


def test_counts_pair_trials_by_task_seed_and_instruction_kind():
    # A solves lift_box seeds 0-6 of 10; B solves 0-3 and 8; press_button: A 0, B seeds 0-1
    a = [_trial("lift_box", s, s < 7) for s in range(10)] + [_trial("press_button", s, False) for s in range(10)]
    b = [_trial("lift_box", s, s < 4 or s == 8) for s in range(10)] + [_trial("press_button", s, s < 2) for s in range(10)]
    b.append(_trial("lift_box", 0, True, kind="unseen_paraphrase"))  # another trial, not seed 0's twin
    r = compare_trials(a, b)
    box = r["tasks"]["lift_box"]
    assert (box["a"], box["b"], box["both"], box["only_a"], box["only_b"]) == (7, 5, 4, 3, 1)
    assert box["delta_points"] == pytest.approx(-20) and box["p"] == pytest.approx(sign_test_p(3, 1))
    assert r["overall"]["only_a"] == 3 and r["overall"]["only_b"] == 3 and r["overall"]["p"] == 1.0
    # the mean over tasks of each task's rate: A (0.7 + 0) / 2, B (0.5 + 0.2) / 2
    assert r["average_task_success"]["a"] == pytest.approx(0.35)
    assert r["average_task_success"]["b"] == pytest.approx(0.35)
    assert r["unpaired"] == {"only_in_a": 0, "only_in_b": 1}


def test_cli_compares_a_real_evaluation_with_a_changed_copy(fixed_checkpoint, tmp_path):
    r = _run(["eval", "--checkpoint", str(fixed_checkpoint), "--tasks", "press_button", "--trials", "3",
              "--max-time-s", "1", "--width", "64", "--height", "64", "--out", str(tmp_path / "a")])
    assert r.exit_code == 0, r.output
    trials, run = read_shard(tmp_path / "a")
    assert len(trials) == 3 and run is not None
    same = _run(["eval-compare", str(tmp_path / "a"), str(tmp_path / "a")])
    assert same.exit_code == 0, same.output
    assert "+0.0 points" in same.output and "warning" not in same.output
    # B: the same trials with the first one solved, run at another delay
    flipped = [replace(trials[0], success=True, reason="success", progress=1.0), *trials[1:]]
    _write(tmp_path / "b", flipped, {**run, "latency_steps": run["latency_steps"] + 1})
    r = _run(["eval-compare", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "cmp")])
    assert r.exit_code == 0, r.output
    assert "warning: the runs differ in latency_steps: 4 vs 5" in r.output
    res = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    base = sum(t.success for t in trials)
    assert res["overall"]["a"] == base and res["overall"]["b"] == base + (not trials[0].success)
    assert (tmp_path / "cmp" / "compare.md").read_text().startswith("### A = ")


def test_a_table_of_several_runs_pairs_each_with_the_baseline_on_the_trials_all_ran(tmp_path):
    """Three runs, one of which also ran a trial the others did not: the table counts the shared
    trials only, says how many it left out, and gives each candidate its split against the first run."""
    _write(tmp_path / "base", [_trial("lift_box", s, s < 5) for s in range(8)] + [_trial("press_button", s, False) for s in range(8)])
    _write(tmp_path / "c1", [_trial("lift_box", s, s < 3) for s in range(8)] + [_trial("press_button", s, s < 4) for s in range(8)])
    _write(tmp_path / "c2", [_trial("lift_box", s, 2 <= s < 8) for s in range(9)] + [_trial("press_button", s, False) for s in range(8)],
           {"checkpoint": "c2", "latency_steps": 5, "image_size": [128, 96], "noise_scale": 0.0})
    r = _run(["eval-compare", str(tmp_path / "base"), str(tmp_path / "c1"), str(tmp_path / "c2"), "--out", str(tmp_path / "t")])
    assert r.exit_code == 0, r.output
    assert f"warning: {tmp_path / 'c2'} differs from the baseline in latency_steps: 4 vs 5" in r.output
    res = json.loads((tmp_path / "t" / "compare.json").read_text())
    assert res["tasks"] == {"lift_box": 8, "press_button": 8}
    base, c1, c2 = res["rows"]
    assert (base["successes"], c1["successes"], c2["successes"]) == (5, 7, 6)
    assert c1["tasks"] == {"lift_box": 3, "press_button": 4}
    # c1 against the base: lift_box seeds 3-4 only the base, press_button 0-3 only c1
    assert (c1["vs_baseline"]["only_a"], c1["vs_baseline"]["only_b"]) == (2, 4)
    # c2: lift_box 0-1 only the base, 5-7 only c2; its seed 8 is not in every run
    assert (c2["vs_baseline"]["only_a"], c2["vs_baseline"]["only_b"]) == (2, 3) and c2["not_compared"] == 1
    assert c1["average_task_success"] == pytest.approx((3 / 8 + 4 / 8) / 2)
    md = (tmp_path / "t" / "compare.md").read_text()
    assert "| 2 : 4 |" in md and "5/16" in md and f"{tmp_path / 'c2'} 1" in md


def test_cli_refuses_runs_without_a_shared_trial(tmp_path):
    _write(tmp_path / "a", [_trial("lift_box", s, True) for s in range(3)])
    _write(tmp_path / "b", [_trial("lift_box", s, True) for s in range(10, 13)])
    r = _run(["eval-compare", str(tmp_path / "a"), str(tmp_path / "b")])
    assert r.exit_code == 2 and "share no trial" in r.output
    r = _run(["eval-compare", str(tmp_path / "a"), str(tmp_path / "nowhere")])
    assert r.exit_code == 2 and "no trials.jsonl" in r.output
    _write(tmp_path / "c", [_trial("lift_box", s, True) for s in range(1, 4)])
    r = _run(["eval-compare", str(tmp_path / "a"), str(tmp_path / "c"), str(tmp_path / "b")])
    assert r.exit_code == 2 and "share no trial" in r.output
    _write(tmp_path / "d", [_trial("lift_box", s, True) for s in (1, 1, 2)])
    r = _run(["eval-compare", str(tmp_path / "a"), str(tmp_path / "c"), str(tmp_path / "d")])
    assert r.exit_code == 2 and "holds a trial twice" in r.output
