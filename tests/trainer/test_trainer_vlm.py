"""VLM co-training data: both record shapes, answer-only supervision, images as Qwen patches, skips."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from services.trainer.episodes import WarnOnce
from services.trainer.vlm import VLMEncoder, VLMRecordError, VLMSpec, collate_vlm, fit_image_size, parse_record


@pytest.fixture(scope="module")
def encoder(tiny_cfg):
    from services.policy.model.tokenizer import train_tiny_tokenizer

    return VLMEncoder(tiny_cfg, train_tiny_tokenizer(), max_tokens=256)


def test_both_record_shapes_parse():
    img, turns = parse_record({"images": ["a.png"], "texts": [{"user": "q?", "assistant": "a."}]})
    assert img == "a.png" and turns == [("q?", "a.")]
    img, turns = parse_record({"image": "b.png", "conversations": [
        {"from": "human", "value": "<image>\nq?"}, {"from": "gpt", "value": "a."}]})
    assert img == "b.png" and turns == [("<image>\nq?", "a.")]
    with pytest.raises(VLMRecordError, match="single-image"):
        parse_record({"images": ["a.png", "b.png"], "texts": [{"user": "q", "assistant": "a"}]})
    with pytest.raises(VLMRecordError):
        parse_record({"text": "no conversation"})


def test_only_answers_are_supervised_and_image_tokens_match_patches(encoder, vlm_dir, tiny_cfg):
    b = tiny_cfg.backbone
    recs = [json.loads(x) for x in (vlm_dir / "data.jsonl").read_text().splitlines()]
    item = encoder.encode(str(vlm_dir), recs[0])
    ids, labels = item["input_ids"], item["labels"]
    n_img = int((ids == b.image_token_id).sum())
    assert item["pixel_values"].shape[0] == 4 * n_img and tuple(item["grid"]) == (1, 8, 8)
    assert (labels[ids == b.image_token_id] == -100).all()
    sup = encoder.tok.decode([int(t) for t in ids[labels != -100]])
    answers = [t["assistant"] for t in recs[0]["texts"]]
    for a in answers:
        assert a in sup
    assert "What colour" not in sup  # the question is context, not a target
    text_only = encoder.encode(str(vlm_dir), recs[-1])
    assert text_only["pixel_values"] is None


def test_vlm_loss_runs_on_a_collated_batch(encoder, vlm_dir, tiny_cfg):
    from services.policy.model import build_model

    recs = [json.loads(x) for x in (vlm_dir / "data.jsonl").read_text().splitlines()]
    batch = collate_vlm([encoder.encode(str(vlm_dir), r) for r in (recs[0], recs[1], recs[-1])],
                        tiny_cfg.backbone.pad_token_id)
    assert batch["image_grid_thw"].shape == (2, 3)
    model = build_model(tiny_cfg, seed=0).train()
    loss = model.vlm_loss(batch)
    assert torch.isfinite(loss) and 3 < float(loss.detach()) < 10  # ~ log(vocab) for an untrained model
    loss.backward()
    assert model.backbone.qwen.visual.patch_embed.proj.weight.grad.abs().sum() > 0


def test_bad_records_are_skipped_and_counted(encoder, tmp_path, tiny_cfg):
    from services.trainer.vlm import write_example

    d = write_example(tmp_path / "v", n=4)
    with open(d / "data.jsonl", "a") as f:
        f.write(json.dumps({"images": ["missing.png"], "texts": [{"user": "q", "assistant": "a"}]}) + "\n")
        f.write("{not json\n")
        f.write(json.dumps({"texts": [{"user": "x " * 400, "assistant": "y"}]}) + "\n")
    spec = VLMSpec.from_dir(d, 3, encoder)
    warn = WarnOnce()
    src = spec.source(0, 0, warn)
    for _ in range(6):
        b = src.next_batch()
        assert b["input_ids"].shape[0] == 3
    assert warn.counts["vlm_bad_image"] >= 1 and warn.counts["vlm_bad_record"] >= 1 and warn.counts["vlm_too_long"] >= 1
    st = src.state_dict()
    nxt = src.next_batch()
    src2 = spec.source(0, 0, WarnOnce())
    src2.load_state_dict(st)
    assert torch.equal(src2.next_batch()["input_ids"], nxt["input_ids"])


def test_fit_image_size_keeps_aspect_within_budget():
    h, w = fit_image_size(480, 640, 64 * 64, 16)
    assert h % 16 == 0 and w % 16 == 0 and h * w <= 64 * 64 and w > h
    assert fit_image_size(10, 10, 4096, 16) == (16, 16)
    assert np.isclose(fit_image_size(384, 384, 384 * 384, 32), (384, 384)).all()


# ---------------------------------------------------------------------- pointer head
def _one_block_record(d, cell_rc, size=64, cells=4):
    """An image with one bright block inside merged cell (row, col) and a point answer at its centre."""
    import cv2

    d.mkdir(parents=True, exist_ok=True)
    img = np.full((size, size, 3), 120, np.uint8)
    c = size // cells
    r0, c0 = cell_rc[0] * c + 5, cell_rc[1] * c + 5
    img[r0:r0 + 6, c0:c0 + 6] = 255
    cv2.imwrite(str(d / "b.png"), img)
    x, y = round((c0 + 3) / size * 1000), round((r0 + 3) / size * 1000)
    return {"images": ["b.png"], "texts": [{"user": "What is this?", "assistant": "A block."},
                                           {"user": "Point to the block.", "assistant": f"({x}, {y})"}]}


def test_point_answers_target_the_image_token_that_holds_the_point(encoder, tmp_path, tiny_cfg):
    rec = _one_block_record(tmp_path, (2, 1))  # 64x64, patch 8, 2x2 merge: a 4x4 token grid
    item = encoder.encode(str(tmp_path), rec)
    assert item["points"].shape == (1, 2)
    q, tgt = (int(v) for v in item["points"][0])
    assert tgt == 2 * 4 + 1
    labels = item["labels"]
    assert labels[q] == -100 and labels[q + 1] != -100  # the query is the state that starts the answer
    # the target token's four patches are the only ones with the bright block in them
    pix = item["pixel_values"].reshape(16, 4, -1)
    bright = pix.max(axis=(1, 2))
    assert int(np.argmax(bright)) == tgt and (np.sort(bright)[-2] < bright[tgt] - 0.5)
    batch = collate_vlm([item, encoder.encode(str(tmp_path), {"texts": [{"user": "hi", "assistant": "(5, 5)"}]}), item],
                        tiny_cfg.backbone.pad_token_id)
    # text-only answers that look like points give no target; rows name their sample
    assert batch["point_index"].tolist() == [[0, q, tgt], [2, q, tgt]]


def test_pointer_head_learns_which_token_holds_the_named_point(encoder, tmp_path, tiny_cfg):
    """A few dozen steps on blocks in random cells: the pointer loss falls far below chance (log 16)."""
    from services.policy.model import EgoSteerConfig, build_model

    d = tiny_cfg.to_dict()
    d["backbone"]["point_head_dim"] = 32
    cfg = EgoSteerConfig.from_dict(d)
    model = build_model(cfg, seed=0).train()
    assert model.backbone.point_head is not None
    rng = np.random.default_rng(0)
    items = []
    for k in range(8):
        rc = (int(rng.integers(4)), int(rng.integers(4)))
        items.append(encoder.encode(str(tmp_path / str(k)), _one_block_record(tmp_path / str(k), rc)))
    batch = collate_vlm(items, cfg.backbone.pad_token_id)
    opt = torch.optim.AdamW(model.backbone.parameters(), lr=3e-3)
    first = None
    for _ in range(60):
        text, point = model.vlm_losses(batch)
        first = float(point.detach()) if first is None else first
        opt.zero_grad()
        point.backward()
        opt.step()
    assert first > 2.0 and float(point.detach()) < 0.5 * first
    # without a head the same batch gives the text loss only
    plain = build_model(tiny_cfg, seed=0)
    assert plain.backbone.point_head is None and plain.vlm_losses(batch)[1] is None
