"""``egosteer train``: fast startup, recipes from the command line, inspection, refusals."""

from __future__ import annotations

import json
import subprocess
import sys

from typer.testing import CliRunner

from services.trainer.cli import app
from trainer_helpers import REPO, corrupt_copy, subprocess_env, write_task_shard

runner = CliRunner()


def test_cli_import_is_light():
    code = "import sys, services.trainer.cli; print(any(m in sys.modules for m in ('torch', 'transformers', 'zenoh')))"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=subprocess_env(), capture_output=True, text=True)
    assert out.stdout.strip() == "False", out.stderr


def test_inspect_reports_mixture_and_skips(shard_sets, tmp_path):
    bad = corrupt_copy(shard_sets["a"][0], str(tmp_path / "bad.tar"))
    r = runner.invoke(app, ["inspect", "--shards", f"a={shard_sets['a'][0]}", "--shards", f"a={bad}",
                            "--shards", f"b={shard_sets['b'][0]}", "--weight", "b=4"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    rows = {d["dataset"]: d for d in out["datasets"]}
    assert rows["b"]["weight"] == 4.0 and rows["a"]["shards"] == 1
    assert abs(sum(d["probability"] for d in rows.values()) - 1) < 1e-3
    assert out["skipped"]["corrupt_shard"] == 1


def test_inspect_shows_a_pointer_only_dataset_and_refuses_an_unknown_name(shard_sets):
    args = ["inspect", "--shards", f"a={shard_sets['a'][0]}", "--shards", f"open={shard_sets['b'][0]}"]
    r = runner.invoke(app, [*args, "--pointer-only", "open"])
    assert r.exit_code == 0, r.output
    rows = {d["dataset"]: d for d in json.loads(r.stdout)["datasets"]}
    assert rows["open"]["action_loss"] is False and rows["a"]["action_loss"] is True
    r = runner.invoke(app, [*args, "--pointer-only", "opne"])
    assert r.exit_code != 0 and "names no dataset" in r.output


def test_inspect_keeps_only_the_named_tasks_of_a_dataset(tmp_path):
    """``--tasks dagger=b``: a round's segments of one task join the demos of all; typos are refused."""
    demo = write_task_shard(tmp_path / "demo.tar", [("a", 40), ("b", 40)], 1)
    dag = write_task_shard(tmp_path / "dag.tar", [("a", 30), ("b", 31), ("c", 32)], 2)
    args = ["inspect", "--shards", f"robot={demo}", "--shards", f"dagger={dag}"]
    r = runner.invoke(app, [*args, "--tasks", "dagger=b, c"])
    assert r.exit_code == 0, r.output
    rows = {d["dataset"]: d for d in json.loads(r.stdout)["datasets"]}
    assert rows["dagger"]["tasks"] == ["b", "c"] and rows["dagger"]["frames"] == 31 + 32
    assert rows["robot"]["tasks"] == ["a", "b"] and rows["robot"]["episodes"] == 2
    r = runner.invoke(app, [*args, "--tasks", "daggr=b"])
    assert r.exit_code != 0 and "names no dataset" in r.output
    r = runner.invoke(app, [*args, "--tasks", "dagger="])
    assert r.exit_code != 0 and "names no task" in r.output


def test_flops_command_predicts_throughput():
    r = runner.invoke(app, ["flops", "--config", "egosteer-2b", "--gpus", "8"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["flops"]["model"] > 1e12 and 10 < out["predicted_samples_per_s"] < 1000


def test_recipe_command_refuses_missing_shards(tmp_path):
    r = runner.invoke(app, ["posttrain", "--shards", str(tmp_path / "none-*.tar"), "--run-dir", str(tmp_path / "r")])
    assert r.exit_code == 2 and "matches no file" in r.output


def test_posttrain_from_the_command_line(shard_sets, tmp_path):
    r = runner.invoke(app, ["posttrain", "--shards", shard_sets["b"][0], "--run-dir", str(tmp_path / "r"),
                            "--steps", "1", "--batch-size", "2",
                            "--set", "data.num_workers=0", "--set", "data.streams=1", "--set", "data.buffer_size=4",
                            "--set", "data.window=2", "--set", "parallel.precision=fp32", "--set", "log.peak_flops=1e11",
                            "--set", "log.progress=false", "--set", "data.norm_stats_samples=64"])
    assert r.exit_code == 0, r.output
    assert "done: step 1" in r.output
    assert (tmp_path / "r" / "checkpoints" / "step_000001" / "policy" / "model.safetensors").is_file()
