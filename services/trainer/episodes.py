"""Episodes in WebDataset shards: an index per shard, episode reads by offset, sample assembly at t.

Why an index: the trainer streams shards sequentially (as WebDataset intends), but a resumable
stream must reopen a shard at an episode boundary, and a checkpointed shuffle buffer is stored as
*references* (shard, episode, t) that are read back by offset on resume. Scanning a shard's tar
headers once gives every member's byte range, the frame count of every episode (from meta.json,
for the mixture weights) and, as a side effect, finds corrupt shards before training starts.

Episode members are those of :mod:`services.curation.episode_format` (imported through its public
names). Cameras: ``rgb.mp4`` / ``intrinsics[_t].npy`` / ``t_c_w.npy`` are the head camera; another
camera ``cam`` of the model config (the robot's chest camera) is read from the recorder's members
``<cam>_rgb.mp4``, ``<cam>_intrinsics.npy`` (or ``<cam>_intrinsics_t.npy``) and, for its world-model
target, ``<cam>_t_c_w.npy`` (services/teleop/recorder.py). DAgger data marks correction frames in
``intervention.npy`` ((T,) bool), as the recorder does.

A raw training sample at time t (the dict :class:`EgoSteerTransform` consumes):
``images`` history frames :func:`history_indices` (k at 1 FPS, clamped at the start),
``state_history`` world-frame states at those frames, ``T_cam_ref = T_c_w[t]`` (the transform puts
states into the current camera frame and makes the chunk relative), ``actions = action[t:t+h]``
(absolute; steps past the end repeat the last with ``action_mask`` False), the future frame
``t+h-1`` and ``camera_motion = T_c_w[t] inv(T_c_w[t+h-1])`` for the world model, ``delay``, and the
recorder's ``act_point[t]`` where the episode has ``act_point.npy`` (the policy's pointer label).
Frames are resized here to the model resolution, with intrinsics rescaled to match, so the shuffle
buffer holds model-sized images rather than raw video frames.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tarfile
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.curation.episode_format import Episode, decode_mp4, sample_to_episode

log = logging.getLogger("egosteer.trainer.data")

INDEX_VERSION = 3
HEAD = "head"
REQUIRED_MEMBERS = ("meta.json", "t_c_w.npy", "state.npy", "action.npy", "hand_valid.npy", "timestamps.npy", "rgb.mp4")
NPY_MEMBERS = ("meta.json", "t_c_w.npy", "state.npy", "action.npy", "hand_valid.npy", "timestamps.npy",
               "intrinsics.npy", "intrinsics_t.npy")


class SampleError(ValueError):
    """A sample (or episode) that cannot be used; ``cause`` is what the skip counter is keyed by."""

    def __init__(self, cause: str, message: str) -> None:
        super().__init__(message)
        self.cause = cause


class WarnOnce:
    """Count skips by cause; log the first of each cause (a run never floods its log, never dies)."""

    def __init__(self, logger: logging.Logger = log) -> None:
        self.counts: Counter[str] = Counter()
        self._log = logger

    def __call__(self, cause: str, message: str) -> None:
        self.counts[cause] += 1
        if self.counts[cause] == 1:
            self._log.warning("skipped (%s): %s; further ones are only counted", cause, message)


# ---------------------------------------------------------------------- index
@dataclass
class EpisodeEntry:
    key: str
    members: dict[str, tuple[int, int]]  # field -> (data offset, size) in the tar
    num_frames: int
    anchors: int  # usable anchor frames (all but the last, or the intervention frames)
    task: str = ""  # meta.json source.task (robot and sim episodes); "" where the source names none


@dataclass
class ShardIndex:
    path: str
    size: int
    mtime_ns: int
    episodes: list[EpisodeEntry] = field(default_factory=list)
    error: str | None = None
    skipped: dict[str, int] = field(default_factory=dict)  # incomplete episodes etc.

    @property
    def frames(self) -> int:
        return sum(e.num_frames for e in self.episodes)

    @property
    def anchors(self) -> int:
        return sum(e.anchors for e in self.episodes)

    def to_json(self) -> dict[str, Any]:
        return {
            "version": INDEX_VERSION, "path": self.path, "size": self.size, "mtime_ns": self.mtime_ns,
            "error": self.error, "skipped": self.skipped,
            "episodes": [[e.key, e.num_frames, e.anchors, e.members, e.task] for e in self.episodes],
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "ShardIndex":
        eps = [EpisodeEntry(k, {f: (int(o), int(s)) for f, (o, s) in m.items()}, int(n), int(a), str(t))
               for k, n, a, m, t in d["episodes"]]
        return cls(d["path"], int(d["size"]), int(d["mtime_ns"]), eps, d.get("error"), dict(d.get("skipped") or {}))


def _read_range(f, offset: int, size: int) -> bytes:
    f.seek(offset)
    b = f.read(size)
    if len(b) != size:
        raise OSError(f"short read at {offset} ({len(b)} of {size} bytes)")
    return b


def _anchor_mask(num_frames: int, intervention: np.ndarray | None) -> np.ndarray:
    """Frames usable as the current time t: not the last (its action only repeats the state)."""
    m = np.zeros(num_frames, dtype=bool)
    m[: max(num_frames - 1, 0)] = True
    if intervention is not None:
        iv = np.asarray(intervention, dtype=bool).reshape(-1)
        if len(iv) != num_frames:
            raise ValueError(f"intervention.npy has {len(iv)} flags for {num_frames} frames")
        m &= iv
    return m


def _load_npy(b: bytes) -> np.ndarray:
    import io

    return np.load(io.BytesIO(b), allow_pickle=False)


def index_shard(path: str, segments: str = "all") -> ShardIndex:
    """Scan a shard's tar headers; any structural problem marks the whole shard as corrupt."""
    st = os.stat(path)
    idx = ShardIndex(os.path.abspath(path), st.st_size, st.st_mtime_ns)
    groups: dict[str, dict[str, tuple[int, int]]] = {}
    order: list[str] = []
    skipped: Counter[str] = Counter()
    try:
        with tarfile.open(path, "r:") as tar:
            for ti in tar:
                if not ti.isfile():
                    continue
                base = os.path.basename(ti.name)
                key, _, fld = base.partition(".")
                if not key or not fld:
                    raise ValueError(f"member {ti.name!r} has no key.field name")
                if ti.offset_data + ti.size > st.st_size:
                    raise ValueError(f"member {ti.name!r} runs past the end of the file (truncated shard)")
                if key not in groups:
                    groups[key] = {}
                    order.append(key)
                groups[key][fld] = (ti.offset_data, ti.size)
        with open(path, "rb") as f:
            for key in order:
                m = groups[key]
                lacking = [x for x in REQUIRED_MEMBERS if x not in m]
                if "intrinsics.npy" not in m and "intrinsics_t.npy" not in m:
                    lacking.append("intrinsics.npy")
                if lacking:
                    skipped["incomplete_episode"] += 1
                    continue
                meta = json.loads(_read_range(f, *m["meta.json"]))
                n = int(meta.get("num_frames") or 0)
                if n <= 0:
                    skipped["empty_episode"] += 1
                    continue
                iv = None
                if segments == "intervention":
                    if "intervention.npy" not in m:
                        skipped["no_intervention_flags"] += 1
                        continue
                    iv = _load_npy(_read_range(f, *m["intervention.npy"]))
                a = int(_anchor_mask(n, iv).sum())
                src = meta.get("source")
                task = (src.get("task") if isinstance(src, dict) else None) or ""
                idx.episodes.append(EpisodeEntry(key, m, n, a, str(task)))
    except Exception as e:  # noqa: BLE001 - tarfile, json and numpy raise many types for bad bytes
        idx.episodes = []
        idx.error = f"{type(e).__name__}: {e}"
    idx.skipped = dict(skipped)
    return idx


def load_index(path: str, segments: str, cache_dir: str | Path | None) -> ShardIndex:
    """:func:`index_shard` with a JSON cache keyed by path, size, mtime and segment mode."""
    if cache_dir is None:
        return index_shard(path, segments)
    st = os.stat(path)
    h = hashlib.sha1(f"{os.path.abspath(path)}|{st.st_size}|{st.st_mtime_ns}|{segments}|{INDEX_VERSION}".encode()).hexdigest()
    cp = Path(cache_dir) / f"{h[:20]}.json"
    if cp.is_file():
        try:
            return ShardIndex.from_json(json.loads(cp.read_text()))
        except (ValueError, KeyError, TypeError):
            pass
    idx = index_shard(path, segments)
    cp.parent.mkdir(parents=True, exist_ok=True)
    tmp = cp.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(idx.to_json()))
    os.replace(tmp, cp)
    return idx


# ---------------------------------------------------------------------- episodes
@dataclass
class LoadedEpisode:
    """One decoded episode: per-camera frames, intrinsics and extrinsics, plus its anchor frames."""

    ep: Episode
    frames: dict[str, np.ndarray]  # cam -> (T, H, W, 3) uint8
    K: dict[str, np.ndarray]  # cam -> (3, 3) or (T, 3, 3)
    T_c_w: dict[str, np.ndarray]  # cam -> (T, 4, 4); the head camera always
    anchors: np.ndarray  # (n,) int frame indices usable as t
    act_point: np.ndarray | None = None  # (T, 3) world points the hand should act at (recorder), or None
    _resized: dict[tuple[str, int, int, int], np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.ep)

    def resized(self, cam: str, i: int, h: int, w: int) -> np.ndarray:
        key = (cam, i, h, w)
        if key not in self._resized:
            from services.policy.model.preprocess import resize_image

            self._resized[key] = resize_image(self.frames[cam][i], h, w)
        return self._resized[key]


def read_members(path: str, entry: EpisodeEntry, fields: tuple[str, ...] | None = None) -> dict[str, bytes]:
    with open(path, "rb") as f:
        return {k: _read_range(f, o, s) for k, (o, s) in entry.members.items() if fields is None or k in fields}


def load_episode(path: str, entry: EpisodeEntry, cameras: tuple[str, ...], segments: str = "all",
                 decode: bool = True) -> LoadedEpisode:
    """Read and decode one episode; raises :class:`SampleError` with a cause for anything unusable."""
    try:
        members = read_members(path, entry, None if decode else NPY_MEMBERS + ("intervention.npy",))
        ep = sample_to_episode(entry.key, members, decode_rgb=False)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SampleError("bad_episode", f"{path}:{entry.key}: {e}") from e
    T = len(ep)
    if ep.action.shape != (T, 48) or ep.T_c_w.shape != (T, 4, 4) or ep.state.shape != (T, 48):
        raise SampleError("bad_episode", f"{path}:{entry.key}: inconsistent array shapes")
    if not np.all(np.isfinite(ep.T_c_w)):
        raise SampleError("nan_episode", f"{path}:{entry.key}: non-finite extrinsics")
    if not ep.instructions or not any(isinstance(s, str) and s.strip() for s in ep.instructions):
        raise SampleError("no_instruction", f"{path}:{entry.key}: episode has no instruction")
    iv = None
    if segments == "intervention":
        if "intervention.npy" not in members:
            raise SampleError("no_intervention_flags", f"{path}:{entry.key}")
        iv = _load_npy(members["intervention.npy"])
    try:
        anchors = np.flatnonzero(_anchor_mask(T, iv))
    except ValueError as e:
        raise SampleError("bad_episode", f"{path}:{entry.key}: {e}") from e
    frames: dict[str, np.ndarray] = {}
    K: dict[str, np.ndarray] = {HEAD: np.asarray(ep.K, np.float64)}
    Tcw: dict[str, np.ndarray] = {HEAD: ep.T_c_w}
    for cam in cameras:
        if cam == HEAD:
            continue
        kname = f"{cam}_intrinsics.npy" if f"{cam}_intrinsics.npy" in members else f"{cam}_intrinsics_t.npy"
        if f"{cam}_rgb.mp4" in members and kname in members:
            K[cam] = _load_npy(members[kname]).astype(np.float64)
            if f"{cam}_t_c_w.npy" in members:
                Tcw[cam] = _load_npy(members[f"{cam}_t_c_w.npy"]).astype(np.float64)
    if decode:
        for cam in list(K):
            name = "rgb.mp4" if cam == HEAD else f"{cam}_rgb.mp4"
            try:
                fr = decode_mp4(members[name])
            except Exception as e:  # noqa: BLE001 - PyAV raises its own error types on bad streams
                raise SampleError("bad_video", f"{path}:{entry.key}: {name} does not decode: {e}") from e
            if len(fr) != T:
                raise SampleError("bad_video", f"{path}:{entry.key}: {name} has {len(fr)} frames, episode has {T}")
            frames[cam] = fr
    act_point = None
    if "act_point.npy" in members:
        act_point = _load_npy(members["act_point.npy"]).astype(np.float64)
        if act_point.shape != (T, 3):
            raise SampleError("bad_episode", f"{path}:{entry.key}: act_point.npy is {act_point.shape}, want ({T}, 3)")
    return LoadedEpisode(ep, frames, K, Tcw, anchors, act_point)


# ---------------------------------------------------------------------- assembly
class SampleAssembler:
    """Episode + time t -> the raw sample dict of :class:`EgoSteerTransform` (model-sized frames)."""

    def __init__(self, model_cfg: Any) -> None:
        self.cfg = model_cfg
        i = model_cfg.inputs
        self.k, self.h = i.history_frames, i.chunk_horizon
        self.hw = (i.image_height, i.image_width)
        self.teacher = model_cfg.world_model.teacher_image_size
        self.with_future = bool(model_cfg.world_model.enabled)
        self.cameras = tuple(i.cameras)

    def bytes_per_sample(self, n_cams: int = 1) -> int:
        h, w = self.hw
        return n_cams * (self.k * h * w * 3 + (self.teacher**2 * 3 if self.with_future else 0)) + 2 * self.h * 48 * 8

    def assemble(self, le: LoadedEpisode, t: int, instruction: int, delay: int) -> dict[str, Any]:
        from services.policy.model.preprocess import history_indices, relative_camera_motion, scale_intrinsics

        i = self.cfg.inputs
        ep, T = le.ep, len(le)
        if not 0 <= t < T:
            raise SampleError("bad_ref", f"t={t} outside episode of {T} frames")
        hist = history_indices(t, self.k, i.history_fps, i.source_fps)
        sh = ep.state[hist]
        idx = np.arange(t, t + self.h)
        mask = idx < T
        idx = np.minimum(idx, T - 1)
        actions = ep.action[idx]
        if not (np.all(np.isfinite(sh)) and np.all(np.isfinite(actions))):
            raise SampleError("nan_sample", f"{ep.key} t={t}: non-finite state or action")
        fut = min(t + self.h - 1, T - 1)
        instr = ep.instructions[instruction % len(ep.instructions)]
        s: dict[str, Any] = {
            "images": {}, "intrinsics": {}, "state_history": sh, "T_cam_ref": le.T_c_w[HEAD][t],
            "instruction": instr, "actions": actions, "action_mask": mask, "delay": np.int64(delay),
        }
        if le.act_point is not None:
            s["act_point"] = le.act_point[t]
        ap = self.cfg.act_point
        if ap.locator and ap.locator_depth and le.ep.depth is not None and len(le.ep.depth) == T:
            s["depth"] = {HEAD: le.ep.depth[t]}  # the head camera's at frame t: a depth locator's input
        if self.with_future:
            s["future_images"], s["camera_motion"] = {}, {}
        h, w = self.hw
        for cam in self.cameras:
            if cam not in le.frames:
                continue
            fr = le.frames[cam]
            raw_hw = fr.shape[1:3]
            K = le.K[cam][t] if le.K[cam].ndim == 3 else le.K[cam]
            s["images"][cam] = np.stack([le.resized(cam, j, h, w) for j in hist])
            s["intrinsics"][cam] = scale_intrinsics(K, raw_hw, (h, w))
            if self.with_future and cam in le.T_c_w:
                Tc = le.T_c_w[cam]
                s["future_images"][cam] = le.resized(cam, fut, self.teacher, self.teacher)
                s["camera_motion"][cam] = relative_camera_motion(Tc[t], Tc[fut])
        if not s["images"]:
            raise SampleError("no_camera", f"{ep.key}: none of the model's cameras {self.cameras} in the episode")
        return s
