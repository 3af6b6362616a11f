"""The recorder as a bus service: everything of one episode -> one episode in WebDataset shards.

Consumes the cameras (``sim/camera/{head,chest}/rgb|depth``), ``sim/joint_state``,
``sim/joint_command``, ``arbiter/mode`` and ``sim/task_state``. A frame is recorded on every head
RGB frame (30 Hz), with the newest of everything else; the 48-D states come from forward kinematics
of the measured joints (:class:`~services.controller.robot_model.RobotFK`, equal to the simulator's
ground truth) and of the commanded joints.

Episodes start and end by RPC (``begin {"task", "seed", "driver", "instruction"}``, ``end
{"success", "reason"}``), which is what ``egosteer teleop collect --bus`` does, or automatically
when ``auto=true``: a new ``episode_id`` in the task state begins an episode and ``done`` ends it.
Episodes go to ``out_dir`` (``--set out_dir=...``), ``episodes_per_shard`` per shard, atomically.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.controller.calibration import HandEyeCalibration
from services.controller.robot_model import RobotFK
from services.teleop.recorder import EpisodeRecorder, RobotShardWriter
from shared import schemas
from shared.service import Service


@dataclass
class _Result:
    success: bool
    reason: str
    sim_time: float
    interventions: list = field(default_factory=list)
    status: dict = field(default_factory=dict)


class RecorderService(Service):
    name = "recorder"

    def __init__(self, node: Any, *, out_dir: str = "runs/robot", prefix: str = "bus", episodes_per_shard: int = 16,
                 auto: bool = False, keep_failures: bool = True, **options: Any) -> None:
        super().__init__(node, **options)
        self.writer = RobotShardWriter(out_dir, prefix, int(episodes_per_shard))
        self.rec = EpisodeRecorder(keep_failures=bool(keep_failures))
        self.fk = RobotFK()
        self.cal = HandEyeCalibration.factory()
        self.auto = bool(auto)
        self._lock = threading.Lock()
        self._recording = False
        self._frames: dict[str, dict[str, Any]] = {"head": {}, "chest": {}}
        self._state: schemas.JointState | None = None
        self._command: schemas.JointCommand | None = None
        self._mode = "idle"
        self._task: schemas.TaskState | None = None
        self._episode_id = ""
        self._interventions: list[list[int]] = []
        self.written = 0

    def start(self) -> None:
        t = self.node.topics
        for cam in ("head", "chest"):
            self.node.subscribe_frames(t.camera_rgb(cam), self._on_frame)
            self.node.subscribe_frames(t.camera_depth(cam), self._on_frame)
        self.node.subscribe(t.joint_state, schemas.JointState, lambda m: self._set("_state", m))
        self.node.subscribe(t.joint_command, schemas.JointCommand, lambda m: self._set("_command", m))
        self.node.subscribe(t.control_mode, schemas.ControlMode, lambda m: self._set("_mode", m.mode))
        self.node.subscribe(t.intervention, schemas.InterventionEvent, self._on_intervention)
        self.node.subscribe(t.task_state, schemas.TaskState, self._on_task)
        self.pub_event = self.node.publisher(t.episode_event, schemas.EpisodeEvent)

    def _set(self, attr: str, value: Any) -> None:
        with self._lock:
            setattr(self, attr, value)

    def _on_intervention(self, m: schemas.InterventionEvent) -> None:
        with self._lock:
            if m.kind == "start":
                self._interventions.append([m.step, -1])
            elif self._interventions:
                self._interventions[-1][1] = m.step

    def _on_task(self, m: schemas.TaskState) -> None:
        with self._lock:
            self._task = m
        if self.auto:
            if m.episode_id and m.episode_id != self._episode_id:
                if self._recording:
                    self._end(False, "superseded")
                self._begin({"task": m.task, "seed": m.seed, "driver": self._mode, "instruction": m.instruction})
                self._episode_id = m.episode_id
            elif m.done and self._recording:
                self._end(m.success, "success" if m.success else "done")

    def _on_frame(self, arr: np.ndarray, meta: schemas.CameraFrameMeta, key: str) -> None:
        kind = "depth" if meta.encoding.startswith("depth") else "rgb"
        with self._lock:
            slot = self._frames.setdefault(meta.camera, {})
            slot[kind] = (meta.seq, np.array(arr, copy=True), meta)
            if not (self._recording and meta.camera == "head" and kind == "rgb"):
                return
            if self._state is None:
                return
            cams = {}
            for cam in ("head", "chest"):
                f = self._frames.get(cam, {})
                rgb = f.get("rgb")
                depth = f.get("depth")
                T = rgb[2].T_c_w if rgb is not None and rgb[2].T_c_w is not None else np.eye(4)
                cams[cam] = (rgb[1] if rgb else None, depth[1] if depth else None, T)
                if "K" not in self.rec._meta.setdefault("K", {}) or cam not in self.rec._meta["K"]:
                    if rgb is not None:
                        self.rec._meta["K"][cam] = rgb[2].K
                        self.rec._meta["image_size"] = [rgb[2].width, rgb[2].height]
            q = self._state.position
            qt = self._command.position if self._command is not None else q
            self.rec.add_row(int(round((meta.sim_time or 0.0) * 1e9)), cams, self.fk.state(q), self.fk.state(qt), q,
                             self._state.velocity, qt, self._mode == "intervention", self._mode)

    def _begin(self, params: dict[str, Any]) -> None:
        meta = {"task": str(params.get("task", "")), "seed": int(params.get("seed", 0)),
                "driver": str(params.get("driver", "teleop")), "instruction": str(params.get("instruction", "")),
                "instructions": list(params.get("instructions", [])), "category": str(params.get("category", "")),
                "hand": str(params.get("hand", "")), "K": {}, "image_size": None}
        with self._lock:
            self.rec.begin_meta(meta)
            self._interventions = []
            self._recording = True
        self.pub_event.put(schemas.EpisodeEvent(kind="start", episode_id=self._episode_id or meta["task"],
                                                task=meta["task"], seed=meta["seed"], instruction=meta["instruction"]))

    def _end(self, success: bool, reason: str) -> dict[str, Any]:
        with self._lock:
            self._recording = False
            m = self.rec._meta
            for cam in ("head", "chest"):  # cameras that never sent a frame: identity K keeps the format valid
                m.setdefault("K", {}).setdefault(cam, np.eye(3))
            sim_time = float(self._task.sim_time) if self._task is not None else 0.0
            res = _Result(bool(success), reason, sim_time, [tuple(x) for x in self._interventions])
            ep = self.rec.end(None, res) if self.rec.frames else None
        path = ""
        if ep is not None:
            self.writer.write(ep)
            self.writer.close()
            path = self.writer.shards[-1] if self.writer.shards else ""
            self.written += 1
        self.pub_event.put(schemas.EpisodeEvent(kind="end", episode_id=self._episode_id or m.get("task", ""),
                                                task=m.get("task", ""), seed=int(m.get("seed", 0)), success=bool(success),
                                                reason=reason, num_frames=len(ep.episode) if ep else 0, path=path))
        return {"frames": len(ep.episode) if ep else 0, "path": path, "key": ep.key if ep else ""}

    def rpc_methods(self) -> dict:
        def begin(params: dict[str, Any]) -> dict[str, Any]:
            self._begin(params)
            return {"recording": True}

        def end(params: dict[str, Any]) -> dict[str, Any]:
            return self._end(bool(params.get("success", False)), str(params.get("reason", "")))

        return {"begin": begin, "end": end}

    def close(self) -> None:
        self.writer.close()

    def status_details(self) -> dict[str, Any]:
        return {"recording": self._recording, "frames": self.rec.frames, "written": self.written,
                "shards": self.writer.shards[-3:]}
