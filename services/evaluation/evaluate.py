"""``egosteer eval``: seeded randomized trials per task with a checkpoint driving the robot.

In one process (the default) every trial runs the same cores as the live stack (simulator,
controller, arbiter with the RTC executor, the policy runtime) on simulated time, with inference
latency simulated as ``latency_steps`` action steps, so it is faster than real time and every count
is reproducible from (checkpoint, task, seed). A trial that crashes is recorded as an error with
its reason and the evaluation goes on (with ``--workers``, services/evaluation/parallel.py, also a
trial whose process dies).
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.evaluation.report import Trial, summarize
from shared.layout import STATE_DIM, WRIST_POS_DIMS

DEPLOY_DELAY = 4
MOVED_M = 0.03  # a look-alike displaced by more than this was handled instead of (or with) the target


class EvalError(ValueError):
    """Refused before any trial runs (unknown task, incompatible checkpoint)."""


@dataclass
class EvalConfig:
    tasks: Sequence[str]
    trials: int = 20
    seed0: int = 10_000  # evaluation seeds never overlap the default demonstration seeds (0..)
    latency_steps: int = DEPLOY_DELAY
    image_size: tuple[int, int] = (160, 120)
    instruction_level: int | None = None
    #: (instruction, seed, the task's template instructions) -> a paraphrase never seen in training
    paraphrase: Callable[[str, int, Sequence[str]], str] | None = None
    video_dir: Path | None = None
    num_steps: int | None = None
    max_time_s: float | None = None  # cut trials short (tests); default: each task's time limit
    prefix_mode: str = "rtc"  # "naive": the no-RTC baseline (unconditioned chunks, prefix pasted)
    #: with "rtc": condition each chunk on at most this many committed steps, paste the rest (None: all)
    condition_steps: int | None = None
    #: steps of each chunk the executor keeps (committed prefix + new steps); the paper deploys 12 of 32
    keep_steps: int = 12
    noise_scale: float | None = None  # initial-noise scale at inference (default: the checkpoint's)
    blend_steps: int = 0  # executor seam blending (services.teleop.rtc): new steps cross-faded from the old plan
    #: steer every chunk with the simulator's true act point instead of the policy's own (act_point
    #: checkpoints): what the policy does when its pointer is right, an upper bound on its pointing
    oracle_point: bool = False


def check_tasks(tasks: Sequence[str]) -> list[str]:
    from services.simulator.tasks import TASKS

    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise EvalError(f"unknown task(s) {unknown}; valid tasks: {', '.join(sorted(TASKS))}")
    return list(tasks)


def check_checkpoint(checkpoint: Path | str, delay: int, prefix_mode: str = "rtc") -> dict[str, Any]:
    """Refuse a checkpoint built for another action layout or not trained for the deployment delay."""
    import json

    cfg_path = Path(checkpoint) / "config.json"
    if not cfg_path.is_file():
        raise EvalError(f"{checkpoint} is not a checkpoint directory (no config.json)")
    cfg = json.loads(cfg_path.read_text())
    flat = json.dumps(cfg)
    action_dim = _find(cfg, "action_dim")
    if action_dim is not None and int(action_dim) != STATE_DIM:
        raise EvalError(f"checkpoint predicts {action_dim}-D actions; this robot's layout is {STATE_DIM}-D")
    max_delay = _find(cfg, "train_max_delay")
    if max_delay is not None and int(max_delay) < delay and prefix_mode == "rtc":
        raise EvalError(f"checkpoint was trained for delays up to {max_delay}; evaluation runs at delay {delay} "
                        "(post-train with d ~ U{0..5}, or pass --latency-steps)")
    return {"config": cfg, "bytes": len(flat)}


def _find(d: Any, key: str) -> Any:
    if isinstance(d, dict):
        if key in d:
            return d[key]
        for v in d.values():
            r = _find(v, key)
            if r is not None:
                return r
    return None


def _lookalikes(priv: dict[str, Any]) -> list[str]:
    """Objects that share the kind or the colour of a target: the ones only language can rule out."""
    roles = priv.get("roles", {})
    objs = priv.get("objects", {})
    targets = [v for k, v in roles.items() if isinstance(v, str) and v in objs and k != "receptacle"]
    out = []
    for name, o in objs.items():
        if name in roles.values():
            continue
        for t in targets:
            if o.get("kind") == objs[t].get("kind") or (o.get("color") and o.get("color") == objs[t].get("color")):
                out.append(name)
                break
    return out


def palm_to_target(world: Any, task: Any) -> float | None:
    """Distance (m) from the instructed hand's palm to the task's target body, or None (no single target).

    Its minimum over a trial tells a failure to reach the named object (grounding) apart from a reach
    that did not become a grasp, a press or a lift (control): the end-of-trial progress cannot.
    """
    if world is None or task is None:
        return None
    target = task.roles().get("target")
    if not isinstance(target, str):
        return None
    sides = ("left", "right") if task.hand not in ("left", "right") else (task.hand,)
    return min(float(np.linalg.norm(world.palm(s) - world.pos(target))) for s in sides)


def true_point(sim: Any) -> tuple[float, float] | None:
    """Normalised head-image (u, v) of where the instructed hand should act now, or None (off the image)."""
    from services.policy.model.preprocess import act_point_uv

    p = sim.act_point()
    if p is None:
        return None
    K, T = sim.camera_calibration("head")
    w, h = _image_size(sim)
    uv, ok = act_point_uv(p, T, K, (h, w))
    return (float(uv[0]), float(uv[1])) if ok else None


def true_point_camera(sim: Any) -> np.ndarray | None:
    """(3,) the act point of :func:`true_point` in the head camera's frame (m, OpenCV axes: z is its
    depth), or None: what the policy's reach back-projects from its pointer cell and depth."""
    p = sim.act_point()
    if p is None:
        return None
    T = np.asarray(sim.camera_calibration("head")[1], dtype=np.float64)
    return T[:3, :3] @ np.asarray(p, np.float64) + T[:3, 3]


def _image_size(sim: Any) -> tuple[int, int]:
    """(width, height) the simulator's cameras render at (its default when none is configured)."""
    from services.simulator.robot_mjcf import DEFAULT_IMAGE_SIZE

    return tuple(sim.image_size or DEFAULT_IMAGE_SIZE)  # type: ignore[return-value]


def pointer_error_px(sim: Any, point: Sequence[float]) -> float | None:
    """Head-image distance (px) from the policy's act point (normalised (u, v), from its chunk) to where the
    instructed hand should act now (``Simulator.act_point``), or None when that point is off the image.

    Measured when the chunk arrives, a few control steps after its frame: close enough for a point
    that moves only once the object is held.
    """
    uv = true_point(sim)
    if uv is None:
        return None
    w, h = _image_size(sim)
    return float(np.hypot((point[0] - uv[0]) * w, (point[1] - uv[1]) * h))


def right_object(priv0: dict[str, Any], priv1: dict[str, Any]) -> tuple[bool | None, list[str]]:
    looks = _lookalikes(priv0)
    if not looks:
        return None, []
    moved = [n for n in looks if np.linalg.norm(np.subtract(priv1["objects"][n]["pos"], priv0["objects"][n]["pos"])) > MOVED_M]
    return not moved, moved


def trial_items(tasks: Sequence[str], trials: int, seed0: int) -> list[tuple[str, int]]:
    """The (task, seed) of every trial in the canonical order, task by task: trial ``i`` of every task
    uses seed ``seed0 + i``, the same initial states for every checkpoint."""
    return [(task, seed0 + i) for task in tasks for i in range(trials)]


def run_trials(trial: Callable[[str, int], Trial], tasks: Sequence[str], trials: int, seed0: int,
               progress: Callable[[Trial], None] | None = None) -> tuple[list[Trial], dict[str, Any]]:
    """Every trial of :func:`trial_items`, in this process, in that order."""
    out = []
    for task, seed in trial_items(tasks, trials, seed0):
        tr = trial(task, seed)
        out.append(tr)
        if progress is not None:
            progress(tr)
    return out, summarize(out)


class ExecutionTrace:
    """What the RTC ablation measures, per trial: execution pauses and jerk at vs inside chunk seams.

    One sample per action step (30 Hz) while the policy drives: the absolute target executed and
    the id of the chunk it came from. A pause is a tick with no fresh action (the executor held);
    jerk is the third difference of the wrist-position targets (both hands), split by whether its
    4-step window spans a change of chunk.
    """

    def __init__(self) -> None:
        from services.teleop.rtc import ChunkBoundaryJerk

        self.jerk = ChunkBoundaryJerk()
        self.pauses = 0
        self.steps = 0
        self._last_step = -1
        self._last_chunk = None

    def on_tick(self, arbiter: Any, out: Any) -> None:
        from services.teleop.arbiter import Mode

        if out.mode != Mode.POLICY or out.action_step <= self._last_step:
            return
        self._last_step = out.action_step
        ex = arbiter.executor
        if ex.last_chunk_id < 0 and ex.stats.chunks == 0:
            return  # start-up: holding the start state until the first chunk
        self.steps += 1
        if not ex.last_fresh:
            self.pauses += 1
        target = arbiter._target
        if target is None:
            return
        boundary = self._last_chunk is not None and ex.last_chunk_id != self._last_chunk
        self._last_chunk = ex.last_chunk_id
        self.jerk.add(np.asarray(target)[WRIST_POS_DIMS], boundary)

    def summary(self) -> dict[str, float]:
        j = self.jerk.sums() if len(self.jerk.executed) >= 4 else {"boundary_sum": 0.0, "boundary_n": 0,
                                                                    "inside_sum": 0.0, "inside_n": 0}
        return {"steps": self.steps, "pauses": self.pauses, **j}


class Evaluator:
    """Holds one robot stack and one policy runtime across trials."""

    def __init__(self, checkpoint: Path | str, config: EvalConfig, runtime: Any | None = None):
        check_tasks(config.tasks)
        check_checkpoint(checkpoint, config.latency_steps, config.prefix_mode)
        from services.teleop.arbiter import ArbiterConfig
        from services.teleop.policy_drivers import RuntimePolicy
        from services.teleop.rtc import RtcSchedule
        from services.teleop.stack import RobotStack

        if runtime is None:
            import torch

            from services.policy.runtime import PolicyRuntime

            torch.set_num_threads(1)
            runtime = PolicyRuntime(checkpoint, device="cpu", num_steps=config.num_steps, max_frame_age_s=1.0,
                                    prefix_mode=config.prefix_mode, noise_scale=config.noise_scale,
                                    condition_steps=config.condition_steps)
        self.config = config
        self.checkpoint = Path(checkpoint)
        self._instruction = ""
        self.driver = RuntimePolicy(runtime, latency_steps=config.latency_steps)
        if config.oracle_point:
            if not runtime.config.act_point.enabled:
                raise EvalError(f"{checkpoint} has no act point (act_point.enabled): --oracle-point cannot steer it")
            self.driver.point_source = lambda: true_point(self.stack.sim)
        try:  # delay 4: the deployment schedule whatever the latency
            schedule = RtcSchedule(keep=config.keep_steps, blend=config.blend_steps)
        except ValueError as e:
            raise EvalError(f"bad execution schedule: {e}") from None
        self.stack = RobotStack(image_size=config.image_size, policy=self.driver, arbiter=ArbiterConfig(schedule=schedule))

    def trial(self, task: str, seed: int) -> Trial:
        from services.simulator.tasks import TASKS

        cfg = self.config
        category = TASKS[task].category.value
        t0 = time.perf_counter()
        frames: list[np.ndarray] = []
        state: dict[str, Any] = {}
        kind = "template"

        smooth = ExecutionTrace()

        def on_tick(stack: Any, out: Any) -> None:
            if "priv0" not in state:
                state["priv0"] = stack.sim.privileged()
            smooth.on_tick(stack.arbiter, out)
            d = palm_to_target(stack.sim.world, stack.sim.task)
            if d is not None:
                state["closest"] = min(d, state.get("closest", d))
            chunk = self.driver.last_chunk
            if chunk is not None and chunk.point is not None and chunk.chunk_id != state.get("chunk_id"):
                state["chunk_id"] = chunk.chunk_id
                err = pointer_error_px(stack.sim, chunk.point)
                if err is not None:
                    state.setdefault("pointer", []).append(err)

        try:
            # The instruction is known only after reset: peek it with a cheap reset of the same seed.
            self.stack.sim.reset(task, seed, instruction_level=cfg.instruction_level)
            instr = self.stack.sim.instruction
            if cfg.paraphrase is not None:
                seen = self.stack.sim.task.instructions().all()
                instr, kind = cfg.paraphrase(instr, seed, seen), "unseen_paraphrase"
                if instr in seen:
                    raise EvalError(f"paraphrase {instr!r} is one of the task's training instructions")
            self._instruction = instr
            # None: the stack hands the policy the task's own instruction at reset; else an override
            self.driver.instruction = instr if kind != "template" else None
            self.driver.reset(seed=seed)  # the trial's noise from its own seed, whatever ran before
            if cfg.video_dir is not None:
                orig = self.driver.observe

                def observe(fr: dict[str, Any], t: float) -> None:
                    if "head" in fr:
                        frames.append(fr["head"].rgb.copy())
                    orig(fr, t)

                self.driver.observe = observe  # type: ignore[method-assign]
            res = self.stack.run_episode(task, seed, driver="policy", instruction_level=cfg.instruction_level,
                                         on_tick=on_tick, max_time=cfg.max_time_s)
            priv1 = self.stack.sim.privileged()
            ro, moved = right_object(state.get("priv0", priv1), priv1)
            progress = float(res.status.get("progress", 0.0))
            trial = Trial(task=task, category=category, seed=seed, success=res.success,
                          progress=1.0 if res.success else progress,
                          time_to_success_s=res.sim_time if res.success else None, reason=res.reason,
                          instruction=instr, instruction_kind=kind, right_object=ro, wrong_objects_moved=moved,
                          interventions=len(res.interventions), wall_s=time.perf_counter() - t0,
                          extra={"executor": res.status.get("arbiter", {}).get("executor", {}),
                                 "execution": smooth.summary(),
                                 **({"closest_approach_m": state["closest"]} if "closest" in state else {}),
                                 **({"pointer_error_px": float(np.mean(state["pointer"])),
                                     "pointer_within_16px": float(np.mean(np.asarray(state["pointer"]) <= 16.0)),
                                     "pointer_errors_px": [round(float(e), 1) for e in state["pointer"]]}
                                    if state.get("pointer") else {})})
        except Exception as e:  # noqa: BLE001 - a crashed trial is a failed trial with its reason
            trial = Trial(task=task, category=category, seed=seed, success=False, progress=0.0, time_to_success_s=None,
                          reason="error", instruction=self._instruction, instruction_kind=kind,
                          error=f"{type(e).__name__}: {e}", wall_s=time.perf_counter() - t0,
                          extra={"traceback": traceback.format_exc(limit=5)})
        finally:
            if cfg.video_dir is not None:
                self.driver.observe = type(self.driver).observe.__get__(self.driver)  # type: ignore[method-assign]
        if cfg.video_dir is not None and frames:
            from shared.episode import encode_mp4

            cfg.video_dir.mkdir(parents=True, exist_ok=True)
            (cfg.video_dir / f"{task}_{seed}_{'ok' if trial.success else 'fail'}.mp4").write_bytes(encode_mp4(frames, 30.0))
        return trial

    def run(self, progress: Callable[[Trial], None] | None = None) -> tuple[list[Trial], dict[str, Any]]:
        return run_trials(self.trial, self.config.tasks, self.config.trials, self.config.seed0, progress)
