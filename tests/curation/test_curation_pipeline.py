"""Bad input, the staging/finalize path, the CLI and the back-end slots."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import webdataset as wds

from services.curation import episode_format as ef
from services.curation.decode import VideoError, VideoReader, decode_all
from services.curation.fakes import FakeDetector, write_clip
from services.curation.pipeline import Components, PipelineConfig, curate_clip, finalize, run_local, write_unit


@pytest.fixture()
def clip(tmp_path):
    return write_clip(tmp_path / "clip.mp4", 40)


def comps() -> Components:
    return Components(detector=FakeDetector())


def test_unreadable_zero_length_and_truncated_videos(tmp_path, clip):
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video at all" * 100)
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    for p, words in ((junk, "unreadable"), (empty, "unreadable"), (tmp_path / "missing.mp4", "no such file")):
        res = curate_clip(str(p), PipelineConfig(), comps())
        assert res.episodes == [] and res.report.clips[0]["verdict"] == "rejected"
        assert res.report.drops[0]["stage"] == "decode" and words in res.report.drops[0]["reason"]
    # truncated: cut the file in half; decoding stops early, what decodes is still processed
    data = clip.read_bytes()
    trunc = tmp_path / "trunc.mp4"
    trunc.write_bytes(data[: len(data) // 2])
    res = curate_clip(str(trunc), PipelineConfig(), comps())
    assert res.report.clips[0]["verdict"] in ("kept", "rejected")
    assert res.report.drops == [] or res.report.drops[0]["stage"] in ("decode", "prefilter")


def test_decode_thread_and_work_resolution(clip):
    r = VideoReader(str(clip), work_long_side=320)
    frames = [f for f in r]
    assert len(frames) == 40 and frames[0].bgr.shape == (240, 320, 3) and r.decoded == 40
    assert frames[1].t_ns == pytest.approx(1e9 / 30, abs=1)
    assert len(decode_all(str(clip), 320, max_frames=5)) == 5


def test_constructed_clip_end_to_end_to_shards(tmp_path, clip):
    out = tmp_path / "out"
    rep = run_local([str(clip)], str(out), PipelineConfig(dataset="fake", instructions=["Hold the hands still."]), comps())
    assert rep["episodes"] == 1
    st = rep["stages"]
    assert st["prefilter"]["kept"] == 1 and st["write"]["kept"] == 1
    assert st["decode"]["frames_in"] == 40 and rep["fps_end_to_end"] > 0
    shards = sorted(p for p in os.listdir(out) if p.endswith(".tar"))
    assert shards == ["fake-000000.tar"]
    eps = [ef.from_webdataset(s, decode_rgb=True) for s in wds.WebDataset(str(out / shards[0]), shardshuffle=False)]
    ep = eps[0]
    assert ep.instruction_source == "job" and ep.instructions == ["Hold the hands still."]
    assert ep.rgb.shape[0] == len(ep) == 40 and ep.provenance["input_sha256"]
    # the fake hands are 45 cm in front of a static camera: reconstruction is metric
    np.testing.assert_allclose(ep.state[:, 2], 0.45, atol=0.01)
    report = json.loads((out / "report.json").read_text())
    assert report["episodes"] == 1 and report["clips"][0]["verdict"] == "kept"


def test_a_retried_unit_does_not_duplicate_episodes(tmp_path, clip):
    staging, out = tmp_path / "stage", tmp_path / "out"
    res = curate_clip(str(clip), PipelineConfig(dataset="fake"), comps())
    write_unit(res, str(staging), "unit-a")
    write_unit(res, str(staging), "unit-a")  # the same unit again: same name, replaced
    write_unit(res, str(staging), "unit-a-retry")  # or under another id: same keys, deduplicated
    (staging / "unit-b.tar.tmp").write_bytes(b"partial write of a killed worker")
    rep = finalize(str(staging), str(out), PipelineConfig(dataset="fake"))
    assert rep["episodes"] == 1
    assert sum(1 for _ in wds.WebDataset(str(out / rep["shards"][0]), shardshuffle=False)) == 1


def test_third_person_style_input_is_rejected_with_reasons(tmp_path, clip):
    """Only one hand visible in most frames: the hand gate cuts everything."""
    det = FakeDetector(drop_frames={t: ("left",) for t in range(40) if t % 4})
    res = curate_clip(str(clip), PipelineConfig(), Components(detector=det))
    assert res.episodes == [] and "fewer than two valid hands" in res.report.drops[0]["reason"]


def test_short_gaps_do_not_cut_and_are_interpolated(tmp_path, clip):
    det = FakeDetector(drop_frames={10: ("left",), 11: ("left",), 25: ("right",)})
    res = curate_clip(str(clip), PipelineConfig(), Components(detector=det))
    assert len(res.episodes) == 1 and len(res.episodes[0]) == 40
    hv = res.episodes[0].hand_valid
    assert not hv[10, 0] and not hv[11, 0] and not hv[25, 1] and hv.sum() == 80 - 3


def test_cli_run(tmp_path, clip, monkeypatch):
    from typer.testing import CliRunner

    from services.curation import cli
    import services.curation.pipeline as P

    monkeypatch.setattr(P, "Components", lambda: comps())
    out = tmp_path / "cli-out"
    r = CliRunner().invoke(cli.app, ["run", str(clip.parent), "--out", str(out), "--dataset", "clitest",
                                     "--instruction", "Hold still."])
    assert r.exit_code == 0, r.output
    assert '"episodes": 1' in r.output and (out / "report.json").is_file()


def test_backend_slots_fail_clearly_without_weights(tmp_path):
    from services.curation.hands import make_detector
    from services.curation.motion import Any4DDepth, DPVOTracker, HaWoRHands

    with pytest.raises(FileNotFoundError, match="detector.pt"):
        make_detector("yolo", weights=str(tmp_path / "detector.pt"))
    with pytest.raises(ValueError, match="weights"):
        make_detector("yolo")
    for cls, kw in ((DPVOTracker, {"checkpoint": str(tmp_path / "dpvo.pth")}),
                    (Any4DDepth, {"checkpoint": str(tmp_path / "any4d")}),
                    (HaWoRHands, {"checkpoint": str(tmp_path / "hawor.ckpt"), "mano_dir": str(tmp_path)})):
        with pytest.raises(FileNotFoundError):
            cls(**kw)
    w = tmp_path / "detector.pt"
    w.write_bytes(b"x")
    try:
        import ultralytics  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="ultralytics"):
            make_detector("yolo", weights=str(w))
