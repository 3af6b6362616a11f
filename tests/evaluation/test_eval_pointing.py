"""Pointing evaluation: answers parsed and scored against a per-task constant point; the CLI end to end."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from services.evaluation.pointing import HIT_RADIUS, summarize
from shared.points import parse_point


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


def test_grounding_probe_changes_token_merging_and_keeps_the_tower(fixed_checkpoint, tmp_path) -> None:
    """benchmarks/grounding_probe.py --merge 1: every tensor but the mergers comes from the checkpoint, the
    result is a checkpoint with 4x the image tokens that eval-pointing reads like any other."""
    import importlib.util

    import torch

    from services.evaluation.pointing import Pointer
    from services.policy.model.checkpoint import load_checkpoint
    from services.simulator.grounding import write_grounding

    spec = importlib.util.spec_from_file_location("grounding_probe", "benchmarks/grounding_probe.py")
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    write_grounding(tmp_path / "g", ["press_button"], scenes=1, seed0=400_000, image_size=(64, 64))
    out = tmp_path / "m1"
    assert probe.main(["--checkpoint", str(fixed_checkpoint), "--data", str(tmp_path / "g"), "--out", str(out),
                       "--merge", "1", "--max-steps", "2", "--batch", "2"]) == 0
    src, new = load_checkpoint(fixed_checkpoint), load_checkpoint(out)
    assert new.config.backbone.spatial_merge_size == 1 and src.config.backbone.spatial_merge_size == 2
    fresh = json.loads((out / "metadata.json").read_text())["new_tensors"]
    assert fresh and all("merger" in k for k in fresh), fresh
    a, b = src.model.state_dict(), new.model.state_dict()
    assert all(a[k].shape == b[k].shape for k in b if k not in fresh)
    # the tower's position table is the copy (2 warm-up steps from it); the new merger reads one patch, not 2x2
    assert torch.allclose(a["backbone.qwen.visual.pos_embed.weight"], b["backbone.qwen.visual.pos_embed.weight"], atol=1e-2)
    assert b["backbone.qwen.visual.merger.linear_fc1.weight"].shape[1] * 4 == a["backbone.qwen.visual.merger.linear_fc1.weight"].shape[1]
    rec = json.loads((tmp_path / "g" / "data.jsonl").read_text().splitlines()[0])
    item = Pointer(out).encoder.encode(str(tmp_path / "g"), rec)
    n_img = int((item["input_ids"] == new.config.backbone.image_token_id).sum())
    item2 = Pointer(fixed_checkpoint).encoder.encode(str(tmp_path / "g"), rec)
    assert n_img == 4 * int((item2["input_ids"] == src.config.backbone.image_token_id).sum())
    assert isinstance(Pointer(out).answer(tmp_path / "g", rec["images"][0], rec["texts"][0]["user"]), str)


def test_probe_with_a_pointer_head_is_scored_by_eval_pointing_head(fixed_checkpoint, tmp_path) -> None:
    """benchmarks/grounding_probe.py --point-dim: the head is new, everything else copied; eval-pointing
    --head scores its token choice (a point at a token centre) and counts picks of the true token; a
    checkpoint without a head is refused with a clear error."""
    import importlib.util

    from services.cli import _mount_subapps, app
    from services.policy.model.checkpoint import load_checkpoint
    from services.simulator.grounding import write_grounding

    spec = importlib.util.spec_from_file_location("grounding_probe", "benchmarks/grounding_probe.py")
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    write_grounding(tmp_path / "g", ["press_button"], scenes=2, seed0=400_000)
    out = tmp_path / "head"
    assert probe.main(["--checkpoint", str(fixed_checkpoint), "--data", str(tmp_path / "g"), "--out", str(out),
                       "--point-dim", "16", "--max-steps", "2", "--batch", "2"]) == 0
    fresh = json.loads((out / "metadata.json").read_text())["new_tensors"]
    assert fresh and all(k.startswith("backbone.point_head.") for k in fresh), fresh
    assert load_checkpoint(out).model.backbone.point_head is not None
    _mount_subapps()
    r = CliRunner().invoke(app, ["eval-pointing", "--checkpoint", str(out), "--data", str(tmp_path / "g"),
                                 "--head", "--out", str(tmp_path / "p.json")])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "p.json").read_text())
    n = len((tmp_path / "g" / "data.jsonl").read_text().splitlines())
    assert res["all"]["n"] == n and res["all"]["parsed"] == n  # a head always answers
    assert 0 <= res["all"]["same_token"] <= n and 0 <= res["all"]["baseline_same_token"] <= n
    assert len(res["results"]) == n
    for row in res["results"]:
        assert parse_point(row["answer"]) is not None and tuple(row["point"]) == parse_point(row["answer"])
    r = CliRunner().invoke(app, ["eval-pointing", "--checkpoint", str(fixed_checkpoint), "--data",
                                 str(tmp_path / "g"), "--head"])
    assert r.exit_code == 2 and "no pointer head" in r.output
