"""The recorder's library core: one task attempt -> one episode in the unified format. No bus here.

Robot episodes are the curated episodes' format (``services.curation.episode_format``: head-camera
RGB as ``rgb.mp4``, ``intrinsics.npy``, ``t_c_w.npy``, world-frame ``state.npy`` (measured) and
``action.npy`` (the commanded 48-D target at each frame, the same numbers as ``command.npy``),
``timestamps.npy``, ``depth.npy``) plus members only a robot has, added beside them in the same
WebDataset sample rather than by changing that file:

======================  ========================================================================
member                  content
======================  ========================================================================
``chest_rgb.mp4``       chest camera video (H.264), same frames as ``rgb.mp4``
``chest_depth.npy``     (T, H, W) float16 chest depth (m, 0 = no return)
``chest_t_c_w.npy``     (T, 4, 4) chest world-to-camera extrinsics
``chest_intrinsics.npy``(3, 3) chest K
``joint_position.npy``  (T, 26) float32 measured joints, shared.robot.JOINT_NAMES order
``joint_velocity.npy``  (T, 26) float32
``joint_target.npy``    (T, 26) float32 commanded joint targets (controller output)
``command.npy``         (T, 48) float32 commanded 48-D targets in the world frame (arbiter output)
``intervention.npy``    (T,) bool: the frame belongs to a human-intervention segment
``mode.npy``            (T,) uint8: 0 idle, 1 teleop, 2 policy, 3 intervention
``robot.json``          task, seed, driver, success, reason, intervention segments, counters
``act_point.npy``       (T, 3) float32 world point where the instructed hand should act at each frame
                        (``Simulator.act_point``: handle, button, lid edge or the target's centre;
                        NaN rows where the task has no single target): the policy's pointer label
======================  ========================================================================

``meta.json`` carries the success flag too (``quality.success``), so a reader that knows only the
curated format still sees it. Frames are sampled at 30 Hz on simulated time (the stack calls
:meth:`EpisodeRecorder.add` on the first control tick at or after each 1/30 s).

Shards are written atomically (``ShardWriter``: ``.tar.tmp`` then rename), ``episodes_per_shard``
episodes per shard.
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shared import robot
from shared.geometry import invert_transform
from shared.layout import change_frame

MODE_CODES = {"idle": 0, "teleop": 1, "policy": 2, "intervention": 3}
FPS = 30.0
SOURCE = "egosteer-sim"


def _episode_format():
    # The episode format may move to shared/episode.py (with a re-export in curation); prefer it.
    try:
        from shared import episode as ef  # type: ignore[attr-defined]
    except ImportError:
        from services.curation import episode_format as ef
    return ef


def _npy(a: np.ndarray) -> bytes:
    b = io.BytesIO()
    np.save(b, a, allow_pickle=False)
    return b.getvalue()


@dataclass
class RobotEpisode:
    """One recorded attempt: the unified :class:`Episode` plus the robot-only arrays."""

    episode: Any  # services.curation.episode_format.Episode
    chest_rgb: np.ndarray | None
    chest_depth: np.ndarray | None
    chest_T_c_w: np.ndarray
    chest_K: np.ndarray
    joint_position: np.ndarray
    joint_velocity: np.ndarray
    joint_target: np.ndarray
    command: np.ndarray
    intervention: np.ndarray
    mode: np.ndarray
    robot: dict[str, Any] = field(default_factory=dict)
    act_point: np.ndarray | None = None

    @property
    def key(self) -> str:
        return self.episode.key

    @property
    def success(self) -> bool:
        return bool(self.robot.get("success", False))

    def to_sample(self) -> dict[str, bytes]:
        ef = _episode_format()
        out = ef.episode_to_sample(self.episode)
        if self.chest_rgb is not None and len(self.chest_rgb):
            out["chest_rgb.mp4"] = ef.encode_mp4(self.chest_rgb, self.episode.fps)
        if self.chest_depth is not None:
            out["chest_depth.npy"] = _npy(np.asarray(self.chest_depth, np.float16))
        out["chest_t_c_w.npy"] = _npy(np.asarray(self.chest_T_c_w, np.float64))
        out["chest_intrinsics.npy"] = _npy(np.asarray(self.chest_K, np.float64))
        out["joint_position.npy"] = _npy(np.asarray(self.joint_position, np.float32))
        out["joint_velocity.npy"] = _npy(np.asarray(self.joint_velocity, np.float32))
        out["joint_target.npy"] = _npy(np.asarray(self.joint_target, np.float32))
        out["command.npy"] = _npy(np.asarray(self.command, np.float32))
        out["intervention.npy"] = _npy(np.asarray(self.intervention, bool))
        out["mode.npy"] = _npy(np.asarray(self.mode, np.uint8))
        out["robot.json"] = json.dumps(self.robot, default=_jsonable).encode()
        if self.act_point is not None:
            out["act_point.npy"] = _npy(np.asarray(self.act_point, np.float32))
        return out

    @classmethod
    def from_sample(cls, key: str, members: dict[str, bytes], decode_rgb: bool = False) -> "RobotEpisode":
        ef = _episode_format()
        ep = ef.sample_to_episode(key, members, decode_rgb)

        def npy(name: str) -> np.ndarray | None:
            return np.load(io.BytesIO(members[name]), allow_pickle=False) if name in members else None

        chest = members.get("chest_rgb.mp4")
        return cls(
            episode=ep,
            chest_rgb=ef.decode_mp4(chest) if (decode_rgb and chest) else None,
            chest_depth=npy("chest_depth.npy"),
            chest_T_c_w=npy("chest_t_c_w.npy"),
            chest_K=npy("chest_intrinsics.npy"),
            joint_position=npy("joint_position.npy"),
            joint_velocity=npy("joint_velocity.npy"),
            joint_target=npy("joint_target.npy"),
            command=npy("command.npy"),
            intervention=npy("intervention.npy"),
            mode=npy("mode.npy"),
            robot=json.loads(members["robot.json"]) if "robot.json" in members else {},
            act_point=npy("act_point.npy"),
        )


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o)}")


class EpisodeRecorder:
    """Collects the 30 Hz frames of one attempt (the stack calls begin / add / end)."""

    def __init__(self, *, cameras: tuple[str, ...] = ("head", "chest"), depth: bool = True, keep_failures: bool = True,
                 attempt_label: str = "") -> None:
        self.cameras = cameras
        self.depth = depth
        self.keep_failures = keep_failures
        self.attempt_label = attempt_label
        self._rows: dict[str, list[Any]] = {}
        self._meta: dict[str, Any] = {}
        self.last: RobotEpisode | None = None

    def begin(self, stack: Any, task: str, seed: int, driver: str) -> None:
        """Start an attempt (in-process stack)."""
        sim = stack.sim
        info = sim.privileged()
        K = {c: sim.camera_calibration(c)[0] for c in ("head", "chest")}
        self.begin_meta({"task": task, "seed": int(seed), "driver": driver, "instruction": sim.instruction,
                         "instructions": list(info.get("instructions", [])), "category": info.get("category", ""),
                         "K": K, "image_size": list(sim.image_size) if sim.image_size else None,
                         "hand": info.get("hand", "")})

    def begin_meta(self, meta: dict[str, Any]) -> None:
        """Start an attempt from its metadata (task, seed, driver, instruction(s), K per camera, image_size)."""
        self._rows = {k: [] for k in ("t", "head_rgb", "chest_rgb", "head_depth", "chest_depth", "head_T", "chest_T",
                                      "state", "command", "q", "qd", "qt", "intervention", "mode", "act_point")}
        self._meta = dict(meta)

    def add(self, stack: Any, t: float, frames: dict[str, Any] | None, view: Any, cmd: np.ndarray, out: Any) -> None:
        """One 30 Hz frame from the in-process stack."""
        sim = stack.sim
        frames = frames or {}
        cams = {}
        for cam in ("head", "chest"):
            f = frames.get(cam)
            cams[cam] = (f.rgb, f.depth, f.T_c_w) if f is not None else (None, None, sim.camera_calibration(cam)[1])
        js = sim.joint_state()
        self.add_row(int(round(t * 1e9)), cams, sim.hand_state(),
                     change_frame(view.command_state, invert_transform(stack.T_c_w)), js.position, js.velocity, cmd,
                     bool(out.intervention), getattr(out.mode, "value", str(out.mode)), act_point=sim.act_point())

    def add_row(self, t_ns: int, cams: dict[str, tuple[Any, Any, np.ndarray]], state_world: np.ndarray,
                command_world: np.ndarray, q: np.ndarray, qd: np.ndarray, q_target: np.ndarray, intervention: bool,
                mode: str, act_point: np.ndarray | None = None) -> None:
        """One frame: ``cams[cam] = (rgb or None, depth or None, T_c_w)``; states in the world frame;
        ``act_point`` the world point the hand should act at (None: unknown, recorded as NaN)."""
        r = self._rows
        r["t"].append(int(t_ns))
        for cam in ("head", "chest"):
            rgb, depth, T = cams.get(cam, (None, None, np.eye(4)))
            r[f"{cam}_rgb"].append(rgb)
            r[f"{cam}_depth"].append(np.asarray(depth).astype(np.float16) if (self.depth and depth is not None) else None)
            r[f"{cam}_T"].append(np.asarray(T, dtype=np.float64))
        r["state"].append(np.asarray(state_world, dtype=np.float64))
        r["command"].append(np.asarray(command_world, dtype=np.float64))
        r["q"].append(np.asarray(q, dtype=np.float64))
        r["qd"].append(np.asarray(qd, dtype=np.float64))
        r["qt"].append(np.asarray(q_target, dtype=np.float64))
        r["intervention"].append(bool(intervention))
        r["mode"].append(MODE_CODES.get(mode, 0))
        r["act_point"].append(np.full(3, np.nan) if act_point is None else np.asarray(act_point, dtype=np.float64))

    @property
    def frames(self) -> int:
        return len(self._rows.get("t", []))

    def end(self, stack: Any, result: Any) -> RobotEpisode | None:
        ef = _episode_format()
        r, m = self._rows, self._meta
        T = len(r["t"])
        if T == 0 or (not result.success and not self.keep_failures):
            self.last = None
            return None
        state = np.stack(r["state"])
        # A robot's action is what the control stack was told to do at t (commanded wrists and the
        # fingertips of the commanded hand joints), as LeRobot and openpi record it; human video has
        # no command, so there action[t] = state[t+1]. The measured next state is not a usable
        # target here: a closed hand stops against the object and a pulled handle lags the wrist, so
        # replaying measured states as targets drops the grip force (replayed through the policy path,
        # 6/24 demonstrations of the six recipe tasks succeed with measured states, 19/24 with commands).
        action = np.stack(r["command"])
        head = [x for x in r["head_rgb"] if x is not None]
        chest = [x for x in r["chest_rgb"] if x is not None]
        hd = [x for x in r["head_depth"] if x is not None]
        cd = [x for x in r["chest_depth"] if x is not None]
        key = ef.make_key(m["task"], f"s{m['seed']:06d}", m["driver"], self.attempt_label)
        robot_meta = {"task": m["task"], "seed": m["seed"], "driver": m["driver"], "success": bool(result.success),
                      "reason": result.reason, "instruction": m["instruction"], "category": m["category"],
                      "hand": m["hand"], "interventions": [list(x) for x in result.interventions],
                      "intervention_frames": int(np.sum(r["intervention"])), "sim_time": result.sim_time,
                      "fps": FPS, "joint_names": list(robot.JOINT_NAMES),
                      "cameras": list(self.cameras), "status": result.status,
                      **{k: v for k, v in result.status.items() if k.startswith("perturbation_")}}
        instructions = [m["instruction"]] + [s for s in m["instructions"] if s != m["instruction"]]
        ep = ef.Episode(
            key=key, K=np.asarray(m["K"]["head"], np.float64), T_c_w=np.stack(r["head_T"]), state=state, action=action,
            hand_valid=np.ones((T, 2), bool), timestamps_ns=np.asarray(r["t"], np.int64), fps=FPS,
            instructions=instructions, instruction_source="native",
            source={"dataset": SOURCE, "task": m["task"], "seed": m["seed"], "driver": m["driver"], "robot": "sim"},
            provenance={"recorder": "services.teleop.recorder", "format": "unified+robot", "rate_hz": FPS},
            quality={"success": bool(result.success), "reason": result.reason,
                     "intervention_frames": int(np.sum(r["intervention"]))},
            rgb=np.stack(head) if len(head) == T else None,
            depth=np.stack(hd) if (self.depth and len(hd) == T) else None,
            image_size=tuple(m["image_size"]) if m["image_size"] else None,
        )
        self.last = RobotEpisode(
            episode=ep,
            chest_rgb=np.stack(chest) if len(chest) == T else None,
            chest_depth=np.stack(cd) if (self.depth and len(cd) == T) else None,
            chest_T_c_w=np.stack(r["chest_T"]), chest_K=np.asarray(m["K"]["chest"], np.float64),
            joint_position=np.stack(r["q"]), joint_velocity=np.stack(r["qd"]), joint_target=np.stack(r["qt"]),
            command=np.stack(r["command"]), intervention=np.asarray(r["intervention"], bool),
            mode=np.asarray(r["mode"], np.uint8), robot=robot_meta,
            act_point=np.stack(r["act_point"]) if any(np.isfinite(p).all() for p in r["act_point"]) else None,
        )
        return self.last


class RobotShardWriter:
    """Episodes into ``{out_dir}/{prefix}-{n:05d}.tar``, ``episodes_per_shard`` per shard, atomically."""

    def __init__(self, out_dir: str | Path, prefix: str = "robot", episodes_per_shard: int = 32) -> None:
        self.out_dir = Path(out_dir)
        self.prefix = prefix
        self.per_shard = max(1, int(episodes_per_shard))
        self.shards: list[str] = []
        self._writer: Any = None
        self._count = 0
        self._index = 0
        os.makedirs(self.out_dir, exist_ok=True)
        while (self.out_dir / f"{prefix}-{self._index:05d}.tar").exists():  # never overwrite earlier runs
            self._index += 1

    def write(self, ep: RobotEpisode) -> None:
        ef = _episode_format()
        if self._writer is None:
            path = str(self.out_dir / f"{self.prefix}-{self._index:05d}.tar")
            self._writer = ef.ShardWriter(path)
            self._index += 1
        self._writer.write_sample(ep.key, ep.to_sample())
        self._count += 1
        if self._count >= self.per_shard:
            self.close()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self.shards.append(self._writer.path)
            self._writer = None
            self._count = 0

    def abort(self) -> None:
        if self._writer is not None:
            self._writer.abort()
            self._writer = None

    def __enter__(self) -> "RobotShardWriter":
        return self

    def __exit__(self, exc_type: Any, *_: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def read_robot_shard(path: str | Path, decode_rgb: bool = False) -> list[RobotEpisode]:
    ef = _episode_format()
    return [RobotEpisode.from_sample(k, m, decode_rgb) for k, m in ef.iter_samples(str(path))]
