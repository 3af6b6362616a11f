"""The labelling client against a local stand-in server speaking the OpenAI chat-completions protocol."""

from __future__ import annotations

import asyncio
import json

import cv2
import numpy as np
import pytest

from services.curation.labelling import (PROMPT, LabelClient, LabelConfig, LabelResponse, fallback_label, parse_reply,
                                         pick_frames)
from services.curation.standin_vlm import INVALID_REPLY, VALID_REPLY, StandInServer


def frames(n: int = 3) -> list[bytes]:
    return [cv2.imencode(".jpg", np.full((48, 64, 3), 40 * i, np.uint8))[1].tobytes() for i in range(n)]


def cfg(url: str, **kw) -> LabelConfig:
    return LabelConfig(base_url=url, model="stand-in", backoff_s=0.01, timeout_s=10, **kw)


def test_prompt_is_the_papers_five_level_prompt():
    assert PROMPT.startswith("# Video Annotation Task: General Egocentric Hand Action Description")
    for s in ('**Mark "status": "Invalid"**', "Level 5 (Dense Sequence):** Step-by-step physical breakdown. Max 100 words.",
              "Return a single JSON object. No markdown code fences. No extra text.", '"level5": "<dense physical step-by-step>"'):
        assert s in PROMPT


def test_strict_parse():
    assert parse_reply(json.dumps(VALID_REPLY)).status == "Valid"
    assert parse_reply(json.dumps(INVALID_REPLY)).levels() == [""] * 5
    bad = [
        "```json\n" + json.dumps(VALID_REPLY) + "\n```",  # fences
        json.dumps({**VALID_REPLY, "extra": 1}),  # unknown key
        json.dumps({**VALID_REPLY, "status": "valid"}),  # wrong case
        json.dumps({"status": "Invalid", "language_instructions": VALID_REPLY["language_instructions"]}),
        json.dumps({"status": "Valid", "language_instructions": {**VALID_REPLY["language_instructions"], "level2": ""}}),
        json.dumps({"status": "Valid", "language_instructions": {**VALID_REPLY["language_instructions"], "level1": " ".join(["w"] * 20)}}),
        '{"status": "Valid"',
    ]
    for b in bad:
        with pytest.raises(ValueError):
            parse_reply(b)


def test_valid_reply_gives_five_levels_and_sends_frames_as_data_urls():
    with StandInServer("valid") as s:
        r = LabelClient(cfg(s.base_url)).label(frames(4))
        assert r.ok and r.valid and r.source == "vlm" and r.attempts == 1
        assert r.instructions[0] == "Place the lid on the cup." and len(r.instructions) == 5
        body = s.state.requests[0]
        content = body["messages"][0]["content"]
        assert content[0] == {"type": "text", "text": PROMPT}
        assert [c["type"] for c in content[1:]] == ["image_url"] * 4
        assert body["model"] == "stand-in"


def test_invalid_verdict():
    with StandInServer("invalid") as s:
        r = LabelClient(cfg(s.base_url)).label(frames())
        assert r.ok and not r.valid and r.instructions == []


@pytest.mark.parametrize("mode", ["malformed", "fenced", "error"])
def test_malformed_or_failing_endpoint_is_retried_then_reported(mode):
    with StandInServer(mode) as s:
        r = LabelClient(cfg(s.base_url, max_retries=2)).label(frames())
        assert not r.ok and r.attempts == 3 and len(s.state.requests) == 3
        assert ("malformed" in r.error) if mode != "error" else ("500" in r.error)


def test_flaky_endpoint_recovers_within_the_retries():
    with StandInServer("flaky", fail_first=2) as s:  # 503, then malformed, then valid
        r = LabelClient(cfg(s.base_url, max_retries=3)).label(frames())
        assert r.ok and r.valid and r.attempts == 3


def test_auth_header_and_unreachable_endpoint():
    with StandInServer("valid") as s:
        LabelClient(cfg(s.base_url, api_key="sekret")).label(frames(1))
    from services.curation.standin_vlm import free_port

    r = LabelClient(cfg(f"http://127.0.0.1:{free_port()}/v1", max_retries=1)).label(frames(1))
    assert not r.ok and "Connect" in r.error


def test_concurrency_limit_is_respected():
    with StandInServer("valid", delay_s=0.1) as s:
        client = LabelClient(cfg(s.base_url, max_concurrency=2))
        res = asyncio.run(client.alabel_many([frames(1) for _ in range(6)]))
        assert all(r.valid for r in res)
        assert s.state.max_in_flight == 2


def test_fallback_without_an_endpoint():
    assert fallback_label(["Open the box."], ["job"]).source == "native"
    assert fallback_label(None, ["Stir the pan."]).instructions == ["Stir the pan."]
    r = fallback_label(None, None)
    assert r.ok and r.valid and r.source == "none"


def test_pick_frames_spans_the_clip():
    assert pick_frames(100, 8)[0] == 0 and pick_frames(100, 8)[-1] == 99
    assert pick_frames(3, 8) == [0, 1, 2]


def test_invalid_verdict_drops_the_clip_in_the_pipeline(tmp_path):
    """End to end on a constructed clip with two 'hands': the VLM's Invalid verdict drops it."""
    from services.curation.pipeline import Components, PipelineConfig, curate_clip

    from services.curation.fakes import FakeDetector, write_clip

    path = write_clip(tmp_path / "clip.mp4", 40)
    with StandInServer("invalid") as s:
        comps = Components(detector=FakeDetector())
        res = curate_clip(str(path), PipelineConfig(label=cfg(s.base_url), max_gap=2), comps, encode_rgb=False)
    assert res.episodes == []
    assert [d["stage"] for d in res.report.drops] == ["label"]
    assert "Invalid" in res.report.drops[0]["reason"]
    with StandInServer("valid") as s:
        res = curate_clip(str(path), PipelineConfig(label=cfg(s.base_url)), Components(detector=FakeDetector()), encode_rgb=False)
    assert len(res.episodes) == 1 and res.episodes[0].instruction_source == "vlm"
    assert res.episodes[0].language["level1"] == "Place the lid on the cup."
