"""One input pipeline for training and serving, saved with the checkpoint (as openpi does).

A raw *observation* (numpy, one robot or one human-video sample) becomes model inputs:

- camera frames: the image history (``k`` frames at ``history_fps``) is resized to the config's
  resolution, normalised with Qwen3-VL's mean/std and cut into Qwen3-VL's video patches
  (temporal 2, spatial ``patch_size``, 2x2 merge order), one "video" per camera;
- text: intrinsics (rescaled to the resized image) and the instruction are tokenized into a prompt
  laid out like Qwen3-VL's video prompts (``<t seconds><|vision_start|><|video_pad|>...``) with one
  ``<|proprio_pad|>`` per history frame where the proprio MLP tokens go;
- states and actions: put into the current camera frame ``c_t`` (``shared.layout.change_frame``),
  actions made relative to the current state (``shared.layout.to_relative``), and every dimension
  except wrist rotation mapped to [-1, 1] with its 1st/99th percentiles (:class:`NormStats`).

Training-only parts (``train=True``): the chest camera is dropped with p = 0.5, colour jitter, the
world-model targets (future frame for the DINOv3 teacher, relative camera motion).

Raw observation keys (all numpy; ``cam`` is one of ``config.inputs.cameras``):

``images``        {cam: (k, H, W, 3) uint8}, oldest first, the last frame is time t
``intrinsics``    {cam: (3, 3)} of the raw frames
``state_history`` (k, 48) states at the history timestamps, in the reference frame
``T_cam_ref``     (4, 4) reference -> current head camera (``T_c_w`` at t; identity if already c_t)
``instruction``   str
training: ``actions`` (h, 48) absolute future states t..t+h-1 in the reference frame, optional
``action_mask`` (h,) bool, ``future_images`` {cam: (H, W, 3) uint8} frame t+h-1, ``camera_motion``
{cam: (4, 4)} = T_c_w(t) @ inv(T_c_w(t+h-1)) (see :func:`relative_camera_motion`), optional ``delay``,
optional ``act_point`` (3,) the point the hand should act at, in the reference frame: it becomes
``point_uv`` (2,) normalised head-camera coordinates, ``point_valid`` and ``point_xyz`` (3,) the point
in c_t (the policy's pointer label, :class:`~services.policy.model.config.ActPointConfig`); every
training sample carries the three keys, and every sample ``head_k``, the head camera's normalised
intrinsics (zeros without a head camera; :mod:`services.policy.model.reach`); with
``act_point.reach_fraction`` also ``action_pos_scale`` (6,), normalised action units per metre of
the wrist positions; with ``act_point.locator`` also ``head_image`` (3, H, W) uint8, the current head
frame at the config's resolution (zeros without a head camera; :mod:`services.policy.model.locator`);
with ``act_point.locator_depth`` also ``head_depth`` (1, H, W) float32, the head camera's metric depth
at time t (optional sample key ``depth`` {cam: (H, W)} metres along +z, any resolution; zeros, i.e.
nothing sensed, where it is absent).
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from tokenizers import Tokenizer

from services.policy.model.config import (
    IMAGE_TOKEN,
    PAD_TOKEN,
    PROPRIO_TOKEN,
    VIDEO_TOKEN,
    VISION_END_TOKEN,
    VISION_START_TOKEN,
    EgoSteerConfig,
)
from services.policy.model.reach import normalised_intrinsics
from services.policy.model.tokenizer import special_token_ids
from shared.geometry import project_pinhole, transform_points
from shared.layout import ROTATION_MASK, STATE_DIM, WRIST_POS_DIMS, change_frame, relative_stay, to_absolute, to_relative

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
_NORM_EPS = 1e-6


class InputError(ValueError):
    """A raw observation that cannot become model input (empty instruction, bad image shape, ...)."""


class InstructionTooLong(InputError):
    pass


# ---------------------------------------------------------------------- normalisation
@dataclass
class NormStats:
    """1st/99th percentiles of the state and of the *relative* action, per dimension (48,)."""

    state_q01: NDArray[np.float64]
    state_q99: NDArray[np.float64]
    action_q01: NDArray[np.float64]
    action_q99: NDArray[np.float64]

    def __post_init__(self) -> None:
        for name in ("state_q01", "state_q99", "action_q01", "action_q99"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (STATE_DIM,) or not np.all(np.isfinite(v)):
                raise ValueError(f"NormStats.{name} must be 48 finite numbers, got shape {v.shape}")
            setattr(self, name, v)

    @classmethod
    def identity(cls) -> "NormStats":
        """Maps [-1, 1] to itself: for tests and for data that is already normalised."""
        lo, hi = -np.ones(STATE_DIM), np.ones(STATE_DIM)
        return cls(lo, hi, lo.copy(), hi.copy())

    @staticmethod
    def _norm(x: NDArray, lo: NDArray, hi: NDArray) -> NDArray:
        scaled = 2.0 * (x - lo) / np.maximum(hi - lo, _NORM_EPS) - 1.0
        return np.where(ROTATION_MASK, x, scaled)

    @staticmethod
    def _unnorm(x: NDArray, lo: NDArray, hi: NDArray) -> NDArray:
        raw = (x + 1.0) / 2.0 * np.maximum(hi - lo, _NORM_EPS) + lo
        return np.where(ROTATION_MASK, x, raw)

    def wrist_pos_scale(self) -> NDArray:
        """(6,) float32 d(normalised action) / d(metre) of the left and right wrist positions (the
        reach fraction's unit conversion, :class:`~services.policy.model.config.ActPointConfig`)."""
        d = WRIST_POS_DIMS
        return (2.0 / np.maximum(self.action_q99[d] - self.action_q01[d], _NORM_EPS)).astype(np.float32)

    def normalize_state(self, s: NDArray) -> NDArray:
        return self._norm(np.asarray(s, dtype=np.float64), self.state_q01, self.state_q99)

    def normalize_action(self, a: NDArray) -> NDArray:
        return self._norm(np.asarray(a, dtype=np.float64), self.action_q01, self.action_q99)

    def unnormalize_action(self, a: NDArray) -> NDArray:
        return self._unnorm(np.asarray(a, dtype=np.float64), self.action_q01, self.action_q99)

    def to_json(self) -> dict[str, Any]:
        return {k: getattr(self, k).tolist() for k in ("state_q01", "state_q99", "action_q01", "action_q99")}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "NormStats":
        missing = {"state_q01", "state_q99", "action_q01", "action_q99"} - set(d)
        if missing:
            raise ValueError(f"norm stats lack {sorted(missing)}")
        return cls(*(np.asarray(d[k], dtype=np.float64) for k in ("state_q01", "state_q99", "action_q01", "action_q99")))


def compute_norm_stats(states: Iterable[NDArray], relative_actions: Iterable[NDArray]) -> NormStats:
    """Percentiles over a (sub)sample: states (..., 48) in the camera frame, actions relative (..., 48)."""
    s = np.concatenate([np.asarray(x, dtype=np.float64).reshape(-1, STATE_DIM) for x in states])
    a = np.concatenate([np.asarray(x, dtype=np.float64).reshape(-1, STATE_DIM) for x in relative_actions])
    if len(s) == 0 or len(a) == 0:
        raise ValueError("no samples to compute norm stats from")
    return NormStats(
        np.percentile(s, 1, axis=0), np.percentile(s, 99, axis=0),
        np.percentile(a, 1, axis=0), np.percentile(a, 99, axis=0),
    )


# ---------------------------------------------------------------------- small helpers
def history_indices(t: int, history_frames: int, history_fps: float, source_fps: float) -> list[int]:
    """Frame indices of the image/proprio history ending at t (oldest first, clamped at 0)."""
    step = source_fps / history_fps
    return [max(0, int(round(t - (history_frames - 1 - i) * step))) for i in range(history_frames)]


def relative_camera_motion(T_c_w_t: NDArray, T_c_w_future: NDArray) -> NDArray:
    """Delta T = T^{w2c}_t (T^{w2c}_{t+h-1})^{-1}: future camera frame -> current camera frame."""
    return np.asarray(T_c_w_t, dtype=np.float64) @ np.linalg.inv(np.asarray(T_c_w_future, dtype=np.float64))


def scale_intrinsics(K: NDArray, raw_hw: tuple[int, int], new_hw: tuple[int, int]) -> NDArray:
    """Intrinsics of an image resized from ``raw_hw`` to ``new_hw`` (both (height, width))."""
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[0, :] *= new_hw[1] / raw_hw[1]
    K2[1, :] *= new_hw[0] / raw_hw[0]
    return K2


def resize_image(img: NDArray, height: int, width: int) -> NDArray:
    """The resize the transform applies (area when shrinking), for callers that resize early."""
    return _resize(_check_image(img, "image"), height, width)


def act_point_uv(p_ref: Any, T_cam_ref: NDArray, K: NDArray, raw_hw: tuple[int, int]) -> tuple[NDArray, bool]:
    """Normalised image coordinates ((u + 0.5) / W, (v + 0.5) / H) of a reference-frame point in the head
    camera (OpenCV pinhole, pixel centres at integers), and whether it is in front and on the image."""
    p = np.asarray(p_ref, dtype=np.float64).reshape(-1)
    uvz = project_pinhole(p, K, T_cam_ref) if p.shape == (3,) else None
    if uvz is None:
        return np.zeros(2, np.float32), False
    h, w = raw_hw
    uv = np.array([(uvz[0] + 0.5) / w, (uvz[1] + 0.5) / h])
    ok = bool(np.all((uv >= 0.0) & (uv < 1.0)))
    return (uv if ok else np.zeros(2)).astype(np.float32), ok


def patchify_video(frames: NDArray, patch: int, temporal: int, merge: int) -> NDArray:
    """(T, C, H, W) -> (T/t * H/p * W/p, C*t*p*p) in Qwen2/3-VL's patch order (2x2 merge blocks)."""
    T, C, H, W = frames.shape
    gt, gh, gw = T // temporal, H // patch, W // patch
    x = frames.reshape(gt, temporal, C, gh // merge, merge, patch, gw // merge, merge, patch)
    x = x.transpose(0, 3, 6, 4, 7, 2, 1, 5, 8)
    return x.reshape(gt * gh * gw, C * temporal * patch * patch)


def _color_jitter(frames: NDArray, amp: float, rng: np.random.Generator) -> NDArray:
    """Brightness, contrast and saturation jitter (one draw per camera history), float in [0, 1]."""
    b = 1.0 + rng.uniform(-amp, amp)
    c = 1.0 + rng.uniform(-amp, amp)
    s = 1.0 + rng.uniform(-amp, amp)
    x = frames * b
    mean = x.mean(axis=(-3, -2, -1), keepdims=True)
    x = (x - mean) * c + mean
    gray = x.mean(axis=-1, keepdims=True)
    x = (x - gray) * s + gray
    return np.clip(x, 0.0, 1.0)


def resize_depth(depth: Any, height: int, width: int) -> NDArray:
    """(height, width) float32 metric depth from an (H, W) depth image (nearest neighbour: a depth
    edge is not averaged into a point in mid-air); non-finite readings become 0 (nothing sensed)."""
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim == 3 and d.shape[-1] == 1:
        d = d[..., 0]
    if d.ndim != 2 or min(d.shape) < 2:
        raise InputError(f"depth: expected an (H, W) image, got {d.shape}")
    d = np.where(np.isfinite(d), d, 0.0).astype(np.float32)
    if d.shape != (height, width):
        d = cv2.resize(d, (width, height), interpolation=cv2.INTER_NEAREST)
    return d


def _resize(img: NDArray, h: int, w: int) -> NDArray:
    if img.shape[0] == h and img.shape[1] == w:
        return img
    interp = cv2.INTER_AREA if img.shape[0] > h else cv2.INTER_LINEAR
    return cv2.resize(img, (w, h), interpolation=interp)


def _check_image(img: Any, what: str) -> NDArray:
    a = np.asarray(img)
    if a.ndim != 3 or a.shape[-1] != 3 or a.dtype != np.uint8 or min(a.shape[:2]) < 2:
        raise InputError(f"{what}: expected (H, W, 3) uint8, got {a.shape} {a.dtype}")
    return a


# ---------------------------------------------------------------------- the transform
class EgoSteerTransform:
    """Raw observation -> model inputs, and predicted chunks -> absolute actions (shared by all)."""

    def __init__(self, config: EgoSteerConfig, tokenizer: Tokenizer, norm_stats: NormStats) -> None:
        self.config = config
        self.tokenizer = tokenizer
        self.norm_stats = norm_stats
        ids = special_token_ids(tokenizer)
        b = config.backbone
        for tok, cid in (
            (PAD_TOKEN, b.pad_token_id), (VIDEO_TOKEN, b.video_token_id), (IMAGE_TOKEN, b.image_token_id),
            (VISION_START_TOKEN, b.vision_start_token_id), (VISION_END_TOKEN, b.vision_end_token_id),
            (PROPRIO_TOKEN, b.proprio_token_id),
        ):
            if ids[tok] != cid:
                raise ValueError(f"tokenizer id of {tok} is {ids[tok]} but the config says {cid}")
            if cid >= b.vocab_size:
                raise ValueError(f"{tok} id {cid} outside the vocabulary ({b.vocab_size})")
        if tokenizer.get_vocab_size() > b.vocab_size:
            raise ValueError(f"tokenizer has {tokenizer.get_vocab_size()} tokens > vocab_size {b.vocab_size}")
        self.ids = ids
        self._encode = functools.lru_cache(maxsize=4096)(self._encode_uncached)
        i = config.inputs
        if i.history_frames % b.temporal_patch_size:
            raise ValueError("history_frames must be a multiple of temporal_patch_size")
        self.groups = i.history_frames // b.temporal_patch_size
        self.tokens_per_group = (i.image_height // b.patch_size) * (i.image_width // b.patch_size) // b.spatial_merge_size**2
        self.patches_per_camera = self.groups * (i.image_height // b.patch_size) * (i.image_width // b.patch_size)
        self.patch_dim = 3 * b.temporal_patch_size * b.patch_size**2
        times = [j / i.history_fps for j in range(i.history_frames)]
        tp = b.temporal_patch_size
        self.group_times = [(times[g * tp] + times[g * tp + tp - 1]) / 2 for g in range(self.groups)]

    # DataLoader workers started with "spawn" receive the transform by pickling: drop the cache.
    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state.pop("_encode", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._encode = functools.lru_cache(maxsize=4096)(self._encode_uncached)

    # -- text
    def _encode_uncached(self, text: str) -> tuple[int, ...]:
        return tuple(self.tokenizer.encode(text, add_special_tokens=False).ids)

    def encode_instruction(self, instruction: Any) -> list[int]:
        """Token ids of the instruction; empty or over-budget instructions are an :class:`InputError`."""
        if not isinstance(instruction, str) or not instruction.strip():
            raise InputError("instruction is empty")
        ids = list(self._encode(instruction.strip()))
        limit = self.config.inputs.max_instruction_tokens
        if len(ids) > limit:
            raise InstructionTooLong(f"instruction has {len(ids)} tokens, budget is {limit}")
        return ids

    def _intrinsics_text(self, cam: str, K: NDArray, raw_hw: tuple[int, int]) -> str:
        i = self.config.inputs
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise InputError(f"intrinsics of {cam} must be a finite 3x3 matrix")
        sx, sy = i.image_width / raw_hw[1], i.image_height / raw_hw[0]
        return f"{cam} camera fx {K[0, 0] * sx:.1f} fy {K[1, 1] * sy:.1f} cx {K[0, 2] * sx:.1f} cy {K[1, 2] * sy:.1f}\n"

    def build_prompt(self, cams: list[tuple[str, str]], instruction_ids: list[int]) -> tuple[list[int], list[int]]:
        """Token ids and mm_token_type_ids (0 text, 2 video) of one sample's prompt."""
        ids: list[int] = []
        types: list[int] = []

        def text(s: str | list[int]) -> None:
            t = list(self._encode(s)) if isinstance(s, str) else list(s)
            ids.extend(t)
            types.extend([0] * len(t))

        chat = self.config.inputs.chat_template
        if chat:
            text([self.ids["<|im_start|>"]])
            text("user\n")
        for _cam, intr in cams:
            text(intr)
            for g in range(self.groups):
                text(f"<{self.group_times[g]:.1f} seconds>")
                text([self.ids[VISION_START_TOKEN]])
                ids.extend([self.ids[VIDEO_TOKEN]] * self.tokens_per_group)
                types.extend([2] * self.tokens_per_group)
                text([self.ids[VISION_END_TOKEN]])
            text("\n")
        text("state: ")
        text([self.ids[PROPRIO_TOKEN]] * self.config.inputs.history_frames)
        text("\ninstruction: ")
        text(instruction_ids)
        if chat:
            text([self.ids["<|im_end|>"]])
            text("\n")
            text([self.ids["<|im_start|>"]])
            text("assistant\n")
        return ids, types

    # -- images
    def _video_patches(self, frames: NDArray, cam: str, train: bool, rng: np.random.Generator | None) -> NDArray:
        i, b = self.config.inputs, self.config.backbone
        f = np.asarray(frames)
        if f.ndim != 4 or f.shape[0] != i.history_frames:
            raise InputError(f"images[{cam}]: expected ({i.history_frames}, H, W, 3), got {f.shape}")
        imgs = np.stack([_resize(_check_image(x, f"images[{cam}]"), i.image_height, i.image_width) for x in f])
        x = imgs.astype(np.float32) / 255.0
        if train and i.color_jitter > 0 and rng is not None:
            x = _color_jitter(x, i.color_jitter, rng)
        x = (x - np.asarray(i.image_mean, np.float32)) / np.asarray(i.image_std, np.float32)
        x = x.transpose(0, 3, 1, 2)  # (T, C, H, W)
        return patchify_video(x, b.patch_size, b.temporal_patch_size, b.spatial_merge_size).astype(np.float32)

    def _teacher_image(self, img: NDArray, cam: str) -> NDArray:
        s = self.config.world_model.teacher_image_size
        x = _resize(_check_image(img, f"future_images[{cam}]"), s, s).astype(np.float32) / 255.0
        return ((x - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1).astype(np.float32)

    # -- the transform
    def __call__(
        self, sample: Mapping[str, Any], *, train: bool = False, rng: np.random.Generator | None = None
    ) -> dict[str, Any]:
        i = self.config.inputs
        if train and rng is None:
            rng = np.random.default_rng()
        instr_ids = self.encode_instruction(sample.get("instruction"))
        images = sample.get("images") or {}
        intr = sample.get("intrinsics") or {}
        unknown = set(images) - set(i.cameras)
        if unknown:
            raise InputError(f"unknown cameras {sorted(unknown)}; this model knows {list(i.cameras)}")
        n_cam = len(i.cameras)
        pixel_values = np.zeros((n_cam, self.patches_per_camera, self.patch_dim), dtype=np.float32)
        present = np.zeros(n_cam, dtype=bool)
        cams: list[tuple[str, str]] = []
        for c, cam in enumerate(i.cameras):
            if cam not in images or images[cam] is None:
                continue
            if train and cam == i.drop_camera and rng.random() < i.drop_camera_p:
                continue  # chest-camera dropout: the sample is built as if the camera were absent
            if cam not in intr:
                raise InputError(f"camera {cam} has images but no intrinsics")
            frames = np.asarray(images[cam])
            pixel_values[c] = self._video_patches(frames, cam, train, rng)
            present[c] = True
            cams.append((cam, self._intrinsics_text(cam, intr[cam], frames.shape[1:3])))
        if not present.any():
            raise InputError("no camera images")
        ids, types = self.build_prompt(cams, instr_ids)

        T = np.asarray(sample.get("T_cam_ref", np.eye(4)), dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise InputError("T_cam_ref must be a finite 4x4 transform")
        sh = np.asarray(sample.get("state_history"), dtype=np.float64)
        if sh.shape != (i.history_frames, STATE_DIM) or not np.all(np.isfinite(sh)):
            raise InputError(f"state_history must be finite ({i.history_frames}, 48), got {sh.shape}")
        states_c = change_frame(sh, T)
        has_targets = "actions" in sample and sample["actions"] is not None
        if train and has_targets and i.state_jitter_m > 0 and rng.random() < i.state_jitter_p:
            states_c = states_c.copy()  # the whole history moves with the hand: its velocity is kept
            for dims in (WRIST_POS_DIMS[:3], WRIST_POS_DIMS[3:]):
                states_c[:, dims] += rng.normal(0.0, i.state_jitter_m, 3)
        state_t = states_c[-1]
        out: dict[str, Any] = {
            "input_ids": np.asarray(ids, dtype=np.int64),
            "mm_token_type_ids": np.asarray(types, dtype=np.int64),
            "pixel_values": pixel_values,
            "camera_present": present,
            "proprio": self.norm_stats.normalize_state(states_c).astype(np.float32),
            "state_t": state_t,
            "head_k": np.zeros(4, np.float32),
        }
        if self.config.act_point.reach_fraction:
            out["action_pos_scale"] = self.norm_stats.wrist_pos_scale()
        has_head = images.get("head") is not None and "head" in intr
        if has_head:
            out["head_k"] = normalised_intrinsics(intr["head"], np.asarray(images["head"]).shape[1:3])
        if self.config.act_point.locator:  # the locator's input: the current head frame, (3, H, W) uint8
            head = np.zeros((3, i.image_height, i.image_width), np.uint8)
            if present[list(i.cameras).index("head")]:
                head = _resize(np.asarray(images["head"])[-1], i.image_height, i.image_width).transpose(2, 0, 1)
            out["head_image"] = np.ascontiguousarray(head)
            if self.config.act_point.locator_depth:
                depth = np.zeros((1, i.image_height, i.image_width), np.float32)
                sensed = (sample.get("depth") or {}).get("head")
                if sensed is not None and present[list(i.cameras).index("head")]:
                    depth[0] = resize_depth(sensed, i.image_height, i.image_width)
                out["head_depth"] = depth
        if has_targets:
            out.update(self._training_targets(sample, T, state_t))
            uv, ok, xyz = np.zeros(2, np.float32), False, np.zeros(3, np.float32)
            if sample.get("act_point") is not None and has_head:
                uv, ok = act_point_uv(sample["act_point"], T, np.asarray(intr["head"], np.float64),
                                      np.asarray(images["head"]).shape[1:3])
                if ok:
                    xyz = transform_points(T, np.reshape(sample["act_point"], 3)).astype(np.float32)
            out["point_uv"], out["point_valid"], out["point_xyz"] = uv, np.bool_(ok), xyz
        return out

    def _training_targets(self, sample: Mapping[str, Any], T: NDArray, state_t: NDArray) -> dict[str, Any]:
        i, wm = self.config.inputs, self.config.world_model
        a = np.asarray(sample["actions"], dtype=np.float64)
        if a.shape != (i.chunk_horizon, STATE_DIM) or not np.all(np.isfinite(a)):
            raise InputError(f"actions must be finite ({i.chunk_horizon}, 48), got {a.shape}")
        rel = to_relative(state_t, change_frame(a, T))
        out: dict[str, Any] = {
            "actions": self.norm_stats.normalize_action(rel).astype(np.float32),
            "action_mask": np.asarray(sample.get("action_mask", np.ones(i.chunk_horizon, bool)), dtype=bool),
        }
        if self.config.flow.slow_prefix_p > 0:  # the normalised "stay" action the slowed prefix moves toward
            out["action_hold"] = self.norm_stats.normalize_action(relative_stay()).astype(np.float32)
        if "delay" in sample:
            out["delay"] = np.int64(sample["delay"])
        fut = sample.get("future_images") or {}
        motion = sample.get("camera_motion") or {}
        if fut:
            n_cam, s = len(i.cameras), wm.teacher_image_size
            out["future_pixels"] = np.zeros((n_cam, 3, s, s), dtype=np.float32)
            out["camera_motion"] = np.tile(np.eye(4).reshape(16), (n_cam, 1)).astype(np.float32)
            out["wm_camera_valid"] = np.zeros(n_cam, dtype=bool)
            for c, cam in enumerate(i.cameras):
                if cam in fut and fut[cam] is not None and cam in motion:
                    m = np.asarray(motion[cam], dtype=np.float64)
                    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
                        raise InputError(f"camera_motion[{cam}] must be a finite 4x4 transform")
                    out["future_pixels"][c] = self._teacher_image(fut[cam], cam)
                    out["camera_motion"][c] = m.reshape(16)
                    out["wm_camera_valid"][c] = True
        return out

    # -- batching
    def collate(self, items: list[dict[str, Any]]) -> dict[str, torch.Tensor]:
        """Right-pad the prompts and stack everything into a batch dict of tensors."""
        if not items:
            raise ValueError("empty batch")
        L = max(len(x["input_ids"]) for x in items)
        B = len(items)
        pad = self.config.backbone.pad_token_id
        input_ids = np.full((B, L), pad, dtype=np.int64)
        types = np.zeros((B, L), dtype=np.int64)
        attn = np.zeros((B, L), dtype=np.int64)
        for j, x in enumerate(items):
            n = len(x["input_ids"])
            input_ids[j, :n] = x["input_ids"]
            types[j, :n] = x["mm_token_type_ids"]
            attn[j, :n] = 1
        batch = {
            "input_ids": torch.from_numpy(input_ids),
            "attention_mask": torch.from_numpy(attn),
            "mm_token_type_ids": torch.from_numpy(types),
        }
        skip = {"input_ids", "mm_token_type_ids"}
        keys = set(items[0]) - skip
        for k in sorted(keys):
            if any(k not in x for x in items):
                raise ValueError(f"batch item lacks {k!r} (mixed training and inference samples?)")
            batch[k] = torch.from_numpy(np.stack([np.asarray(x[k]) for x in items]))
        return batch

    # -- outputs
    def normalize_prefix(self, prefix_absolute: NDArray, state_t: NDArray) -> NDArray:
        """Absolute committed actions (d, 48) in the camera frame -> normalised relative (d, 48)."""
        p = np.asarray(prefix_absolute, dtype=np.float64).reshape(-1, STATE_DIM)
        if len(p) == 0:
            return np.zeros((0, STATE_DIM), dtype=np.float32)
        return self.norm_stats.normalize_action(to_relative(state_t, p)).astype(np.float32)

    def decode_actions(self, actions_norm: NDArray, state_t: NDArray) -> NDArray:
        """Normalised relative chunk (h, 48) -> absolute actions (h, 48) in the camera frame c_t."""
        rel = self.norm_stats.unnormalize_action(np.asarray(actions_norm, dtype=np.float64))
        return to_absolute(state_t, rel)

    # -- persistence
    def save(self, directory: str | Path) -> None:
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        self.tokenizer.save(str(d / "tokenizer.json"))
        (d / "norm_stats.json").write_text(json.dumps(self.norm_stats.to_json(), indent=1))

    @classmethod
    def load(cls, directory: str | Path, config: EgoSteerConfig) -> "EgoSteerTransform":
        from services.policy.model.tokenizer import load_tokenizer

        d = Path(directory)
        stats = NormStats.from_json(json.loads((d / "norm_stats.json").read_text()))
        return cls(config, load_tokenizer(d / "tokenizer.json"), stats)


def default_transform(config: EgoSteerConfig, norm_stats: NormStats | None = None) -> EgoSteerTransform:
    """A transform for a fresh tiny model (locally trained tokenizer, identity stats unless given)."""
    from services.policy.model.tokenizer import train_tiny_tokenizer

    if config.backbone.vocab_size > 100_000:
        raise ValueError("the large configs use Qwen's tokenizer: load it with load_tokenizer(local_dir)")
    return EgoSteerTransform(config, train_tiny_tokenizer(), norm_stats or NormStats.identity())
