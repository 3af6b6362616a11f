"""`egosteer loop`: collect -> post-train -> evaluate -> DAgger round -> refine -> evaluate, as one
command, at a size that runs in about a minute (the numbers mean nothing; the chain and its report do)."""

import json

import pytest
from typer.testing import CliRunner

from services.cli import _mount_subapps, app

# one minute here; CI machines have run 1.6-2.5x slower
pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


def test_loop_runs_every_stage_and_reports_the_paired_split(tmp_path):
    _mount_subapps()
    r = CliRunner().invoke(app, ["loop", "--tasks", "press_button", "--demos", "2", "--trials", "2",
                                 "--dagger-attempts", "1", "--posttrain-steps", "3", "--dagger-steps", "2",
                                 "--batch-size", "2", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    for stage in ("1/6", "2/6", "3/6", "4/6", "5/6", "6/6"):
        assert f"[loop] {stage}" in r.output
    res = json.loads((tmp_path / "loop.json").read_text())
    before = json.loads((tmp_path / "eval_posttrain" / "results.json").read_text())["trials"]
    after = json.loads((tmp_path / "eval_dagger" / "results.json").read_text())["trials"]
    assert [t["seed"] for t in before] == [t["seed"] for t in after], "both evaluations run the same seeds"
    only_before = sum(a["success"] and not b["success"] for a, b in zip(before, after))
    only_after = sum(b["success"] and not a["success"] for a, b in zip(before, after))
    assert res["paired"]["only_before"] == only_before and res["paired"]["only_after"] == only_after
    assert res["gain_points"] == pytest.approx(100 * (res["success_after"] - res["success_before"]))
    assert res["dagger"]["attempts"] == 1 and set(res["timings"]) >= {"collect_s", "posttrain_s", "dagger_train_s"}
    assert f"{only_before} : {only_after}" in r.output
