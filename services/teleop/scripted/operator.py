"""The scripted operator: an :class:`Expert`'s intentions as the signals of a person's devices.

Per tick it produces what a glove-and-tracker rig would: two wrist tracker poses in the
tracker's own world frame (100 Hz), two sets of six glove angles in the glove's raw units (80 Hz),
and foot-pedal presses. These go through the glove bridge / arbiter / controller exactly like a
human operator's, so scripted demonstrations exercise the whole teleoperation path.

How a person maps intention to motion under the relative motion mapping: once the arbiter has
engaged (recorded the robot's wrist ``T_R0`` and the operator's ``T_H0``), the robot's target is
``T_R0 inv(T_H0) T_H``; to put the robot's wrist at ``W`` the operator holds their hand at
``T_H = M W`` with ``M = T_H0 inv(T_R0)``. The arbiter tells the in-process operator the anchor
(``on_engage``), as a person sees where the robot is when they press the pedal. Before that, the
operator's hands mimic the robot's (the paper's "simply mimicking the robot's motion"), in a
tracker frame that is an arbitrary rigid transform of the robot's camera frame.

Glove angles are the inverse of the glove calibration applied to the expert's hand wish, plus a
little sensor noise; tracker poses carry a slight tremor (an AR(1) process, ~0.1 s correlation).

When a policy drives (DAgger data collection, issue 8) the operator watches: an
:class:`InterventionPlan` decides when to press the pedal (the task's progress stalls, or at given
times), the expert re-plans from the current world and drives, and it hands back after a while or
at the end.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.controller.hand import GloveCalibration, GloveMapper
from services.teleop.scripted.expert import SIDES, Expert, Style
from shared.geometry import axis_angle_to_matrix, invert_transform, make_transform


@dataclass
class OperatorSignals:
    """One tick of device output: poses and angles present only when the device sampled."""

    t: float
    tracker: dict[str, np.ndarray] = field(default_factory=dict)  #: side -> 4x4 in the tracker frame
    glove: dict[str, np.ndarray] = field(default_factory=dict)  #: side -> 6 raw glove angles
    pedal: list[bool] = field(default_factory=list)  #: pressed (True) / released (False) events


@dataclass
class InterventionPlan:
    """When a watching operator takes over from the policy, and when they hand back.

    ``at``: press at these episode times (s); ``on_stall``: press when the task's progress has not
    improved by ``stall_delta`` for ``stall_s`` seconds; ``handback_after``: seconds of correction
    before handing back (None: keep driving to the end of the episode).
    """

    at: tuple[float, ...] = ()
    on_stall: bool = False
    stall_s: float = 3.0
    stall_delta: float = 0.02
    handback_after: float | None = None
    max_interventions: int = 3


class ScriptedOperator:
    """A person at the teleoperation rig, played by a privileged expert."""

    def __init__(self, sim: Any, seed: int, *, dt: float = 0.01, glove: GloveCalibration | None = None,
                 glove_hz: float = 80.0, style: Style | None = None, plan: InterventionPlan | None = None,
                 retries: int = 2, retry_min_time: float = 6.0, approach: str = "hover") -> None:
        self.sim = sim
        self.dt = dt
        self.rng = np.random.default_rng([int(seed), 0x0BE7A7])
        self.expert = Expert(sim, self.rng, dt, style, approach=approach)
        self.T_c_w = np.asarray(sim.camera_calibration("head")[1], dtype=np.float64)
        self.glove = GloveMapper(glove)
        self.glove_period = 1.0 / glove_hz
        self.plan = plan
        # The tracker frame: where the rig's base stations put the origin. A fixed, arbitrary rigid
        # transform of the camera frame (1.2 m away, turned 90 deg), plus a per-operator offset of the
        # hand relative to the robot's wrist (people do not hold their hands exactly like the robot).
        yaw = float(self.rng.uniform(-0.3, 0.3))
        R = axis_angle_to_matrix([0.0, 0.0, 1.0], np.pi / 2 + yaw) @ axis_angle_to_matrix([1.0, 0.0, 0.0], -np.pi / 2)
        self.T_trk_cam = make_transform(R, np.array([1.2, 0.3, 1.0]) + self.rng.normal(0, 0.05, 3))
        self.M = {s: self.T_trk_cam.copy() for s in SIDES}
        self.engaged = False
        self.driving = False  # True while the operator (not the policy) is meant to drive
        self._next_glove = 0.0
        self._tremor = {s: np.zeros(3) for s in SIDES}
        self._glove_noise = {s: np.zeros(6) for s in SIDES}
        self._presses: list[bool] = []
        self._progress_best = -1.0
        self._progress_t = 0.0
        self._intervened_at: float | None = None
        self.interventions = 0
        self._at = list(plan.at) if plan else []
        #: a person whose attempt did not work tries again while there is time (the script re-plans
        #: from the current world: the object may be half-way, dropped, or pushed)
        self.retries = retries
        self.retry_min_time = retry_min_time
        self.attempts = 1

    # ------------------------------------------------------------------ lifecycle
    def begin(self, driving: bool) -> None:
        """Start of an episode: ``driving`` (teleoperation) or watching a policy."""
        self.driving = driving
        if driving:
            self.expert.start()

    def on_engage(self, T_R_cam: dict[str, np.ndarray], T_H: dict[str, np.ndarray]) -> None:
        """The arbiter engaged the relative mapping: from now on robot = T_R0 inv(T_H0) hand."""
        for s in SIDES:
            self.M[s] = np.asarray(T_H[s], dtype=np.float64) @ invert_transform(T_R_cam[s])
        self.engaged = True

    def press_pedal(self) -> None:
        self._presses += [True, False]

    # ------------------------------------------------------------------ per tick
    def _watch(self, t: float, robot_wrist_cam: dict[str, np.ndarray], robot_hand_q: dict[str, np.ndarray]) -> None:
        """While the policy drives: mimic the robot, and decide whether to take over."""
        for s in SIDES:  # the expert's wish follows the robot, so a takeover starts from there
            self.expert.wrist[s] = invert_transform(self.T_c_w) @ robot_wrist_cam[s]
            self.expert.hand[s] = np.asarray(robot_hand_q[s], dtype=np.float64).copy()
        plan = self.plan
        if plan is None or self.interventions >= plan.max_interventions:
            return
        take = False
        if self._at and t >= self._at[0]:
            self._at.pop(0)
            take = True
        if plan.on_stall:
            p = float(self.sim.task_state().progress)
            if p > self._progress_best + plan.stall_delta:
                self._progress_best, self._progress_t = p, t
            elif t - self._progress_t >= plan.stall_s:
                take = True
        if take:
            self.press_pedal()
            self.driving = True
            self.interventions += 1
            self._intervened_at = t
            self.expert.replan()

    def _maybe_hand_back(self, t: float) -> None:
        plan = self.plan
        if plan is None or self._intervened_at is None:
            return
        done = self.expert.finished
        if (plan.handback_after is not None and t - self._intervened_at >= plan.handback_after) or done:
            self.press_pedal()
            self.driving = False
            self._intervened_at = None
            self._progress_best, self._progress_t = float(self.sim.task_state().progress), t

    def step(self, t: float, robot_wrist_cam: dict[str, np.ndarray],
             robot_hand_q: dict[str, np.ndarray]) -> OperatorSignals:
        """Advance one control tick; ``robot_wrist_cam`` and ``robot_hand_q`` are what the operator
        sees of the robot (its commanded wrists in the camera frame, its hand joints)."""
        if self.driving:
            if not self.expert.step() and self.attempts <= self.retries and self.plan is None:
                ts = self.sim.task_state()
                if not ts.success and ts.time_limit - ts.elapsed >= self.retry_min_time:
                    self.attempts += 1
                    self.expert.replan()
            if self.plan is not None:
                self._maybe_hand_back(t)
            wish = {s: self.T_c_w @ self.expert.wrist[s] for s in SIDES}
            M = self.M if self.engaged else {s: self.T_trk_cam for s in SIDES}
        else:
            self._watch(t, robot_wrist_cam, robot_hand_q)
            wish = robot_wrist_cam
            M = {s: self.T_trk_cam for s in SIDES}
        sig = OperatorSignals(t)
        for s in SIDES:
            a = 0.9
            self._tremor[s] = a * self._tremor[s] + np.sqrt(1 - a * a) * self.rng.normal(0, self.expert.style.tremor, 3)
            T = M[s] @ wish[s]
            T[:3, 3] += self._tremor[s]
            sig.tracker[s] = T
        if t + 1e-9 >= self._next_glove:
            self._next_glove += self.glove_period
            for s in SIDES:
                a = 0.8
                self._glove_noise[s] = a * self._glove_noise[s] + np.sqrt(1 - a * a) * self.rng.normal(0, 0.01, 6)
                sig.glove[s] = self.glove.to_glove(self.expert.hand[s]) + self._glove_noise[s]
        sig.pedal, self._presses = self._presses, []
        return sig

    @property
    def finished(self) -> bool:
        return self.expert.finished
