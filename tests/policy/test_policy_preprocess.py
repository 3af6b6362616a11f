"""The shared input pipeline: patches, prompt layout, normalisation, relative actions, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from policy_helpers import NEUTRAL_STATE, raw_sample
from services.policy.model import (
    EgoSteerTransform,
    InputError,
    InstructionTooLong,
    NormStats,
    compute_norm_stats,
    history_indices,
    relative_camera_motion,
)
from services.policy.model.preprocess import patchify_video
from services.policy.model.tokenizer import special_token_ids, special_token_ids_tiny, train_tiny_tokenizer
from shared.geometry import axis_angle_to_matrix, make_transform
from shared.layout import ROTATION_MASK, change_frame, to_relative


def test_patches_match_qwen_image_processor():
    transformers = pytest.importorskip("transformers")
    proc = transformers.Qwen2VLImageProcessorPil(
        patch_size=8, temporal_patch_size=2, merge_size=2, min_pixels=64 * 64, max_pixels=64 * 64,
        image_mean=[0.5] * 3, image_std=[0.5] * 3,
    )
    img = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    ref = proc(images=[img], return_tensors="np")
    x = (img.astype(np.float32) / 255 - 0.5) / 0.5
    mine = patchify_video(np.stack([x, x]).transpose(0, 3, 1, 2), 8, 2, 2)
    assert tuple(ref["image_grid_thw"][0]) == (1, 8, 8)
    np.testing.assert_allclose(mine, ref["pixel_values"], atol=1e-6)


def test_prompt_layout(transform, tiny_cfg, rng):
    out = transform(raw_sample(tiny_cfg, rng))
    ids, types = out["input_ids"], out["mm_token_type_ids"]
    b, i = tiny_cfg.backbone, tiny_cfg.inputs
    groups = i.history_frames // b.temporal_patch_size
    per_group = (i.image_height // b.patch_size) * (i.image_width // b.patch_size) // 4
    assert (ids == b.video_token_id).sum() == 2 * groups * per_group
    assert ((ids == b.video_token_id) == (types == 2)).all()
    assert (ids == b.proprio_token_id).sum() == i.history_frames
    assert (ids == b.vision_start_token_id).sum() == 2 * groups
    text = transform.tokenizer.decode(ids.tolist(), skip_special_tokens=True)
    assert "<0.5 seconds>" in text and "<2.5 seconds>" in text  # 4 frames at 1 FPS, pairs averaged
    # intrinsics are rescaled to the 64x64 model input: fx 100 * 64/128 = 50, fy 100 * 64/96
    assert "head camera fx 50.0 fy 66.7 cx 32.0 cy 32.0" in text
    assert "pick up the cup" in text
    assert out["pixel_values"].shape == (2, transform.patches_per_camera, transform.patch_dim)

    one = transform(raw_sample(tiny_cfg, rng, cameras=("head",)))
    assert one["camera_present"].tolist() == [True, False]
    assert (one["pixel_values"][1] == 0).all()
    assert (one["input_ids"] == b.video_token_id).sum() == groups * per_group


def test_norm_stats_and_relative_actions_round_trip(tiny_cfg):
    rng = np.random.default_rng(3)
    raws = [raw_sample(tiny_cfg, rng) for _ in range(4)]
    T = make_transform(axis_angle_to_matrix([0.2, 1, 0.1], 0.7), [0.1, -0.2, 0.3])
    for r in raws:
        r["T_cam_ref"] = T
    rel = [to_relative(change_frame(r["state_history"][-1], T), change_frame(r["actions"], T)) for r in raws]
    stats = compute_norm_stats([change_frame(r["state_history"], T) for r in raws], rel)
    tf = EgoSteerTransform(tiny_cfg, train_tiny_tokenizer(), stats)
    out = tf(raws[0])
    a = out["actions"].astype(np.float64)
    # rotations untouched, everything else in about [-1, 1] (1st/99th percentiles)
    np.testing.assert_allclose(a[:, ROTATION_MASK], rel[0][:, ROTATION_MASK], atol=1e-6)
    all_norm = np.concatenate([stats.normalize_action(x) for x in rel])
    assert np.mean(np.abs(all_norm[:, ~ROTATION_MASK]) <= 1 + 1e-9) > 0.95
    assert np.isclose(np.percentile(all_norm[:, ~ROTATION_MASK], 1, axis=0), -1, atol=1e-6).all()
    # decode inverts the whole chain back to absolute camera-frame actions
    back = tf.decode_actions(a, out["state_t"])
    np.testing.assert_allclose(back, change_frame(raws[0]["actions"], T), atol=1e-5)
    prefix = tf.normalize_prefix(back[:4], out["state_t"])
    np.testing.assert_allclose(prefix, a[:4], atol=1e-5)
    # the stats survive JSON
    again = NormStats.from_json(stats.to_json())
    np.testing.assert_array_equal(again.action_q99, stats.action_q99)


def test_history_indices_and_camera_motion():
    assert history_indices(200, 6, 1.0, 30.0) == [50, 80, 110, 140, 170, 200]
    assert history_indices(40, 6, 1.0, 30.0) == [0, 0, 0, 0, 10, 40]
    A = make_transform(axis_angle_to_matrix([0, 0, 1], 0.3), [1, 2, 3])
    B = make_transform(axis_angle_to_matrix([1, 0, 0], -0.2), [0, 1, 0])
    np.testing.assert_allclose(relative_camera_motion(A, A), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(relative_camera_motion(A, B) @ B, A, atol=1e-12)


def test_tiny_tokenizer_is_deterministic_and_has_fixed_specials():
    a, b = train_tiny_tokenizer(), train_tiny_tokenizer()
    assert a.to_str() == b.to_str()
    assert special_token_ids(a) == special_token_ids_tiny()
    assert a.get_vocab_size() <= 512
    text = "Unbekannte Wörter: put the 🍎 in the bowl"
    assert a.decode(a.encode(text, add_special_tokens=False).ids) == text


@pytest.mark.parametrize(
    "edit, error, match",
    [
        (lambda s: s.update(instruction=""), InputError, "empty"),
        (lambda s: s.update(instruction="   "), InputError, "empty"),
        (lambda s: s.update(instruction=None), InputError, "empty"),
        (lambda s: s.update(instruction="pick up the cup " * 40), InstructionTooLong, "budget"),
        (lambda s: s.update(images={}), InputError, "no camera"),
        (lambda s: s["images"].update(wrist=s["images"]["head"]), InputError, "unknown camera"),
        (lambda s: s["images"].update(head=s["images"]["head"][:2]), InputError, "expected"),
        (lambda s: s["images"].update(head=s["images"]["head"].astype(np.float32)), InputError, "uint8"),
        (lambda s: s["intrinsics"].pop("chest"), InputError, "intrinsics"),
        (lambda s: s["intrinsics"].update(head=np.full((3, 3), np.nan)), InputError, "intrinsics"),
        (lambda s: s.update(state_history=np.full((4, 48), np.nan)), InputError, "state_history"),
        (lambda s: s.update(state_history=NEUTRAL_STATE), InputError, "state_history"),
        (lambda s: s.update(actions=np.zeros((31, 48))), InputError, "actions"),
        (lambda s: s.update(T_cam_ref=np.eye(3)), InputError, "T_cam_ref"),
    ],
)
def test_bad_input_is_a_clear_error(transform, tiny_cfg, edit, error, match):
    s = raw_sample(tiny_cfg, np.random.default_rng(0))
    edit(s)
    with pytest.raises(error, match=match):
        transform(s)


def test_mismatched_tokenizer_is_refused(tiny_cfg):
    from tokenizers import Tokenizer, models

    with pytest.raises(ValueError, match="special"):
        EgoSteerTransform(tiny_cfg, Tokenizer(models.BPE()), NormStats.identity())


def test_transform_survives_spawned_dataloader_workers(transform, tiny_cfg):
    """Workers started with "spawn" get the transform pickled (memory only; checkpoints never pickle)."""
    import pickle

    clone = pickle.loads(pickle.dumps(transform))
    s = raw_sample(tiny_cfg, np.random.default_rng(0))
    a, b = transform(s), clone(s)
    assert all(np.array_equal(a[k], b[k]) for k in a)
