"""The policy's library core: observation buffers + one checkpoint -> action chunks. No bus here.

:class:`PolicyRuntime` is what the policy server wraps and what in-process evaluation calls
directly (DESIGN.md section 2: every service core runs without the bus). It keeps

- per camera, the newest frame and a history sampled every ``frame_store_period_s`` (already
  resized to the model's resolution, intrinsics rescaled to match), so the 1 FPS image history
  can be read at inference time without holding seconds of raw video;
- the 48-D states the requests carried, by control step, for the proprio history (a history frame
  with no state gets the model's learned mask token, the same token training used for dropout);
- the current instruction, validated against the checkpoint's context budget when it arrives.

:meth:`PolicyRuntime.infer` turns an :class:`~services.policy.protocol.InferenceRequest` into an
:class:`~shared.schemas.ActionChunk` or raises :class:`~services.policy.protocol.RequestError`.
Every refusal is counted by cause; nothing is built from missing, stale or malformed inputs.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from services.policy.model import InputError, LoadedCheckpoint, load_checkpoint
from services.policy.model.preprocess import resize_depth, resize_image, scale_intrinsics
from services.policy.model.flow import soft_mask_weights
from services.policy.protocol import MAX_BENCHMARK_CHUNKS, PREFIX_MODES, InferenceRequest, RequestError
from shared.layout import STATE_DIM, WRIST_POS_DIMS, state_vector, to_absolute, to_relative
from shared.schemas import ActionChunk, StageTiming

log = logging.getLogger("egosteer.policy")


@dataclass
class _Frame:
    t: float  # clock time it arrived (seconds): its age
    image: np.ndarray  # (H, W, 3) uint8 at the model's resolution
    K: np.ndarray  # intrinsics of ``image``
    stamp_ns: int  # the publisher's stamp
    scene_t: float = float("nan")  # the scene's time (sim_time where the publisher gave one, else t)

    def __post_init__(self) -> None:
        if not np.isfinite(self.scene_t):
            self.scene_t = self.t


class FrameHistory:
    """Newest frame plus frames stored at most every ``period_s`` for ``keep_s`` seconds.

    Spacing is on the scene's clock (``scene_t``): with a simulator below real time the 1 FPS
    history is 1 s of *simulated* time, as in training; a clock that goes backwards is a new episode,
    and the old scene's frames are dropped."""

    def __init__(self, keep_s: float, period_s: float) -> None:
        self.keep_s, self.period_s = keep_s, period_s
        self.latest: _Frame | None = None
        self.history: deque[_Frame] = deque()

    def add(self, f: _Frame) -> None:
        if self.latest is not None and f.scene_t + 1e-6 < self.latest.scene_t:
            self.history.clear()
        self.latest = f
        if not self.history or f.scene_t - self.history[-1].scene_t >= 0.9 * self.period_s:  # tolerate jitter
            self.history.append(f)
        while self.history and f.scene_t - self.history[0].scene_t > self.keep_s + self.period_s:
            self.history.popleft()

    def sample(self, offsets_s: list[float]) -> list[_Frame]:
        """Frames nearest to ``latest.t - offset``; before the oldest frame, the oldest (as training
        clamps history indices at the episode start)."""
        assert self.latest is not None
        pool = list(self.history) + [self.latest]
        times = np.array([f.scene_t for f in pool])
        out = []
        for off in offsets_s:
            target = self.latest.scene_t - off
            out.append(pool[int(np.argmin(np.abs(times - target)))] if off > 0 else self.latest)
        return out


class StateHistory:
    """48-D states by control step; cleared when the step goes backwards (a new episode)."""

    def __init__(self, keep_steps: int) -> None:
        self.keep_steps = keep_steps
        self.states: dict[int, np.ndarray] = {}
        self.last_step = -1

    def copy(self) -> "StateHistory":
        other = StateHistory(self.keep_steps)
        other.states, other.last_step = dict(self.states), self.last_step
        return other

    def add(self, step: int, state: np.ndarray) -> None:
        if step < self.last_step:
            self.states.clear()
        self.last_step = step
        self.states[step] = np.asarray(state, dtype=np.float64)
        for s in [s for s in self.states if s < step - self.keep_steps]:
            del self.states[s]

    def sample(self, step: int, stride: int, k: int, tol: int) -> tuple[np.ndarray, np.ndarray]:
        """(k, 48) states at steps ``step - j*stride`` (oldest first) and a (k,) validity mask."""
        out = np.zeros((k, STATE_DIM))
        valid = np.zeros(k, dtype=bool)
        steps = np.array(sorted(self.states))
        for i in range(k):
            target = max(0, step - (k - 1 - i) * stride)  # clamped at 0 like training's history
            if len(steps):
                j = int(np.argmin(np.abs(steps - target)))
                if abs(int(steps[j]) - target) <= tol:
                    out[i], valid[i] = self.states[int(steps[j])], True
        out[~valid] = self.states.get(step, out[-1])  # any finite value: masked by the model anyway
        return out, valid


def _pick_device(device: str, dtype: str) -> tuple[torch.device, torch.dtype]:
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if dtype == "auto":
        dt = torch.bfloat16 if dev.type == "cuda" else torch.float32
    else:
        dt = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}[dtype]
    return dev, dt


def checkpoint_id(directory: str | Path) -> str:
    """A short stable id of a checkpoint directory: its name plus a hash of its config and stats."""
    d = Path(directory)
    h = hashlib.sha256()
    for name in ("config.json", "norm_stats.json"):
        p = d / name
        if p.is_file():
            h.update(p.read_bytes())
    return f"{d.name}@{h.hexdigest()[:10]}"


def weights_digest(directory: str | Path) -> str | None:
    """sha256 of a checkpoint's weights (``model.safetensors``, streamed: a 2B model's 4 GB hash in
    seconds), or ``None`` where there are none. :func:`checkpoint_id` covers config and stats, not weights."""
    p = Path(directory) / "model.safetensors"
    if not p.is_file():
        return None
    h = hashlib.sha256()
    with p.open("rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


#: "guided" drops the previous plan from the target when the committed prefix is this far from it (m)
GUIDE_TOLERANCE_M = 0.02

#: served chunks in the rolling latency window of :meth:`PolicyRuntime.recent_latency`
RECENT_CHUNKS = 32


def neutral_state() -> np.ndarray:
    """Both wrists 0.5 m in front of the camera, level, fingers open (a valid 48-D state)."""
    tips = np.array([[0.03, 0.06, 0.08], [0.01, 0.0, 0.16], [0.0, 0.0, 0.17], [-0.01, 0.0, 0.16], [-0.03, 0.0, 0.14]])
    left, right = np.eye(4), np.eye(4)
    left[:3, 3], right[:3, 3] = (-0.15, 0.1, 0.5), (0.15, 0.1, 0.5)
    return state_vector(left, tips, right, tips)


class PolicyRuntime:
    def __init__(
        self,
        checkpoint: str | Path | LoadedCheckpoint,
        *,
        robot_id: str = "sim0",
        device: str = "auto",
        dtype: str = "auto",
        num_steps: int | None = None,
        max_frame_age_s: float = 0.5,
        frame_store_period_s: float = 0.1,
        state_tolerance_steps: int = 4,
        clock: Callable[[], float] = time.monotonic,
        seed: int = 0,
        model_id: str | None = None,
        prefix_mode: str = "rtc",
        noise_scale: float | None = None,
        condition_steps: int | None = None,
    ) -> None:
        if prefix_mode not in PREFIX_MODES:
            raise ValueError(f"prefix_mode must be one of {PREFIX_MODES}, got {prefix_mode!r}")
        if condition_steps is not None and condition_steps < 0:
            raise ValueError(f"condition_steps must be >= 0 (or None: all committed steps), got {condition_steps}")
        #: with "rtc": the chunk is conditioned on at most this many of the committed steps (the
        #: first ones); the rest of the committed prefix is pasted as in "naive". None: all of them.
        #: Why: conditioned on its whole committed plan the button hand stalls above the button (3/20),
        #: unconditioned it presses (9/20) but the laptop and the box lose their commitment (session 19)
        self.condition_steps = condition_steps
        #: "rtc": the chunk is sampled conditioned on the committed prefix (training-time RTC);
        #: "naive": sampled unconditioned and the prefix pasted over its first steps (the no-RTC
        #: baseline of the ablation: any delay is accepted, the seam shows up as boundary jerk);
        #: "guided": sampled unconditioned but guided toward the committed prefix and the rest of this
        #: runtime's previous plan with decaying weights (inference-time RTC, Black et al. 2025), the
        #: prefix then pasted. Why: conditioned, the chunk continues its own earlier plan (the button
        #: hand stalls); naive, the chunks lose their commitment from one to the next (the box, the lid)
        self.prefix_mode = prefix_mode
        #: (start step, absolute camera-frame plan (h, 48), instruction) of the last chunk, for "guided"
        self._plan: tuple[int, np.ndarray, str] | None = None
        # the locator's last point and its instruction (act_point.locator_track_px): the next frame's track
        self._track: tuple[str, tuple[float, float]] | None = None
        self.device, self.dtype = _pick_device(device, dtype)
        if isinstance(checkpoint, LoadedCheckpoint):
            ck = checkpoint
            ck.model.to(self.device, self.dtype).eval()
            self.model_id = model_id or ck.config.name
        else:
            ck = load_checkpoint(checkpoint, device=self.device, dtype=self.dtype)
            self.model_id = model_id or checkpoint_id(checkpoint)
        self.ck = ck
        self.model, self.transform, self.config = ck.model, ck.transform, ck.config
        i = self.config.inputs
        self.robot_id = robot_id
        self.cameras = tuple(i.cameras)
        self.required_camera = self.cameras[0]
        self.max_delay = self.config.flow.train_max_delay
        self.num_steps = num_steps or self.config.flow.num_inference_steps
        self.noise_scale = self.config.flow.noise_scale(noise_scale)  # refused here, before serving
        self.max_frame_age_s = max_frame_age_s
        self.state_tolerance_steps = state_tolerance_steps
        self.clock = clock
        window = (i.history_frames - 1) / i.history_fps
        self.frames = {c: FrameHistory(window, frame_store_period_s) for c in self.cameras}
        #: the newest head depth image (clock time, (H, W) float32 m at the model's resolution), read by
        #: a locator with a depth input (act_point.locator_depth); other checkpoints ignore depth frames
        self.wants_depth = bool(self.config.act_point.locator and self.config.act_point.locator_depth)
        self._depth: tuple[float, np.ndarray] | None = None
        self.history_offsets = [(i.history_frames - 1 - j) / i.history_fps for j in range(i.history_frames)]
        self.state_stride = int(round(i.source_fps / i.history_fps))
        self.states = StateHistory(keep_steps=self.state_stride * i.history_frames + 8)
        self.instruction: str | None = None
        self.rejects: Counter[str] = Counter()
        self.counts: Counter[str] = Counter()
        self.timing_sum: Counter[str] = Counter()
        self.last_timing: dict[str, float] = {}
        self._chunk_id = 0
        self._recent_total_ms: deque[float] = deque(maxlen=RECENT_CHUNKS)
        self._lock = threading.Lock()
        self._infer_lock = threading.Lock()
        self._gen = torch.Generator(device=self.device).manual_seed(seed)

    # ------------------------------------------------------------------ inputs
    def reject(self, cause: str, msg: str) -> RequestError:
        self.rejects[cause] += 1
        return RequestError(cause, msg)

    def observe_frame(
        self,
        camera: str,
        image: np.ndarray,
        K: np.ndarray,
        *,
        t: float | None = None,
        stamp_ns: int = 0,
        encoding: str = "rgb8",
        scene_time: float | None = None,
    ) -> bool:
        """Store one camera frame; False (counted) if it cannot be model input. Cheap: one resize.
        ``scene_time`` (the simulator's ``sim_time``) spaces the image history where given."""
        if camera not in self.frames:
            self.counts["frames_ignored"] += 1
            return False
        img = np.asarray(image)
        if encoding not in ("rgb8", "bgr8") or img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            self.rejects["bad_frame"] += 1
            return False
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            self.rejects["bad_frame"] += 1
            return False
        if encoding == "bgr8":
            img = img[..., ::-1]
        i = self.config.inputs
        small = np.ascontiguousarray(resize_image(img, i.image_height, i.image_width))
        if small is img or small.base is img:  # already the right size: own a copy past the callback
            small = small.copy()
        f = _Frame(
            t=self.clock() if t is None else float(t),
            image=small,
            K=scale_intrinsics(K, img.shape[:2], (i.image_height, i.image_width)),
            stamp_ns=int(stamp_ns),
            scene_t=float("nan") if scene_time is None else float(scene_time),
        )
        with self._lock:
            self.frames[camera].add(f)
        self.counts["frames"] += 1
        return True

    def observe_depth(self, camera: str, depth: np.ndarray, *, t: float | None = None, encoding: str = "depth32f") -> bool:
        """Store the head camera's newest depth image (``depth32f`` metres or ``depth16mm`` millimetres);
        False (counted) if this checkpoint reads no depth or the image cannot be read. Cheap: one resize."""
        if not self.wants_depth or camera != "head":
            self.counts["depth_ignored"] += 1
            return False
        d = np.asarray(depth)
        if encoding == "depth16mm" and d.dtype == np.uint16:
            d = d.astype(np.float32) / 1000.0
        elif encoding != "depth32f" or d.dtype != np.float32:
            self.rejects["bad_depth"] += 1
            return False
        i = self.config.inputs
        try:
            small = resize_depth(d, i.image_height, i.image_width)
        except InputError:
            self.rejects["bad_depth"] += 1
            return False
        with self._lock:  # resize_depth returns a new array: the caller's buffer is not kept
            self._depth = (self.clock() if t is None else float(t), small)
        self.counts["depth_frames"] += 1
        return True

    def set_instruction(self, text: str) -> None:
        """Validate and set the instruction; a bad one is refused *and clears* the current one, so
        the robot never keeps acting on a task the user tried to replace."""
        try:
            self.transform.encode_instruction(text)
        except InputError as e:
            with self._lock:
                self.instruction = None
            raise self.reject("bad_instruction", str(e)) from None
        with self._lock:
            self.instruction = text.strip()

    def reset(self, seed: int | None = None) -> None:
        """Forget frames, states and the instruction (a new episode or a new robot session). With
        ``seed``, restart the initial-noise stream too, so that an episode's chunks depend on its seed
        and not on the episodes sampled before it (an evaluation split across processes counts alike)."""
        if seed is not None:
            self._gen.manual_seed(int(seed))
        with self._lock:
            for c in self.frames:
                self.frames[c] = FrameHistory(self.frames[c].keep_s, self.frames[c].period_s)
            self.states = StateHistory(self.states.keep_steps)
            self.instruction = None
            self._plan = None
            self._track = None
            self._depth = None

    def check_request(self, req: InferenceRequest) -> None:
        """The cheap checks a server runs in its callback before queueing a request."""
        if req.robot_id != self.robot_id:
            raise self.reject("unknown_robot", f"this server serves robot {self.robot_id!r}, not {req.robot_id!r}")
        if req.delay > self.max_delay and self.prefix_mode == "rtc":
            raise self.reject(
                "delay_too_large", f"delay {req.delay} > {self.max_delay}, the largest this checkpoint was trained for"
            )
        if req.instruction is None and self.instruction is None:
            raise self.reject("no_instruction", "no valid instruction yet (publish one on policy/instruction)")

    # ------------------------------------------------------------------ inference
    def _observation(self, req: InferenceRequest, record: bool = True) -> tuple[dict[str, Any], np.ndarray, int]:
        """The model's sample for ``req``; ``record=False`` leaves the state history as it was."""
        now = self.clock()
        with self._lock:
            instruction = req.instruction if req.instruction is not None else self.instruction
            history = self.states if record else self.states.copy()
            history.add(req.step, req.state)
            states, valid = history.sample(req.step, self.state_stride, len(self.history_offsets),
                                           self.state_tolerance_steps)
            images, intr = {}, {}
            stamp = 0
            for cam in self.cameras:
                fh = self.frames[cam]
                if fh.latest is None:
                    if cam == self.required_camera:
                        raise self.reject("missing_frames", f"no frame from camera {cam!r} yet")
                    continue
                age = now - fh.latest.t
                if age > self.max_frame_age_s:
                    if cam == self.required_camera:
                        raise self.reject("stale_frames", f"newest {cam!r} frame is {age:.2f}s old "
                                                          f"(limit {self.max_frame_age_s:.2f}s)")
                    self.counts[f"camera_skipped_stale/{cam}"] += 1
                    continue
                picked = fh.sample(self.history_offsets)
                images[cam] = np.stack([f.image for f in picked])
                intr[cam] = picked[-1].K
                if cam == self.required_camera:
                    stamp = picked[-1].stamp_ns
            depth = None
            if self.wants_depth:
                if self._depth is not None and now - self._depth[0] <= self.max_frame_age_s:
                    depth = {"head": self._depth[1]}
                else:  # the locator then sees nothing sensed: it still answers, from colour alone
                    self.counts["depth_missing"] += 1
        if instruction is None:
            raise self.reject("no_instruction", "no valid instruction")
        sample = {
            "images": images,
            "intrinsics": intr,
            "state_history": states,
            "T_cam_ref": np.eye(4),  # requests carry camera-frame states
            "instruction": instruction,
        }
        if depth is not None:
            sample["depth"] = depth
        return sample, valid, stamp

    def infer(self, req: InferenceRequest) -> ActionChunk:
        """One chunk for ``req``: preprocess, one backbone pass, ``num_steps`` denoising steps."""
        return self._infer(req, record=True, generator=self._gen)

    def benchmark(self, n: int = 5, instruction: str | None = None) -> dict[str, Any]:
        """Time ``n`` chunks on the newest frames, as :meth:`infer` computes them, under whatever
        load the machine has now. Nothing an episode sees changes: not the state history, the
        noise stream, the chunk ids or the counters. Why: a sim-clocked stack slows its simulator
        until the policy's 4-step deadline holds (``egosteer demo``), and needs this number first.

        The state is the newest one a request carried, else a neutral pose (both wrists 0.5 m in
        front of the camera): the compute does not depend on it. Raises :class:`RequestError` as
        :meth:`infer` does (no frames yet, stale frames, no instruction)."""
        if not 1 <= int(n) <= MAX_BENCHMARK_CHUNKS:
            raise self.reject("bad_request", f"benchmark n must be in 1..{MAX_BENCHMARK_CHUNKS}, got {n!r}")
        with self._lock:
            last = self.states.last_step
            state = self.states.states.get(last) if last >= 0 else None
        if state is None:
            state, last = neutral_state(), 0
        delay = min(4, self.max_delay)
        text = instruction if instruction is not None else (self.instruction or "benchmark the policy")
        gen = torch.Generator(device=self.device).manual_seed(0)
        totals = []
        for i in range(int(n)):
            req = InferenceRequest(robot_id=self.robot_id, step=last + i, state=state, delay=delay,
                                   prefix=np.stack([state] * delay) if delay else np.zeros((0, STATE_DIM)),
                                   instruction=text)
            chunk = self._infer(req, record=False, generator=gen)
            totals.append(float(chunk.timing.total_ms))
        q = np.percentile(totals, [50, 90])
        return {"n": len(totals), "median_ms": round(float(q[0]), 2), "p90_ms": round(float(q[1]), 2),
                "max_ms": round(max(totals), 2), "total_ms": [round(t, 2) for t in totals]}

    def recent_latency(self) -> dict[str, float | int]:
        """p50 / p90 of the total time of the last :data:`RECENT_CHUNKS` served chunks (ms)."""
        with self._lock:
            return self._recent_latency_locked()

    def _recent_latency_locked(self) -> dict[str, float | int]:
        xs = list(self._recent_total_ms)
        if not xs:
            return {"n": 0}
        q = np.percentile(xs, [50, 90])
        return {"n": len(xs), "p50_ms": round(float(q[0]), 2), "p90_ms": round(float(q[1]), 2)}

    def _infer(self, req: InferenceRequest, record: bool, generator: torch.Generator) -> ActionChunk:
        self.check_request(req)
        if req.point is not None and not self.config.act_point.enabled:
            raise self.reject("bad_request", "this checkpoint has no act point: a request's point cannot steer it")
        t0 = time.perf_counter()
        sample, valid, stamp = self._observation(req, record=record)
        try:
            item = self.transform(sample)
        except InputError as e:
            cause = "bad_instruction" if "instruction" in str(e) else "bad_request"
            raise self.reject(cause, str(e)) from None
        batch = self.transform.collate([item])
        batch["proprio_valid"] = torch.from_numpy(valid[None])
        state_t = item["state_t"]
        prefix_rel = to_relative(state_t, req.prefix) if req.delay else np.zeros((0, STATE_DIM))
        k = req.delay if self.condition_steps is None else min(req.delay, self.condition_steps)
        conditioned = bool(k) and self.prefix_mode == "rtc"
        prefix = torch.from_numpy(self.transform.normalize_prefix(req.prefix[:k], state_t))[None] if conditioned else None
        guide = self._guide(req, state_t, sample["instruction"]) if self.prefix_mode == "guided" else None
        t1 = time.perf_counter()
        with self._infer_lock:
            try:
                out = self.model.sample_actions(
                    batch, prefix=prefix, delay=k if conditioned else 0, num_steps=self.num_steps,
                    generator=generator, noise_scale=self.noise_scale,
                    point=None if req.point is None else torch.tensor([req.point], dtype=torch.float32),
                    guide=guide, point_hint=self._point_hint(sample["instruction"]),
                )
            except Exception as e:
                self.rejects["inference_error"] += 1
                log.exception("inference failed")
                raise RequestError("inference_error", f"{type(e).__name__}: {e}") from e
        rel = self.transform.norm_stats.unnormalize_action(out.actions[0].cpu().numpy().astype(np.float64))
        if conditioned:
            err = float(np.abs(rel[:k] - prefix_rel[:k]).max())
            if err > 1e-3:  # the sampler holds the prefix exactly; anything else is a bug upstream
                self.rejects["inference_error"] += 1
                raise RequestError("inference_error", f"chunk prefix deviates from the committed prefix by {err}")
        if req.delay:
            rel[: req.delay] = prefix_rel  # bit-exact on the wire (naive mode: the seam is after it)
        if not np.all(np.isfinite(rel)):
            self.rejects["inference_error"] += 1
            raise RequestError("inference_error", "non-finite actions")
        if self.prefix_mode == "guided" and record:
            self._plan = (req.step, to_absolute(state_t, rel), sample["instruction"])
        if record and req.point is None and out.point is not None:
            self._track = (sample["instruction"], (float(out.point[0, 0]), float(out.point[0, 1])))
        t2 = time.perf_counter()
        timing = {
            "preprocess_ms": (t1 - t0) * 1e3,
            "backbone_ms": out.timing_s["backbone"] * 1e3,
            "denoise_ms": out.timing_s["denoise"] * 1e3,
            "total_ms": (t2 - t0) * 1e3,
        }
        cid = 0  # a benchmark's chunk: never served, takes no chunk id
        if record:
            with self._lock:
                cid = self._chunk_id
                self._chunk_id += 1
                self.counts["chunks"] += 1
                self.timing_sum.update(timing)
                self.last_timing = timing
                self._recent_total_ms.append(timing["total_ms"])
        return ActionChunk(
            chunk_id=cid,
            start_step=req.step,
            delay=req.delay,
            horizon=self.config.inputs.chunk_horizon,
            actions=rel.astype(np.float32),
            reference_state=state_t.astype(np.float32),
            prefix=prefix_rel.astype(np.float32),
            instruction=sample["instruction"],
            model_id=self.model_id[:128],
            obs_stamp_ns=stamp,
            timing=StageTiming(**timing),
            point=tuple(float(x) for x in out.point[0].tolist()) if out.point is not None else None,
        )

    def _point_hint(self, instruction: str) -> torch.Tensor | None:
        """(1, 2) the locator's point on the previous chunk of this episode and instruction, for its
        track (``act_point.locator_track_px``); None for the first chunk, a new instruction, or off."""
        ap = self.config.act_point
        if not (ap.locator and ap.locator_track_px > 0) or self._track is None or self._track[0] != instruction:
            return None
        return torch.tensor([self._track[1]], dtype=torch.float32)

    def _guide(self, req: InferenceRequest, state_t: np.ndarray, instruction: str
               ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(normalised target (1, h, 48), weights (h,)) for a guided chunk: the committed prefix, then
        the previous plan where it still covers this chunk's steps and agrees with that prefix (same
        instruction, step ahead of it, prefix positions within ``GUIDE_TOLERANCE_M``). None: nothing
        to guide toward (no prefix and no usable plan)."""
        h = self.config.inputs.chunk_horizon
        d = req.delay
        target = np.repeat(np.asarray(state_t, np.float64)[None], h, axis=0)
        if d:
            target[:d] = req.prefix
        overlap = d
        if self._plan is not None:
            step0, plan, text = self._plan
            off = req.step - step0
            if text == instruction and 0 <= off and off + d < h:
                n = h - off  # rows of the old plan at this chunk's steps 0..n-1
                gap = np.abs(plan[off:off + d][:, WRIST_POS_DIMS] - req.prefix[:, WRIST_POS_DIMS]) if d else np.zeros(1)
                agrees = float(gap.max()) <= GUIDE_TOLERANCE_M
                if agrees:
                    target[d:n] = plan[off + d:off + n]
                    overlap = n
        if overlap == 0:
            return None
        norm = self.transform.normalize_prefix(target, state_t)
        w = soft_mask_weights(h, d, overlap)
        return torch.from_numpy(norm)[None], w

    # ------------------------------------------------------------------ status
    def status(self) -> dict[str, Any]:
        now = self.clock()
        with self._lock:
            n = max(self.counts["chunks"], 1)
            return {
                "model_id": self.model_id,
                "config": self.config.name,
                "device": str(self.device),
                "dtype": str(self.dtype).removeprefix("torch."),
                "robot_id": self.robot_id,
                "cameras": list(self.cameras),
                "max_delay": self.max_delay,
                "prefix_mode": self.prefix_mode,
                "condition_steps": self.condition_steps,
                "num_steps": self.num_steps,
                "noise_scale": self.noise_scale,
                "horizon": self.config.inputs.chunk_horizon,
                "instruction": self.instruction,
                "chunks": self.counts["chunks"],
                "counts": dict(self.counts),
                "rejects": dict(self.rejects),
                "frame_age_s": {
                    c: (round(now - f.latest.t, 3) if f.latest is not None else None) for c, f in self.frames.items()
                },
                "last_timing_ms": {k: round(v, 2) for k, v in self.last_timing.items()},
                "mean_timing_ms": {k: round(v / n, 2) for k, v in self.timing_sum.items()},
                "recent_total_ms": self._recent_latency_locked(),
            }
