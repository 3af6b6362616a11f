"""`egosteer eval --workers N`: the same trials as one process, and a worker that dies costs one trial."""

import json
import os
import signal
import threading
import time

import pytest

from services.evaluation.evaluate import EvalConfig, EvalError
from services.evaluation.parallel import _Pool, evaluate

pytestmark = pytest.mark.slow


def _key(t):
    return (t.task, t.seed, t.success, round(t.progress, 6), t.reason, t.instruction,
            round(t.extra["closest_approach_m"], 6), t.extra["execution"], t.extra["executor"])


def test_workers_give_the_same_trials_as_one_process(fixed_checkpoint):
    cfg = EvalConfig(tasks=["press_button", "open_drawer"], trials=2, max_time_s=1.0, image_size=(64, 48))
    one, s1 = evaluate(fixed_checkpoint, cfg, workers=1)
    seen = []
    two, s2 = evaluate(fixed_checkpoint, cfg, workers=2, progress=lambda t: seen.append((t.task, t.seed)))
    assert [_key(t) for t in two] == [_key(t) for t in one]
    assert [(t.task, t.seed) for t in two] == [("press_button", 10000), ("press_button", 10001),
                                              ("open_drawer", 10000), ("open_drawer", 10001)]  # canonical order
    assert sorted(seen) == sorted((t.task, t.seed) for t in one)  # progress saw every trial, as it finished
    assert json.dumps(s2["tasks"], sort_keys=True) == json.dumps(s1["tasks"], sort_keys=True)


def test_a_worker_that_dies_costs_only_its_trial(fixed_checkpoint):
    """SIGKILL a worker mid-trial (what a segfault in the renderer does): that trial is an error with the
    exit code, a fresh worker runs the rest, and the evaluation finishes."""
    cfg = EvalConfig(tasks=["press_button"], trials=4, max_time_s=2.0, image_size=(64, 48))
    items = [("press_button", 10000 + i) for i in range(4)]
    pool = _Pool(fixed_checkpoint, cfg, 2)
    killed = {}

    def killer():
        deadline = time.monotonic() + 120
        while not killed and time.monotonic() < deadline:
            for w in list(pool.workers):
                if w.item is not None and time.monotonic() - w.started > 0.5:
                    killed["item"] = w.item
                    os.kill(w.proc.pid, signal.SIGKILL)
                    break
            time.sleep(0.05)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    try:
        done = pool.run(items, None)
    finally:
        pool.close()
    th.join(timeout=5)
    assert killed, "no worker was running a trial"
    assert sorted((t.task, t.seed) for t in done) == items
    errors = [t for t in done if t.reason == "error"]
    assert [(t.task, t.seed) for t in errors] == [killed["item"]]
    assert "worker died" in errors[0].error and "-9" in errors[0].error
    assert all(t.reason in ("timeout", "success", "failure") for t in done if t not in errors)


def test_a_worker_that_cannot_start_refuses_the_evaluation(fixed_checkpoint):
    """What the worker's evaluator refuses (here a schedule that cannot hold the prefix) comes back as the
    same refusal, not as N failed trials."""
    with pytest.raises(EvalError, match="execution schedule"):
        evaluate(fixed_checkpoint, EvalConfig(tasks=["press_button"], trials=2, keep_steps=4), workers=2)
    with pytest.raises(EvalError, match="valid tasks"):
        evaluate(fixed_checkpoint, EvalConfig(tasks=["no_such_task"], trials=2), workers=2)


def test_eval_command_with_workers(fixed_checkpoint, tmp_path):
    """`egosteer eval --workers 2`: every trial logged as it finishes, the run records its workers, and an
    evaluation of the same trials in one process compares as the same experiment with no differences."""
    from typer.testing import CliRunner

    from services.cli import _mount_subapps, app

    _mount_subapps()
    common = ["eval", "--checkpoint", str(fixed_checkpoint), "--tasks", "press_button", "--trials", "2",
              "--max-time-s", "1", "--width", "64", "--height", "48"]
    runner = CliRunner()
    for w in (1, 2):
        r = runner.invoke(app, [*common, "--workers", str(w), "--out", str(tmp_path / f"w{w}")])
        assert r.exit_code == 0, r.output
    assert "[1/2] press_button seed" in r.output and "[2/2] press_button seed" in r.output
    assert json.loads((tmp_path / "w2" / "run.json").read_text())["workers"] == 2
    assert len((tmp_path / "w2" / "trials.jsonl").read_text().splitlines()) == 2
    r = runner.invoke(app, ["eval-compare", str(tmp_path / "w1"), str(tmp_path / "w2")])
    assert r.exit_code == 0, r.output
    assert "warning" not in r.output and "the runs differ" not in r.output
    cmp = json.loads(next((tmp_path / "w2").glob("results.json")).read_text())["summary"]["overall"]
    one = json.loads((tmp_path / "w1" / "results.json").read_text())["summary"]["overall"]
    assert cmp == one
    r = runner.invoke(app, [*common, "--live", "--workers", "2"])
    assert r.exit_code == 2 and "in-process option" in r.output
