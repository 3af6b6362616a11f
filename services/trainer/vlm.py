"""VLM co-training data (paper appendix C.1): single-image conversations from a local directory.

Format: ``DIR/data.jsonl``, one JSON object per line, image paths relative to ``DIR``. Two record
shapes are read, so FineVision-style exports and LLaVA/ShareGPT-style files both plug in::

    {"images": ["images/0001.png"], "texts": [{"user": "What colour is the cup?", "assistant": "Red."}]}
    {"image": "images/0002.jpg", "conversations": [{"from": "human", "value": "<image>\\nWhere is the cup?"},
                                                 {"from": "gpt", "value": "On the tray."}]}

A record may have no image (text only). As in the paper, records with more than one image and
records longer than the token budget are skipped (counted, never fatal). Coordinates are expected
already on Qwen3-VL's [0, 1000] scale: converting them is the exporter's job.

Each conversation is laid out with Qwen3-VL's chat template (``<|im_start|>user ... <|im_end|>``),
the image as ``<|vision_start|><|image_pad|>*n<|vision_end|>`` in the first user turn, patchified in
Qwen's order (the frame repeated for the temporal patch); only assistant tokens are supervised.
An answer that is a point "(x, y)" also gives the pointer head a target: the merged image token that
holds it (``point_index`` in the batch, used when the backbone has a head).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from services.trainer.episodes import WarnOnce
from shared.points import parse_point, point_cell


class VLMRecordError(ValueError):
    def __init__(self, cause: str, message: str) -> None:
        super().__init__(message)
        self.cause = cause


def parse_record(obj: Any) -> tuple[str | None, list[tuple[str, str]]]:
    """(relative image path or None, [(user, assistant), ...]) from either record shape."""
    if not isinstance(obj, dict):
        raise VLMRecordError("vlm_bad_record", "record is not a JSON object")
    images: list[str] = []
    turns: list[tuple[str, str]] = []
    if "texts" in obj:
        images = list(obj.get("images") or [])
        for t in obj["texts"] or []:
            if not isinstance(t, dict) or "user" not in t or "assistant" not in t:
                raise VLMRecordError("vlm_bad_record", "texts entries need 'user' and 'assistant'")
            turns.append((str(t["user"]), str(t["assistant"])))
    elif "conversations" in obj:
        img = obj.get("image")
        images = list(img) if isinstance(img, list) else ([img] if img else [])
        conv = obj["conversations"] or []
        roles = [str(c.get("from", c.get("role", ""))).lower() for c in conv]
        vals = [str(c.get("value", c.get("content", ""))) for c in conv]
        i = 0
        while i + 1 < len(conv):
            if roles[i] in ("human", "user") and roles[i + 1] in ("gpt", "assistant"):
                turns.append((vals[i], vals[i + 1]))
                i += 2
            else:
                i += 1
    else:
        raise VLMRecordError("vlm_bad_record", "record has neither 'texts' nor 'conversations'")
    if len(images) > 1:
        raise VLMRecordError("vlm_multi_image", "only single-image samples are used")
    if not turns:
        raise VLMRecordError("vlm_bad_record", "record has no user/assistant turn")
    return (str(images[0]) if images else None), turns


def fit_image_size(h: int, w: int, max_pixels: int, unit: int) -> tuple[int, int]:
    """Resize target keeping the aspect ratio: sides multiples of ``unit``, area at most ``max_pixels``."""
    scale = min(1.0, (max_pixels / max(h * w, 1)) ** 0.5)
    nh = max(unit, int(h * scale) // unit * unit)
    nw = max(unit, int(w * scale) // unit * unit)
    while nh * nw > max_pixels and (nh > unit or nw > unit):
        if nh >= nw and nh > unit:
            nh -= unit
        else:
            nw -= unit
    return nh, nw


class VLMEncoder:
    """A parsed record -> token ids, labels (-100 outside answers), image patches and grid."""

    def __init__(self, model_cfg: Any, tokenizer: Any, max_tokens: int, max_pixels: int | None = None) -> None:
        from services.policy.model.tokenizer import special_token_ids

        self.cfg = model_cfg
        self.tok = tokenizer
        self.ids = special_token_ids(tokenizer)
        self.max_tokens = max_tokens
        i, b = model_cfg.inputs, model_cfg.backbone
        self.max_pixels = max_pixels or i.image_height * i.image_width
        self.unit = b.patch_size * b.spatial_merge_size

    def _text(self, s: str) -> list[int]:
        return list(self.tok.encode(s, add_special_tokens=False).ids)

    def image_patches(self, path: str) -> tuple[np.ndarray, tuple[int, int, int]]:
        import cv2

        from services.policy.model.preprocess import patchify_video

        bgr = cv2.imread(path, cv2.IMREAD_COLOR)
        if bgr is None:
            raise VLMRecordError("vlm_bad_image", f"cannot read image {path}")
        img = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        h, w = fit_image_size(img.shape[0], img.shape[1], self.max_pixels, self.unit)
        if img.shape[:2] != (h, w):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if img.shape[0] > h else cv2.INTER_LINEAR)
        i, b = self.cfg.inputs, self.cfg.backbone
        x = (img.astype(np.float32) / 255.0 - np.asarray(i.image_mean, np.float32)) / np.asarray(i.image_std, np.float32)
        frames = np.repeat(x.transpose(2, 0, 1)[None], b.temporal_patch_size, axis=0)  # (t, C, H, W)
        pix = patchify_video(frames, b.patch_size, b.temporal_patch_size, b.spatial_merge_size).astype(np.float32)
        return pix, (1, h // b.patch_size, w // b.patch_size)

    def encode(self, root: str, obj: Any) -> dict[str, Any]:
        image, turns = parse_record(obj)
        b = self.cfg.backbone
        ids: list[int] = []
        labels: list[int] = []
        pix, grid = None, None
        n_img = 0
        if image is not None:
            pix, grid = self.image_patches(os.path.join(root, image))
            n_img = grid[1] * grid[2] // b.spatial_merge_size**2

        def add(toks: list[int], supervised: bool) -> None:
            ids.extend(toks)
            labels.extend(toks if supervised else [-100] * len(toks))

        S, E = self.ids["<|im_start|>"], self.ids["<|im_end|>"]
        points: list[tuple[int, int]] = []  # (query position, image token) of each point answer
        cols = grid[2] // b.spatial_merge_size if grid else 0
        rows = grid[1] // b.spatial_merge_size if grid else 0
        for k, (user, answer) in enumerate(turns):
            add([S] + self._text("user\n"), False)
            if k == 0 and n_img:
                vision = [b.vision_start_token_id] + [b.image_token_id] * n_img + [b.vision_end_token_id]
                if "<image>" in user:
                    before, _, after = user.partition("<image>")
                    add(self._text(before) + vision + self._text(after.lstrip("\n")), False)
                else:
                    add(vision + self._text(user), False)
            else:
                add(self._text(user.replace("<image>", "")), False)
            add([E] + self._text("\n") + [S] + self._text("assistant\n"), False)
            xy = parse_point(answer) if n_img else None
            if xy is not None:  # the state that starts the answer is the pointer's query
                points.append((len(ids) - 1, point_cell(xy[0], xy[1], cols, rows)))
            add(self._text(answer) + [E], True)
            add(self._text("\n"), False)
        if len(ids) > self.max_tokens:
            raise VLMRecordError("vlm_too_long", f"{len(ids)} tokens > budget {self.max_tokens}")
        ids_a = np.asarray(ids, np.int64)
        return {
            "input_ids": ids_a,
            "labels": np.asarray(labels, np.int64),
            "mm_token_type_ids": (ids_a == b.image_token_id).astype(np.int64),
            "pixel_values": pix,
            "grid": grid,
            "points": np.asarray(points, np.int64).reshape(-1, 2),
        }


def collate_vlm(items: list[dict[str, Any]], pad_id: int) -> dict[str, torch.Tensor]:
    """Right-pad conversations; concatenate image patches in sample order (Qwen's flat layout)."""
    L = max(len(x["input_ids"]) for x in items)
    B = len(items)
    ids = np.full((B, L), pad_id, np.int64)
    lab = np.full((B, L), -100, np.int64)
    att = np.zeros((B, L), np.int64)
    typ = np.zeros((B, L), np.int64)
    for j, x in enumerate(items):
        n = len(x["input_ids"])
        ids[j, :n], lab[j, :n], att[j, :n], typ[j, :n] = x["input_ids"], x["labels"], 1, x["mm_token_type_ids"]
    out = {"input_ids": torch.from_numpy(ids), "labels": torch.from_numpy(lab),
           "attention_mask": torch.from_numpy(att), "mm_token_type_ids": torch.from_numpy(typ)}
    pts = [np.zeros((0, 3), np.int64)]  # (sample, query position, image token)
    for j, x in enumerate(items):
        p = x.get("points")
        if p is not None and len(p):
            pts.append(np.concatenate([np.full((len(p), 1), j, np.int64), p], 1))
    out["point_index"] = torch.from_numpy(np.concatenate(pts))
    imgs = [x for x in items if x["pixel_values"] is not None]
    if imgs:
        out["pixel_values"] = torch.from_numpy(np.concatenate([x["pixel_values"] for x in imgs]))
        out["image_grid_thw"] = torch.tensor([list(x["grid"]) for x in imgs], dtype=torch.long)
    return out


def line_offsets(path: str | Path) -> list[int]:
    """Byte offsets of the non-empty lines of a JSONL file (so 10M records need not sit in memory)."""
    offs: list[int] = []
    with open(path, "rb") as f:
        pos = 0
        for line in f:
            if line.strip():
                offs.append(pos)
            pos += len(line)
    return offs


@dataclass
class VLMSpec:
    """Picklable description; each stream builds its own :class:`VLMSource`."""

    root: str
    num_records: int
    batch_size: int
    encoder: VLMEncoder

    @classmethod
    def from_dir(cls, root: str | Path, batch_size: int, encoder: VLMEncoder) -> "VLMSpec":
        p = Path(root) / "data.jsonl"
        n = len(line_offsets(p))
        if n == 0:
            raise ValueError(f"{p} has no records")
        return cls(str(Path(root).resolve()), n, batch_size, encoder)

    def source(self, seed: int, g: int, warn: WarnOnce, total_streams: int = 1) -> "VLMSource":
        return VLMSource(self, seed, g, warn, total_streams)


class VLMSource:
    """A seeded pass order over the records (a fresh permutation per epoch); resumable by (epoch, pos).

    With at least as many records as global streams, stream g reads only records g, g + G, ...
    so the streams of a run do not repeat each other's conversations within an epoch.
    """

    def __init__(self, spec: VLMSpec, seed: int, g: int, warn: WarnOnce, total_streams: int = 1) -> None:
        self.spec, self.seed, self.g, self.warn = spec, seed, g, warn
        offsets = line_offsets(Path(spec.root) / "data.jsonl")
        G = max(1, total_streams)
        self.offsets = offsets[g % G :: G] if len(offsets) >= G else offsets
        self.epoch, self.pos = 0, 0
        self._perm = self._make_perm(0)

    def _make_perm(self, epoch: int) -> np.ndarray:
        return np.random.default_rng([self.seed, self.g, 0x564C4D, epoch]).permutation(len(self.offsets))

    def _read(self, i: int) -> Any:
        with open(Path(self.spec.root) / "data.jsonl", "rb") as f:
            f.seek(self.offsets[i])
            return json.loads(f.readline())

    def next_batch(self) -> dict[str, torch.Tensor]:
        items: list[dict[str, Any]] = []
        tries = 0
        while len(items) < self.spec.batch_size:
            if self.pos >= len(self._perm):
                self.epoch, self.pos = self.epoch + 1, 0
                self._perm = self._make_perm(self.epoch)
            i = int(self._perm[self.pos])
            self.pos += 1
            tries += 1
            try:
                items.append(self.spec.encoder.encode(self.spec.root, self._read(i)))
            except VLMRecordError as e:
                self.warn(e.cause, str(e))
            except (ValueError, OSError) as e:  # JSON errors, unreadable files
                self.warn("vlm_bad_record", str(e))
            if tries > 2 * len(self.offsets) + self.spec.batch_size and not items:
                raise RuntimeError(f"no usable VLM record in {self.spec.root}")
        return collate_vlm(items, self.spec.encoder.cfg.backbone.pad_token_id)

    def state_dict(self) -> dict[str, Any]:
        return {"epoch": self.epoch, "pos": self.pos}

    def load_state_dict(self, st: dict[str, Any]) -> None:
        self.epoch, self.pos = int(st["epoch"]), int(st["pos"])
        self._perm = self._make_perm(self.epoch)


# ---------------------------------------------------------------------- a tiny example
_COLOURS = {"red": (220, 40, 40), "green": (40, 180, 60), "blue": (40, 70, 220), "yellow": (230, 210, 40)}
_SHAPES = ("square", "circle")


def write_example(directory: str | Path, n: int = 24, size: int = 64, seed: int = 0) -> Path:
    """A small generated dataset in both record shapes (colour/shape/position questions, one text-only).

    It stands in for FineVision-style data in tests and demos; real data is exported to the same layout.
    """
    import cv2

    d = Path(directory)
    (d / "images").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    lines = []
    for k in range(n):
        colour = list(_COLOURS)[k % len(_COLOURS)]
        shape = _SHAPES[(k // len(_COLOURS)) % 2]
        img = np.full((size, size, 3), 235, np.uint8)
        r = size // 6
        cx, cy = int(rng.integers(r, size - r)), int(rng.integers(r, size - r))
        c = _COLOURS[colour]
        if shape == "square":
            img[cy - r : cy + r, cx - r : cx + r] = c
        else:
            yy, xx = np.mgrid[:size, :size]
            img[(yy - cy) ** 2 + (xx - cx) ** 2 <= r * r] = c
        name = f"images/{k:04d}.png"
        cv2.imwrite(str(d / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        side = "left" if cx < size / 2 else "right"
        x1000, y1000 = round(cx / size * 1000), round(cy / size * 1000)
        if k % 2 == 0:
            rec = {"images": [name], "texts": [
                {"user": f"What colour is the {shape}?", "assistant": f"The {shape} is {colour}."},
                {"user": "Point at it.", "assistant": f"({x1000}, {y1000})"},
            ]}
        else:
            rec = {"image": name, "conversations": [
                {"from": "human", "value": "<image>\nWhich side of the image is the shape on?"},
                {"from": "gpt", "value": f"It is on the {side}."},
            ]}
        lines.append(json.dumps(rec))
    lines.append(json.dumps({"texts": [{"user": "What do you use to pick up a cup?", "assistant": "A hand."}]}))
    (d / "data.jsonl").write_text("\n".join(lines) + "\n")
    return d
