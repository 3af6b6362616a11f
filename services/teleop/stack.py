"""The whole robot stack in one process: simulator, operator, arbiter, controller, recorder.

The same library cores the services wrap, called directly in one 100 Hz loop on simulated time,
so demonstrations and evaluations run faster than real time through the identical control path
(DESIGN.md section 2). One tick:

1. the operator (scripted, replayed, ...) samples its devices -> ``TrackerPose`` / ``GloveState`` /
   ``PedalEvent`` messages, schema-validated like on the bus -> arbiter;
2. the arbiter decides who drives and produces camera-frame wrist targets and hand targets
   (from the operator through the relative mapping, or from policy chunks on the RTC schedule);
3. the controller turns them into 26 joint targets (IK at 100 Hz, hands at 80 Hz);
4. the simulator steps 10 ms; at 30 Hz the recorder stores a frame (both cameras, depth, states,
   commands, joints, the intervention flag).

Entry points: :meth:`RobotStack.run_episode` (one attempt, returns an :class:`EpisodeResult`)
and :func:`collect` (scripted demonstrations, many seeds).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from services.controller.calibration import HandEyeCalibration
from services.controller.core import Controller, ControllerConfig
from services.teleop.arbiter import Arbiter, ArbiterConfig, Mode, PolicyDriver, RobotView
from services.teleop.perturb import PerturbConfig, WristPerturbation
from services.teleop.scripted.operator import InterventionPlan, OperatorSignals, ScriptedOperator
from shared.geometry import transform_to_pose
from shared.layout import change_frame, state_vector
from shared.schemas import GloveState, PedalEvent, TrackerPose

SIDES = ("left", "right")
CONTROL_DT = 0.01
RECORD_HZ = 30.0


@dataclass
class EpisodeResult:
    task: str
    seed: int
    success: bool
    reason: str  #: success | failure | timeout | gave_up
    sim_time: float
    wall_time: float
    ticks: int
    frames: int
    interventions: list[tuple[int, int]] = field(default_factory=list)
    instruction: str = ""
    episode: Any = None  #: the recorded episode (services.teleop.recorder.RobotEpisode) if recording
    status: dict[str, Any] = field(default_factory=dict)


class Operator(Protocol):
    """What the stack needs of an operator source (scripted, replay, keyboard, UDP device)."""

    def begin(self, driving: bool) -> None: ...

    def step(self, t: float, robot_wrist_cam: dict[str, np.ndarray], robot_hand_q: dict[str, np.ndarray]) -> OperatorSignals: ...

    def on_engage(self, T_R_cam: dict[str, np.ndarray], T_H: dict[str, np.ndarray]) -> None: ...

    @property
    def finished(self) -> bool: ...


class RobotStack:
    """Simulator + controller + arbiter (+ recorder) in one process; see the module docstring."""

    def __init__(
        self,
        *,
        image_size: tuple[int, int] | None = (320, 240),
        cameras: tuple[str, ...] = ("head", "chest"),
        depth: bool = True,
        controller: ControllerConfig | None = None,
        arbiter: ArbiterConfig | None = None,
        policy: PolicyDriver | None = None,
    ) -> None:
        from services.simulator.core import Simulator

        self.sim = Simulator(image_size=image_size, cameras=cameras, depth=depth, control_dt=CONTROL_DT)
        self.controller = Controller(HandEyeCalibration.factory(), controller)
        self.arbiter = Arbiter(arbiter, policy)
        self.arbiter.clock_ns = lambda: int(round(self.sim.time * 1e9))  # in-process frames carry simulated time
        self.T_c_w = np.eye(4)
        self.seq = 0
        #: the wrist offsets (camera frame, m) a perturbation added to the last targets; the robot view
        #: reports the commanded wrists without them, so the recorder stores the operator's command
        self._offsets: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------ robot view
    def robot_view(self) -> RobotView:
        c = self.controller
        wrists = {s: c.commanded_wrist(s) for s in SIDES}
        for s, off in self._offsets.items():
            wrists[s] = wrists[s].copy()
            wrists[s][:3, 3] -= off
        hand_q = {s: c.hand_joints(s) for s in SIDES}

        def command_state() -> np.ndarray:
            tips = {s: c.retargeter.fk.tips(s, hand_q[s]) for s in SIDES}
            return state_vector(wrists["left"], tips["left"], wrists["right"], tips["right"])

        return RobotView(wrists, hand_q, command_state, lambda: change_frame(self.sim.hand_state(), self.T_c_w))

    def _feed(self, sig: OperatorSignals, stamp_ns: int) -> None:
        """Operator signals -> schema-validated messages -> arbiter (as the bus would deliver them)."""
        a, t = self.arbiter, sig.t
        for s, T in sig.tracker.items():
            self.seq += 1
            try:
                p, q = transform_to_pose(T)
                msg = TrackerPose(stamp_ns=stamp_ns, seq=self.seq, side=s, position=p, quat_wxyz=q)
            except Exception:  # noqa: BLE001 - NaN or a broken rotation: the codec would drop it
                a.rejects["tracker_schema"] += 1
                continue
            a.on_message(msg, t)
        for s, g in sig.glove.items():
            try:
                msg = GloveState(stamp_ns=stamp_ns, seq=self.seq, side=s, angles=g)
            except Exception:  # noqa: BLE001
                a.rejects["glove_schema"] += 1
                continue
            a.on_message(msg, t)
        for pressed in sig.pedal:
            a.on_message(PedalEvent(stamp_ns=stamp_ns, pressed=pressed), t)

    # ------------------------------------------------------------------ episodes
    def reset(self, task: str, seed: int, instruction_level: int | None = None) -> None:
        self.sim.reset(task, seed, instruction_level=instruction_level)
        _, self.T_c_w = self.sim.camera_calibration("head")
        self.controller.calibration = HandEyeCalibration.from_extrinsics(self.T_c_w)
        self.controller.reset(self.sim.joint_state().position, 0.0)

    def run_episode(
        self,
        task: str,
        seed: int,
        *,
        driver: str = "teleop",
        operator: Any | None = None,
        plan: InterventionPlan | None = None,
        recorder: Any | None = None,
        max_time: float | None = None,
        give_up_after: float = 1.5,
        instruction_level: int | None = None,
        on_tick: Callable[["RobotStack", Any], None] | None = None,
        stop_on_success: bool = True,
        perturb: PerturbConfig | None = None,
        approach: str = "hover",
    ) -> EpisodeResult:
        """One task attempt. ``driver='teleop'``: the operator drives from the start; ``'policy'``:
        the arbiter's policy drives and the operator watches (intervening per ``plan``).

        ``perturb`` (DART, :mod:`services.teleop.perturb`): while the operator drives, the wrist
        targets sent to the controller carry a smooth random offset and the recorded command does not.
        ``approach``: the scripted operator's way onto a grasp or a press when ``operator`` is None
        (:class:`services.teleop.scripted.expert.Style`).
        """
        wall0 = time.perf_counter()
        self.reset(task, seed, instruction_level)
        self._offsets = {}
        noise = WristPerturbation(perturb, seed, task) if perturb is not None and perturb.sigma_m > 0 else None
        sim, ctrl, arb = self.sim, self.controller, self.arbiter
        if operator is None:
            operator = ScriptedOperator(sim, seed, dt=CONTROL_DT, plan=plan, approach=approach)
        arb.on_engage = operator.on_engage
        view = self.robot_view()
        mode = Mode.TELEOP if driver == "teleop" else Mode.POLICY
        arb.start(mode, 0.0, view)
        operator.begin(driving=mode == Mode.TELEOP)
        limit = sim.task_state().time_limit if max_time is None else max_time
        if recorder is not None:
            recorder.begin(self, task, seed, driver)
        policy = arb.policy
        if policy is not None and hasattr(policy, "set_instruction"):
            policy.set_instruction(sim.instruction)
        next_frame = 0.0
        ticks = frames = 0
        finished_at: float | None = None
        reason = "timeout"
        success = False
        while True:
            t = sim.time
            if t >= limit - 1e-6:
                break
            view = self.robot_view()
            wrists = {s: view.wrist(s) for s in SIDES}
            sig = operator.step(t, wrists, view.hand_q)
            self._feed(sig, int(t * 1e9))
            record_now = t + 1e-9 >= next_frame
            frames_rgb = None
            if record_now and (recorder is not None or (policy is not None and hasattr(policy, "observe"))):
                frames_rgb = sim.render() if sim.image_size is not None else {}
                if policy is not None and hasattr(policy, "observe"):
                    policy.observe(frames_rgb, t)
            out = arb.tick(t, view)
            disturb = noise is not None and arb.mode == Mode.TELEOP
            for s, T in out.wrist.items():
                if disturb:
                    off = noise.offset(s, t)
                    T = T.copy()
                    T[:3, 3] += off
                    self._offsets[s] = off
                elif s in self._offsets:
                    del self._offsets[s]
                ctrl.set_wrist_target(s, T, t)
            for s, h in out.hand.items():
                if h.joints is not None:
                    ctrl.set_hand_joints(s, h.joints, t)
                elif h.fingertips is not None:
                    ctrl.set_hand_fingertips(s, h.fingertips, t)
            cmd = ctrl.tick(t)
            if record_now:
                next_frame += 1.0 / RECORD_HZ
                if recorder is not None:
                    recorder.add(self, t, frames_rgb, view, cmd, out)
                frames += 1
            res = sim.step(cmd)
            ticks += 1
            if on_tick is not None:
                on_tick(self, out)
            if res.success:
                success, reason = True, "success"
                if stop_on_success:
                    break
            if res.failure:
                reason = "failure"
                break
            if operator.finished and arb.mode in (Mode.TELEOP, Mode.INTERVENTION) and not success:
                finished_at = t if finished_at is None else finished_at
                if t - finished_at >= give_up_after:
                    reason = "gave_up"
                    break
        ts = sim.task_state()
        result = EpisodeResult(task, seed, success, reason, float(sim.time), time.perf_counter() - wall0, ticks, frames,
                               list(arb.intervention_steps), sim.instruction,
                               status={"arbiter": arb.status(), "controller": ctrl.status(), "progress": ts.progress,
                                       **({"perturbation_sigma_m": perturb.sigma_m, "perturbation_max_m": noise.max_norm}
                                          if noise is not None else {}),
                                       **({"approach": operator.expert.style.approach}
                                          if hasattr(operator, "expert") else {})})
        if recorder is not None:
            result.episode = recorder.end(self, result)
        arb.stop()
        self._offsets = {}
        return result

