"""Pointing evaluation: answers parsed and scored against a per-task constant point; the CLI end to end."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from services.evaluation.pointing import HIT_RADIUS, summarize
from services.simulator.grounding import parse_point


def test_parse_point() -> None:
    assert parse_point("(12, 980)") == (12, 980)
    assert parse_point("it is at ( 5 ,7 ) there") == (5, 7)
    assert parse_point("laptop laptop") is None


def test_summary_counts_hits_and_the_constant_point_baseline() -> None:
    rs = [{"task": "a", "truth": (100, 100), "point": (100, 100)},
          {"task": "a", "truth": (300, 100), "point": (300, 100 + HIT_RADIUS + 1)},
          {"task": "b", "truth": (500, 500), "point": None}]
    s = summarize(rs)
    assert s["all"]["n"] == 3 and s["all"]["parsed"] == 2 and s["all"]["hits"] == 1
    assert s["per_task"]["a"]["baseline_mean_error"] == 100.0  # both 100 from their mean (200, 100)
    assert s["per_task"]["b"]["baseline_hits"] == 1 and s["per_task"]["b"]["mean_error"] is None


def test_eval_pointing_cli_on_a_grounding_export(fixed_checkpoint, tmp_path) -> None:
    from services.cli import _mount_subapps, app
    from services.simulator.grounding import write_grounding

    data = write_grounding(tmp_path / "g", ["press_button"], scenes=2, seed0=400_000) and tmp_path / "g"
    _mount_subapps()
    r = CliRunner().invoke(app, ["eval-pointing", "--checkpoint", str(fixed_checkpoint), "--data", str(data),
                                 "--out", str(tmp_path / "p.json")])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "p.json").read_text())
    n = len((data / "data.jsonl").read_text().splitlines())
    assert res["all"]["n"] == n and "| press_button |" in r.output
    r = CliRunner().invoke(app, ["eval-pointing", "--checkpoint", str(fixed_checkpoint), "--data", str(tmp_path)])
    assert r.exit_code == 2 and "error" in r.output
