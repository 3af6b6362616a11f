"""The unified episode format (DESIGN.md section 4) and its WebDataset shard reader/writer.

One WebDataset sample per episode. A sample key has no dots (``egodex_add_remove_lid_0_s000``);
its members are ``<key>.<field>``:

===================  =====================================================================
field                content
===================  =====================================================================
``meta.json``        format version, instructions (list, coarse to fine), instruction_source
                     (``vlm`` / ``native`` / ``job`` / ``none``), language (the five levels when
                     labelled), fps, image size, source (dataset, path, frames), provenance
                     (pipeline version, back-ends, config, input hash), quality (stats per stage)
``intrinsics.npy``   (3, 3) float64 K for the stored RGB resolution (the same K for every frame;
                     ``intrinsics_t.npy`` (T, 3, 3) replaces it when K varies)
``t_c_w.npy``        (T, 4, 4) float64 world-to-camera extrinsics, metres (OpenCV axes)
``state.npy``        (T, 48) float32 world-frame states, layout of :mod:`shared.layout`
``action.npy``       (T, 48) float32 absolute next-state targets (action[t] = state[t+1], last
                     repeats); the trainer makes camera-frame, relative chunks with
                     :func:`training_chunk` (change_frame + to_relative)
``hand_valid.npy``   (T, 2) bool, left/right hand observed (not interpolated) in the frame
``timestamps.npy``   (T,) int64 nanoseconds from the clip start
``rgb.mp4``          H.264 (yuv420p) video of the T frames, decodable with PyAV or OpenCV
``depth.npy``        optional (T, H, W) float16 metric depth
===================  =====================================================================

Why mp4 for RGB: an H.264 stream is 10-30x smaller than per-frame JPEGs at the same quality, so
shards stay small enough to stream; the trainer decodes an episode once and samples many frames
from it (6 frames of history at 1 FPS plus the current one), which amortises the decode. PyAV's
wheel ships libx264, so both ends work offline.

Shards are written atomically: ``name.tar.tmp`` then ``os.replace`` to ``name.tar``. A retried
work unit rewrites the same shard name, so it never leaves a partial or duplicate episode.
"""

from __future__ import annotations

import io
import json
import os
import re
import tarfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shared.layout import CHUNK_HORIZON, STATE_DIM, change_frame, to_relative

FORMAT_VERSION = 1
_KEY_RE = re.compile(r"[^A-Za-z0-9_\-]+")


def make_key(*parts: object) -> str:
    """A WebDataset-safe sample key: letters, digits, '_' and '-' only (no dots)."""
    key = "_".join(_KEY_RE.sub("-", str(p)) for p in parts if str(p) != "")
    key = key.strip("-_") or "episode"
    return key


@dataclass
class Episode:
    key: str
    K: np.ndarray
    T_c_w: np.ndarray
    state: np.ndarray
    action: np.ndarray
    hand_valid: np.ndarray
    timestamps_ns: np.ndarray
    fps: float
    instructions: list[str] = field(default_factory=list)
    instruction_source: str = "none"
    language: dict | None = None
    source: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)
    quality: dict = field(default_factory=dict)
    rgb: np.ndarray | None = None  # (T, H, W, 3) uint8 RGB, or None when only rgb_mp4 is held
    rgb_mp4: bytes | None = None
    depth: np.ndarray | None = None
    image_size: tuple[int, int] | None = None  # (w, h)

    def __len__(self) -> int:
        return len(self.state)

    def validate(self) -> None:
        T = len(self.state)
        if "." in self.key or not self.key:
            raise ValueError(f"episode key must be non-empty and dot-free: {self.key!r}")
        checks = {
            "state": (self.state.shape, (T, STATE_DIM)), "action": (self.action.shape, (T, STATE_DIM)),
            "t_c_w": (self.T_c_w.shape, (T, 4, 4)), "hand_valid": (self.hand_valid.shape, (T, 2)),
            "timestamps": (self.timestamps_ns.shape, (T,)),
        }
        for name, (got, want) in checks.items():
            if got != want:
                raise ValueError(f"{name} has shape {got}, expected {want}")
        if self.K.shape not in ((3, 3), (T, 3, 3)):
            raise ValueError(f"K has shape {self.K.shape}")
        for name, a in (("state", self.state), ("action", self.action), ("t_c_w", self.T_c_w), ("K", self.K)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} has non-finite values")
        if self.rgb is not None and len(self.rgb) != T:
            raise ValueError(f"rgb has {len(self.rgb)} frames, expected {T}")

    def meta(self) -> dict:
        return {
            "format_version": FORMAT_VERSION, "key": self.key, "num_frames": len(self), "fps": self.fps,
            "image_size": list(self.image_size) if self.image_size else None,
            "instructions": self.instructions, "instruction_source": self.instruction_source,
            "language": self.language, "source": self.source, "provenance": self.provenance,
            "quality": self.quality,
        }


# ----------------------------------------------------------------------------- video
def encode_mp4(frames_rgb: np.ndarray | list[np.ndarray], fps: float, crf: int = 23) -> bytes:
    import av

    frames = list(frames_rgb)
    if not frames:
        raise ValueError("no frames to encode")
    h, w = frames[0].shape[:2]
    buf = io.BytesIO()
    with av.open(buf, mode="w", format="mp4") as c:
        from fractions import Fraction

        s = c.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
        s.width, s.height, s.pix_fmt = w - w % 2, h - h % 2, "yuv420p"
        s.options = {"crf": str(crf), "preset": "veryfast"}
        for f in frames:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(f[: s.height, : s.width]), format="rgb24")
            for p in s.encode(vf):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return buf.getvalue()


def decode_mp4(data: bytes) -> np.ndarray:
    """(T, H, W, 3) uint8 RGB."""
    import av

    with av.open(io.BytesIO(data), mode="r") as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    return np.stack(frames) if frames else np.zeros((0, 0, 0, 3), np.uint8)


# ----------------------------------------------------------------------------- samples
def _npy(a: np.ndarray) -> bytes:
    b = io.BytesIO()
    np.save(b, a, allow_pickle=False)
    return b.getvalue()


def _load_npy(b: bytes) -> np.ndarray:
    return np.load(io.BytesIO(b), allow_pickle=False)


def episode_to_sample(ep: Episode) -> dict[str, bytes]:
    """Member name (without the key) -> bytes, as a WebDataset sample."""
    ep.validate()
    if ep.rgb_mp4 is None and ep.rgb is not None and len(ep.rgb):
        ep.rgb_mp4 = encode_mp4(ep.rgb, ep.fps)
        if ep.image_size is None:
            ep.image_size = (ep.rgb.shape[2], ep.rgb.shape[1])
    out = {
        "meta.json": json.dumps(ep.meta(), default=_json_default).encode(),
        ("intrinsics_t.npy" if ep.K.ndim == 3 else "intrinsics.npy"): _npy(np.asarray(ep.K, np.float64)),
        "t_c_w.npy": _npy(np.asarray(ep.T_c_w, np.float64)),
        "state.npy": _npy(np.asarray(ep.state, np.float32)),
        "action.npy": _npy(np.asarray(ep.action, np.float32)),
        "hand_valid.npy": _npy(np.asarray(ep.hand_valid, bool)),
        "timestamps.npy": _npy(np.asarray(ep.timestamps_ns, np.int64)),
    }
    if ep.rgb_mp4 is not None:
        out["rgb.mp4"] = ep.rgb_mp4
    if ep.depth is not None:
        out["depth.npy"] = _npy(np.asarray(ep.depth, np.float16))
    return out


def _json_default(o: Any):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def sample_to_episode(key: str, sample: dict[str, bytes], decode_rgb: bool = False) -> Episode:
    """Inverse of :func:`episode_to_sample`; also accepts a ``webdataset`` sample dict (raw bytes)."""
    meta = json.loads(sample["meta.json"])
    if meta.get("format_version", 0) > FORMAT_VERSION:
        raise ValueError(f"episode format {meta['format_version']} is newer than this reader ({FORMAT_VERSION})")
    K = _load_npy(sample["intrinsics_t.npy"] if "intrinsics_t.npy" in sample else sample["intrinsics.npy"])
    mp4 = sample.get("rgb.mp4")
    ep = Episode(
        key=key, K=K, T_c_w=_load_npy(sample["t_c_w.npy"]), state=_load_npy(sample["state.npy"]).astype(np.float64),
        action=_load_npy(sample["action.npy"]).astype(np.float64), hand_valid=_load_npy(sample["hand_valid.npy"]),
        timestamps_ns=_load_npy(sample["timestamps.npy"]), fps=float(meta["fps"]),
        instructions=list(meta.get("instructions") or []), instruction_source=meta.get("instruction_source", "none"),
        language=meta.get("language"), source=meta.get("source") or {}, provenance=meta.get("provenance") or {},
        quality=meta.get("quality") or {}, rgb_mp4=mp4,
        depth=_load_npy(sample["depth.npy"]) if "depth.npy" in sample else None,
        image_size=tuple(meta["image_size"]) if meta.get("image_size") else None,
    )
    if decode_rgb and mp4:
        ep.rgb = decode_mp4(mp4)
    return ep


def from_webdataset(sample: dict, decode_rgb: bool = False) -> Episode:
    """Build an Episode from a raw ``webdataset.WebDataset`` sample (``__key__`` + member bytes)."""
    members = {k: v for k, v in sample.items() if not k.startswith("__")}
    return sample_to_episode(sample["__key__"].split("/")[-1], members, decode_rgb)


# ----------------------------------------------------------------------------- shards
class ShardWriter:
    """Write episodes into one tar shard, atomically (``.tmp`` then rename on close)."""

    def __init__(self, path: str) -> None:
        if not path.endswith(".tar"):
            raise ValueError("shard path must end with .tar")
        self.path = path
        self.tmp = path + ".tmp"
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        self._tar = tarfile.open(self.tmp, "w")
        self.keys: list[str] = []

    def write(self, ep: Episode) -> None:
        if ep.key in self.keys:
            raise ValueError(f"duplicate episode key in shard: {ep.key}")
        self.write_sample(ep.key, episode_to_sample(ep))

    def write_sample(self, key: str, members: dict[str, bytes]) -> None:
        for name, data in members.items():
            ti = tarfile.TarInfo(f"{key}.{name}")
            ti.size = len(data)
            ti.mtime = 0
            ti.mode = 0o644
            self._tar.addfile(ti, io.BytesIO(data))
        self.keys.append(key)

    def close(self) -> None:
        self._tar.close()
        with open(self.tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        try:
            self._tar.close()
        finally:
            if os.path.exists(self.tmp):
                os.remove(self.tmp)

    def __enter__(self) -> "ShardWriter":
        return self

    def __exit__(self, exc_type, *_) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_shard(path: str, episodes: Iterable[Episode]) -> list[str]:
    with ShardWriter(path) as w:
        for ep in episodes:
            w.write(ep)
    return w.keys


def iter_samples(path: str) -> Iterator[tuple[str, dict[str, bytes]]]:
    """(key, {field: bytes}) per sample, in shard order (members of a sample are contiguous)."""
    with tarfile.open(path, "r") as tar:
        key, members = None, {}
        for ti in tar:
            if not ti.isfile():
                continue
            base = os.path.basename(ti.name)
            k, _, fld = base.partition(".")
            if key is not None and k != key:
                yield key, members
                members = {}
            key = k
            f = tar.extractfile(ti)
            members[fld] = f.read() if f else b""
        if key is not None:
            yield key, members


def read_shard(path: str, decode_rgb: bool = False) -> Iterator[Episode]:
    for key, members in iter_samples(path):
        yield sample_to_episode(key, members, decode_rgb)


# ----------------------------------------------------------------------------- training view
def training_chunk(ep: Episode, t: int, h: int = CHUNK_HORIZON) -> tuple[np.ndarray, np.ndarray]:
    """(state at t in camera frame c_t (48,), relative action chunk (h, 48)) per DESIGN.md section 3.

    The chunk is ``action[t:t+h]``: the next states of a human episode (``action[t] = state[t+1]``),
    the commanded targets of a robot episode. Steps past the episode end repeat the last action.
    """
    idx = np.minimum(np.arange(t, t + h), len(ep) - 1)
    Tc = ep.T_c_w[t]
    s_t = change_frame(ep.state[t], Tc)
    fut = change_frame(ep.action[idx], Tc)
    return s_t, to_relative(s_t, fut)
