"""`egosteer eval --live`: trials through a running stack (router, simulator, controller, arbiter,
policy server from compose.yaml), refused when the stack serves another checkpoint."""

import json
import os
import shutil
import subprocess
import sys

import pytest

# the command's own subprocess deadline (300 s) must fire before the hang guard
pytestmark = [pytest.mark.bus, pytest.mark.slow, pytest.mark.timeout(420)]


def _eval(repo_root, *args):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "services.cli", "eval", "--live", *args], cwd=repo_root, env=env,
                          capture_output=True, text=True, timeout=300)


def test_eval_live_runs_trials_through_the_stack_and_checks_the_checkpoint(repo_root, tmp_path):
    from services.demo import clock_env, default_rtf
    from services.launcher import make_stack

    model = repo_root / "models" / "egosteer-tiny-sim"
    if not (model / "config.json").is_file():
        pytest.skip("models/egosteer-tiny-sim is not in this checkout")
    stack = make_stack(only=["simulator", "controller", "arbiter", "policy"], log_dir=tmp_path / "logs",
                       extra_env=clock_env(default_rtf()))
    with stack:
        stack.start(say=lambda *_: None)
        conn = ["--connect", stack.endpoint, "--robot-id", stack.robot_id]

        other = tmp_path / "other"
        shutil.copytree(model, other)
        cfg = json.loads((other / "config.json").read_text())
        cfg["config"]["flow"]["deploy_keep_steps"] = 16  # another checkpoint: its id differs
        (other / "config.json").write_text(json.dumps(cfg))
        p = _eval(repo_root, "--checkpoint", str(other), "--tasks", "lift_box", "--trials", "1", *conn)
        assert p.returncode == 2 and "serves" in p.stdout + p.stderr, p.stdout + p.stderr
        p = _eval(repo_root, "--checkpoint", str(model), "--tasks", "no_such_task", *conn)
        assert p.returncode == 2 and "unknown task" in p.stdout + p.stderr

        out = tmp_path / "out"
        p = _eval(repo_root, "--checkpoint", str(model), "--tasks", "lift_box", "--trials", "1", "--max-time-s", "3",
                  "--out", str(out), *conn)
        assert p.returncode == 0, (p.stdout + p.stderr)[-3000:]
    trials = [json.loads(x) for x in (out / "trials.jsonl").read_text().splitlines()]
    assert len(trials) == 1 and trials[0]["task"] == "lift_box" and trials[0]["seed"] == 10000
    assert trials[0]["extra"]["mode"] == "live" and trials[0]["reason"] in ("success", "timeout", "failure")
    assert trials[0]["extra"]["executor"]["chunks"] >= 3  # the policy server answered over the bus
    assert "(live stack)" in (out / "results.md").read_text()
