"""Export recorded robot episodes to the LeRobot dataset format v3.0 (parquet + mp4).

Written from the format's layout (lerobot 0.4's ``LeRobotDataset``), since lerobot itself does
not install beside this project's torch:

    meta/info.json                      codebase_version "v3.0", fps, features, path templates
    meta/stats.json                     per feature: min, max, mean, std, count (+ q01, q99)
    meta/tasks.parquet                  one row per task string: task_index (index: "task")
    meta/episodes/chunk-000/file-000.parquet
                                        one row per episode: episode_index, tasks, length,
                                        dataset_from_index/to_index, data/ and videos/ file indices,
                                        from/to timestamps in the video files, per-episode stats
    data/chunk-000/file-000.parquet     one row per frame: features + timestamp, frame_index,
                                        episode_index, index, task_index
    videos/<key>/chunk-000/file-000.mp4 the episodes' frames back to back (H.264 here)

Features: ``observation.images.head`` / ``.chest`` (video), ``observation.state`` (the 48-D state in
the head camera's frame, the policy's convention), ``observation.joint_position`` (26),
``action`` (the 48-D commanded target, head-camera frame), ``action.joint_target`` (26),
``intervention`` (bool per frame), ``success`` (bool per frame, the episode's outcome).
Episodes are packed ``episodes_per_file`` to a data/video file (defaults keep files well under
lerobot's 100 MB data / 500 MB video limits for 320x240 episodes).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterable
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from services.teleop.recorder import RobotEpisode
from shared import robot
from shared.layout import DIM_NAMES, change_frame

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
CAMERAS = {"head": "observation.images.head", "chest": "observation.images.chest"}


def _features(h: int, w: int, fps: float, cameras: list[str]) -> dict[str, Any]:
    feats: dict[str, Any] = {}
    for cam in cameras:
        feats[CAMERAS[cam]] = {
            "dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
            "info": {"video.height": h, "video.width": w, "video.codec": "h264", "video.pix_fmt": "yuv420p",
                     "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False},
        }
    feats.update({
        "observation.state": {"dtype": "float32", "shape": [48], "names": list(DIM_NAMES)},
        "observation.joint_position": {"dtype": "float32", "shape": [robot.NUM_JOINTS], "names": list(robot.JOINT_NAMES)},
        "action": {"dtype": "float32", "shape": [48], "names": list(DIM_NAMES)},
        "action.joint_target": {"dtype": "float32", "shape": [robot.NUM_JOINTS], "names": list(robot.JOINT_NAMES)},
        "intervention": {"dtype": "bool", "shape": [1], "names": None},
        "success": {"dtype": "bool", "shape": [1], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    })
    return feats


def _stats(x: np.ndarray) -> dict[str, Any]:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    return {"min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(), "std": x.std(0).tolist(),
            "count": [int(len(x))], "q01": np.quantile(x, 0.01, axis=0).tolist(),
            "q99": np.quantile(x, 0.99, axis=0).tolist()}


def _image_stats(frames: np.ndarray, max_frames: int = 100) -> dict[str, Any]:
    """Per-channel stats of sampled frames in [0, 1], shaped (3, 1, 1) as lerobot stores them."""
    idx = np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).astype(int)
    x = frames[idx].astype(np.float64) / 255.0  # (n, H, W, 3)
    ch = x.reshape(-1, 3)

    def c(v: np.ndarray) -> list:
        return v.reshape(3, 1, 1).tolist()

    return {"min": c(ch.min(0)), "max": c(ch.max(0)), "mean": c(ch.mean(0)), "std": c(ch.std(0)),
            "count": [int(len(idx))]}


def _merge_stats(per_episode: list[dict[str, Any]]) -> dict[str, Any]:
    """Pooled stats from per-episode stats (count-weighted mean and variance, as lerobot aggregates)."""
    counts = np.array([s["count"][0] for s in per_episode], dtype=np.float64)
    means = np.array([s["mean"] for s in per_episode], dtype=np.float64)
    stds = np.array([s["std"] for s in per_episode], dtype=np.float64)
    w = (counts / counts.sum()).reshape((-1,) + (1,) * (means.ndim - 1))
    mean = (w * means).sum(0)
    var = (w * (stds**2 + (means - mean) ** 2)).sum(0)
    out = {"min": np.min([s["min"] for s in per_episode], axis=0).tolist(),
           "max": np.max([s["max"] for s in per_episode], axis=0).tolist(),
           "mean": mean.tolist(), "std": np.sqrt(var).tolist(), "count": [int(counts.sum())]}
    if all("q01" in s for s in per_episode):  # an approximation: the count-weighted mean of quantiles
        out["q01"] = (w * np.array([s["q01"] for s in per_episode])).sum(0).tolist()
        out["q99"] = (w * np.array([s["q99"] for s in per_episode])).sum(0).tolist()
    return out


class _VideoFile:
    def __init__(self, path: Path, w: int, h: int, fps: float) -> None:
        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        self.c = av.open(str(path), mode="w", format="mp4")
        self.s = self.c.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
        self.s.width, self.s.height, self.s.pix_fmt = w - w % 2, h - h % 2, "yuv420p"
        self.s.options = {"crf": "23", "preset": "veryfast", "g": "15"}
        self.frames = 0

    def add(self, frames: np.ndarray) -> None:
        import av

        for f in frames:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(f[: self.s.height, : self.s.width]), format="rgb24")
            for p in self.s.encode(vf):
                self.c.mux(p)
            self.frames += 1

    def close(self) -> None:
        for p in self.s.encode():
            self.c.mux(p)
        self.c.close()


def export_lerobot(episodes: Iterable[RobotEpisode], root: str | Path, *, repo_id: str = "local/egosteer_sim",
                   robot_type: str = "egosteer_bimanual_sim", episodes_per_file: int = 200,
                   successful_only: bool = False, overwrite: bool = False) -> dict[str, Any]:
    """Write a LeRobot v3.0 dataset at ``root`` from robot episodes (decoded RGB needed); returns info.

    Written into ``root.tmp`` and renamed at the end, so a crash never leaves a half dataset.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(root)
    if root.exists():
        if not overwrite:
            raise FileExistsError(f"{root} exists (pass overwrite=True)")
        shutil.rmtree(root)
    tmp = root.with_name(root.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    tasks: dict[str, int] = {}
    data_rows: dict[str, list[Any]] = {}
    ep_rows: list[dict[str, Any]] = []
    ep_stats: dict[str, list[dict[str, Any]]] = {}
    videos: dict[str, _VideoFile] = {}
    file_index = 0
    global_index = 0
    fps = 30.0
    size: tuple[int, int] | None = None
    cameras: list[str] = []
    n_eps = 0

    def flush_data() -> None:
        nonlocal data_rows
        if not data_rows:
            return
        cols = {}
        for k, v in data_rows.items():
            a = np.asarray(v)
            if a.ndim == 2:
                cols[k] = pa.array(list(a), type=pa.list_(pa.from_numpy_dtype(a.dtype)))
            else:
                cols[k] = pa.array(a)
        path = tmp / DATA_PATH.format(chunk_index=file_index // CHUNKS_SIZE, file_index=file_index % CHUNKS_SIZE)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(cols), path)
        data_rows = {}

    def close_videos() -> None:
        for v in videos.values():
            v.close()
        videos.clear()

    for rep in episodes:
        if successful_only and not rep.success:
            continue
        ep = rep.episode
        rgb = {"head": ep.rgb, "chest": rep.chest_rgb}
        if ep.rgb is None:
            raise ValueError(f"episode {ep.key}: decode RGB before exporting (read with decode_rgb=True)")
        if size is None:
            fps = float(ep.fps)
            size = (int(ep.rgb.shape[2]) - int(ep.rgb.shape[2]) % 2, int(ep.rgb.shape[1]) - int(ep.rgb.shape[1]) % 2)
            cameras = [c for c in ("head", "chest") if rgb[c] is not None]
        if n_eps and n_eps % episodes_per_file == 0:
            flush_data()
            close_videos()
            file_index += 1
        T = len(ep)
        instr = ep.instructions[0] if ep.instructions else str(rep.robot.get("task", ""))
        t_idx = tasks.setdefault(instr, len(tasks))
        state_cam = np.stack([change_frame(ep.state[t], ep.T_c_w[t]) for t in range(T)]).astype(np.float32)
        cmd_cam = np.stack([change_frame(rep.command[t], ep.T_c_w[t]) for t in range(T)]).astype(np.float32)
        frame = {
            "observation.state": state_cam,
            "observation.joint_position": np.asarray(rep.joint_position, np.float32),
            "action": cmd_cam,
            "action.joint_target": np.asarray(rep.joint_target, np.float32),
            "intervention": np.asarray(rep.intervention, bool),
            "success": np.full(T, rep.success, bool),
            "timestamp": (np.arange(T) / fps).astype(np.float32),
            "frame_index": np.arange(T, dtype=np.int64),
            "episode_index": np.full(T, n_eps, np.int64),
            "index": np.arange(global_index, global_index + T, dtype=np.int64),
            "task_index": np.full(T, t_idx, np.int64),
        }
        for k, v in frame.items():
            data_rows.setdefault(k, []).extend(list(v))
        chunk, fi = file_index // CHUNKS_SIZE, file_index % CHUNKS_SIZE
        row: dict[str, Any] = {"episode_index": n_eps, "tasks": [instr], "length": T,
                               "data/chunk_index": chunk, "data/file_index": fi,
                               "dataset_from_index": global_index, "dataset_to_index": global_index + T}
        stats_ep: dict[str, dict[str, Any]] = {}
        for cam in cameras:
            key = CAMERAS[cam]
            frames = rgb[cam]
            if key not in videos:
                videos[key] = _VideoFile(tmp / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=fi),
                                         size[0], size[1], fps)
            start = videos[key].frames / fps
            videos[key].add(frames)
            row[f"videos/{key}/chunk_index"] = chunk
            row[f"videos/{key}/file_index"] = fi
            row[f"videos/{key}/from_timestamp"] = float(start)
            row[f"videos/{key}/to_timestamp"] = float(start + T / fps)
            stats_ep[key] = _image_stats(frames)
        for k, v in frame.items():
            stats_ep[k] = _stats(np.asarray(v, dtype=np.float64))
        for k, st in stats_ep.items():
            ep_stats.setdefault(k, []).append(st)
            for sk, sv in st.items():
                row[f"stats/{k}/{sk}"] = np.asarray(sv, dtype=np.float64).ravel().tolist()
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
        row["robot/key"] = ep.key
        row["robot/success"] = bool(rep.success)
        ep_rows.append(row)
        global_index += T
        n_eps += 1
    if n_eps == 0:
        shutil.rmtree(tmp)
        raise ValueError("no episodes to export")
    flush_data()
    close_videos()
    # meta/episodes
    cols = {k: [r[k] for r in ep_rows] for k in ep_rows[0]}
    path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table({k: pa.array(v) for k, v in cols.items()}), path)
    # meta/tasks.parquet, as pandas writes a frame indexed by "task"
    names = sorted(tasks, key=tasks.get)
    pandas_meta = {"index_columns": ["task"], "column_indexes": [], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0"}
    tt = pa.table({"task_index": pa.array([tasks[n] for n in names], pa.int64()), "task": pa.array(names)})
    tt = tt.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    pq.write_table(tt, tmp / "meta" / "tasks.parquet")
    # meta/stats.json
    stats = {k: _merge_stats(v) for k, v in ep_stats.items()}
    (tmp / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
    assert size is not None
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": n_eps,
        "total_frames": global_index, "total_tasks": len(tasks), "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": 100, "video_files_size_in_mb": 500, "fps": fps, "splits": {"train": f"0:{n_eps}"},
        "data_path": DATA_PATH, "video_path": VIDEO_PATH,
        "features": _features(size[1], size[0], fps, cameras),
        "egosteer": {"repo_id": repo_id, "state_frame": "head camera (OpenCV axes)",
                     "state_layout": "shared.layout (48-D: left then right hand; wrist xyz, rot6d, 5 fingertips)"},
    }
    (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    os.replace(tmp, root)
    return info
