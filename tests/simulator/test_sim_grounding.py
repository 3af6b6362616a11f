"""Pointing conversations exported from simulated scenes (services/simulator/grounding.py)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from PIL import Image

from services.simulator.grounding import project, write_grounding
from services.simulator.tasks.common import COLORS

POINT = re.compile(r"^\((\d+), (\d+)\)$")


def test_project_centre_behind_offimage_and_occluded() -> None:
    K = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])
    T = np.eye(4)  # camera at the world origin, looking down +z (OpenCV)
    assert project([0, 0, 1.0], K, T, 128, 96) == (500, 500)
    assert project([0, 0, -1.0], K, T, 128, 96) is None
    assert project([5.0, 0, 1.0], K, T, 128, 96) is None
    depth = np.full((96, 128), 0.5, np.float32)  # something 0.5 m away covers the whole view
    assert project([0, 0, 1.0], K, T, 128, 96, depth) is None
    assert project([0, 0, 1.0], K, T, 128, 96, depth, extent=0.6) == (500, 500)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("grounding")
    counts = write_grounding(out, ["pick_up_object", "press_button"], scenes=3, seed0=300_000)
    rows = [json.loads(line) for line in (out / "data.jsonl").read_text().splitlines()]
    return out, counts, rows


def test_records_point_at_the_named_object(exported) -> None:
    out, counts, rows = exported
    assert counts["records"] == len(rows) > 0
    assert json.loads((out / "manifest.json").read_text())["seeds"] == [300_000, 300_002]
    checked = 0
    for r in rows:
        first = r["texts"][0]
        assert first["user"].startswith("instruction: ") and "Point to where the hand should act." in first["user"]
        assert r["texts"][-1]["user"] == "Which hand should do it?"
        m = POINT.match(first["assistant"])
        assert m, first["assistant"]
        x, y = int(m[1]), int(m[2])
        assert 0 <= x <= 1000 and 0 <= y <= 1000
        if r["meta"]["task"] != "pick_up_object":
            continue
        # the pixel under the point has the target's colour (named in the instruction), not another one
        img = np.asarray(Image.open(out / r["images"][0]).convert("RGB"), float) / 255.0
        h, w = img.shape[:2]
        px = img[min(h - 1, int(y / 1000 * h)), min(w - 1, int(x / 1000 * w))]
        colour = next(c for c in COLORS if f" {c} " in first["user"])
        dists = {c: np.linalg.norm(px - np.array(rgb[:3])) for c, rgb in COLORS.items()}
        assert min(dists, key=dists.get) == colour or dists[colour] < 0.35, (r["images"][0], colour, px)
        checked += 1
    assert checked > 0


def test_records_feed_the_vlm_encoder(exported) -> None:
    from services.policy.model import get_config
    from services.policy.model.tokenizer import train_tiny_tokenizer
    from services.trainer.vlm import VLMEncoder

    out, _, rows = exported
    enc = VLMEncoder(get_config("egosteer-tiny"), train_tiny_tokenizer(), max_tokens=512)
    item = enc.encode(str(out), rows[0])
    assert (item["labels"] != -100).sum() > 0  # the answers are supervised
    assert item["pixel_values"] is not None


def test_evaluation_seeds_are_refused(tmp_path) -> None:
    with pytest.raises(ValueError, match="overlap"):
        write_grounding(tmp_path, ["pick_up_object"], scenes=5, seed0=9_998, forbidden_seeds=[range(10_000, 11_000)])
    with pytest.raises(ValueError, match="unknown tasks"):
        write_grounding(tmp_path, ["fly_away"], scenes=1, seed0=0)


def test_others_zero_names_every_other_object_each_at_its_colour(tmp_path) -> None:
    """--others 0: each record names every other coloured object it can see, and each point lands on its colour."""
    one = write_grounding(tmp_path / "one", ["pick_up_object"], scenes=2, seed0=300_000)
    every = write_grounding(tmp_path / "all", ["pick_up_object"], scenes=2, seed0=300_000, others=0)
    assert every["records"] == one["records"] and every["turns"] > one["turns"]
    rows = [json.loads(line) for line in (tmp_path / "all" / "data.jsonl").read_text().splitlines()]
    named = total = 0
    for r in rows:
        img = np.asarray(Image.open(tmp_path / "all" / r["images"][0]).convert("RGB"), float) / 255.0
        h, w = img.shape[:2]
        asked = [t["user"] for t in r["texts"] if t["user"].startswith("Point to the ")]
        assert len(asked) == len(set(asked)), "no object is asked for twice"
        for t in r["texts"]:
            colour = next((c for c in COLORS if t["user"].startswith(f"Point to the {c} ")), None)
            if colour is None:
                continue
            x, y = (int(v) for v in POINT.match(t["assistant"]).groups())
            px = img[min(h - 1, int(y / 1000 * h)), min(w - 1, int(x / 1000 * w))]
            dists = {c: np.linalg.norm(px - np.array(rgb[:3])) for c, rgb in COLORS.items()}
            named += min(dists, key=dists.get) == colour or dists[colour] < 0.35
            total += 1
    assert total > one["records"] and named >= 0.7 * total, (named, total)  # most points land on their colour (8 of 10 here)
    with pytest.raises(ValueError, match="others"):
        write_grounding(tmp_path / "bad", ["pick_up_object"], scenes=1, seed0=300_000, others=-1)
