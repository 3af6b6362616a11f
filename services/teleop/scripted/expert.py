"""A privileged scripted expert: what a skilled operator intends, tick by tick.

The expert sees the simulator's privileged state (object poses, sizes, the goal; ``Simulator.
privileged()``) and decides, every 10 ms control tick, where it wants each robot wrist (the shifted
wrist frame of the unified data, in the world) and how it wants each hand (6 joints). It does not
touch the robot: :class:`~services.teleop.scripted.operator.ScriptedOperator` turns those wishes
into operator-side signals (tracker poses, glove angles, pedal presses) exactly as a person's
devices would produce them, and they travel the same path as a human's.

Task scripts are generators (``def script(ex): yield from ex.move(...)``): one ``yield`` per
tick, so a script can read the world at any moment and react the way a person watching the robot
does (re-grasp after a slip, place relative to where the object actually sits in the hand).

Human-like variation comes from :class:`Style`, drawn per episode: tempo, approach heights and
offsets, hesitation before contact, a slight physiological tremor.
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.simulator import robot_mjcf as rm
from services.simulator.kinematics import fold_box_yaw, grasp_heading, top_grasp_flange_pose, yaw_of
from services.teleop.scripted.motion import Tempo, interpolate_pose, min_jerk
from shared.geometry import invert_transform, make_transform, quat_to_matrix

SIDES = ("left", "right")
Script = Generator[None, None, Any]

OPEN = np.zeros(6)
PREGRASP = np.array(rm.HAND_PREGRASP, dtype=np.float64)
CLOSED = np.array(rm.HAND_CLOSED, dtype=np.float64)
#: a pinch for objects that will be set down again: the pads meet the sides at mid-height instead of
#: curling under the object (a full wrap puts the fingertips under it and on the table, where they
#: cannot extend again at release, and opening then shoves the object 5-10 cm; measured). The thumb
#: closes mostly sideways across the near face: aimed well past the contact (1.3 of its 1.4 rad) it
#: keeps pressing the object into the fingers; at 1.0 with the fingers at 0.7 it reached its target
#: and the grip went slack within a second of the lift (contact force 15 N -> 3 N, then a slip)
PINCH = np.array([rm.THUMB_ROT_RANGE[1], 1.3, 0.9, 0.9, 0.9, 0.9])
#: a ball grip: the fingers wrap it (1.1 of 1.45 rad) with the thumb aimed past the contact. The
#: full CLOSED wrap squeezes a ball out toward the palm's base within ~2 s of carrying (contact
#: force 55 N -> 13 N, measured), this one keeps it
WRAP = np.array([rm.THUMB_ROT_RANGE[1], 1.3, 1.1, 1.1, 1.1, 1.1])
#: index extended, the other fingers and the thumb curled: for pressing buttons
POINT = np.array([rm.THUMB_ROT_RANGE[1], 1.2, 0.0, rm.FINGER_RANGE[1], rm.FINGER_RANGE[1], rm.FINGER_RANGE[1]])


def other(side: str) -> str:
    return "right" if side == "left" else "left"


#: "steady" is "sweep" by an operator who never varies: one tempo, no hesitation, one pre-grasp
#: height and closing time for every episode (:meth:`Style.steady`)
APPROACHES = ("hover", "sweep", "steady")


def check_approach(approach: str) -> str:
    """``approach`` if it is one of :data:`APPROACHES`, else ValueError with the choices."""
    if approach not in APPROACHES:
        raise ValueError(f"unknown approach {approach!r} (one of {', '.join(APPROACHES)})")
    return approach


@dataclass
class Style:
    """One operator's manner for one episode."""

    tempo: Tempo
    hesitation: tuple[float, float]  #: pause before contact phases (s), uniform range
    approach_height: tuple[float, float]  #: pre-grasp height above the grasp (m)
    offset: float  #: std of lateral aim error (m)
    heading_jitter: float  #: std of the grasp heading for round objects (rad)
    tremor: float  #: std of the tracker tremor (m)
    close_time: tuple[float, float]  #: time to close the hand (s)
    #: "hover": stop at the pre-grasp pose above the object, pause, then descend at half speed (the
    #: default). "sweep": one continuous move that comes down onto the grasp from above without
    #: stopping (:meth:`Expert.move_via`), so the open hand is still only at the grasp. Built to test
    #: whether policies closed the hand at the hover. Sweep data did not help in session 22, nor in
    #: session 31 with the 0.1 s history: the hand still closes ~5 cm above where the operator does,
    #: and its chunks miss by ~4 cm even open loop (benchmarks/README.md, sessions 22 and 31).
    approach: str = "hover"

    @property
    def sweeps(self) -> bool:
        """Whether contact is approached in one continuous move (sweep and steady)."""
        return self.approach in ("sweep", "steady")

    @classmethod
    def steady(cls) -> "Style":
        """The consistent operator: one style for every episode (mid-range tempo, pre-grasp height
        and closing time, the smallest aim error and tremor :meth:`sample` draws, no hesitation),
        sweeping onto contacts. Why: a varied operator's tempo and pauses are not
        visible in one observation, so a cloned policy averages them (session 37: an MLP given the
        exact state and act point picks 0 of 20 from varied demonstrations, closing the hand during
        the descent and stalling at the hover, and 6 of 20 from steady ones)."""
        return cls(tempo=Tempo(speed=0.35, turn_speed=2.0, min_duration=0.375), hesitation=(0.0, 0.0),
                   approach_height=(0.10, 0.10), offset=0.001, heading_jitter=0.05, tremor=0.0002,
                   close_time=(0.45, 0.45), approach="steady")

    @classmethod
    def sample(cls, rng: np.random.Generator, approach: str = "hover") -> "Style":
        check_approach(approach)
        if approach == "steady":
            return cls.steady()
        return cls(
            tempo=Tempo(speed=float(rng.uniform(0.28, 0.42)), turn_speed=float(rng.uniform(1.6, 2.4)),
                        min_duration=float(rng.uniform(0.3, 0.45))),
            hesitation=(0.05, float(rng.uniform(0.15, 0.35))),
            approach_height=(0.07, float(rng.uniform(0.09, 0.13))),
            offset=float(rng.uniform(0.001, 0.003)),
            heading_jitter=float(rng.uniform(0.05, 0.15)),
            tremor=float(rng.uniform(0.0002, 0.0006)),
            close_time=(0.3, float(rng.uniform(0.4, 0.6))),
            approach=approach,
        )


class Expert:
    """One episode's expert over a :class:`services.simulator.core.Simulator` (read-only use)."""

    def __init__(self, sim: Any, rng: np.random.Generator, dt: float = 0.01, style: Style | None = None,
                 approach: str = "hover") -> None:
        self.sim = sim
        self.rng = rng
        self.dt = dt
        self.style = style or Style.sample(rng, approach)
        self.info = sim.privileged()
        self.task = str(self.info["task"])
        self.wrist = {s: self.robot_wrist(s) for s in SIDES}  # desired robot wrist poses (world)
        self.home = {s: w.copy() for s, w in self.wrist.items()}  # the episode's start poses (parking is relative to them)
        self.hand = {s: np.asarray(sim.joint_state().position[_hand_slice(s)], dtype=np.float64).copy() for s in SIDES}
        self.shift = make_transform(p=np.array([0.0, 0.0, rm.WRIST_FORWARD_SHIFT]))
        self.notes: dict[str, Any] = {}
        self.finished = False
        self.taken_over = False  #: the script was started again mid-episode, after a policy drove (replan)
        self._gen: Script | None = None
        self._alongside: list[Script] = []  # primitives that run beside the script (see alongside)

    # ------------------------------------------------------------------ running
    def start(self, script: Callable[["Expert"], Script] | None = None) -> None:
        from services.teleop.scripted.tasks import SCRIPTS

        fn = script or SCRIPTS[self.task]
        self._gen = fn(self)
        self.finished = False

    def replan(self) -> None:
        """Start the task's script again from the current world (after taking over from a policy)."""
        self.wrist = {s: self.robot_wrist(s) for s in SIDES}
        self.taken_over = True
        self._alongside = []
        self.start()

    def alongside(self, gen: Script) -> None:
        """Run ``gen`` beside the script from the next tick on, as a person moves the idle hand
        while already reaching with the other (used when parking after a takeover). It writes the
        hand's wish every tick until it ends, so give it a hand the script leaves alone meanwhile."""
        self._alongside.append(gen)

    def step(self) -> bool:
        """Advance one tick; False once the script has finished (the operator then just holds)."""
        self._alongside = advance_all(self._alongside)
        if self._gen is None or self.finished:
            return False
        try:
            next(self._gen)
        except StopIteration:
            self.finished = True
            return False
        return True

    # ------------------------------------------------------------------ world (privileged)
    def refresh(self) -> dict[str, Any]:
        self.info = self.sim.privileged()
        return self.info

    def obj(self, name: str) -> dict[str, Any]:
        return self.refresh()["objects"][name]

    def pos(self, name: str) -> np.ndarray:
        return np.asarray(self.sim.object_pose(name)[0], dtype=np.float64)

    def quat(self, name: str) -> np.ndarray:
        return np.asarray(self.sim.object_pose(name)[1], dtype=np.float64)

    def rot(self, name: str) -> np.ndarray:
        return quat_to_matrix(self.quat(name))

    def pose(self, name: str) -> np.ndarray:
        return make_transform(self.rot(name), self.pos(name))

    def touching(self, name: str) -> set[str]:
        return set(self.sim.world.hands_touching(name))

    def dropped(self, side: str, name: str, patience: float = 0.08) -> Callable[[], bool]:
        """A condition that becomes true once ``side`` has not touched ``name`` for ``patience`` s."""
        state = {"since": None}

        def cond() -> bool:
            if side in self.touching(name):
                state["since"] = None
                return False
            t = self.time()
            if state["since"] is None:
                state["since"] = t
            return t - state["since"] >= patience

        return cond

    def geom_position(self, geom: str) -> np.ndarray:
        """World position of a named geom (e.g. a finger pad): where the operator sees it."""
        w = self.sim.world
        return w.data.geom_xpos[w.model.geom(geom).id].copy()

    def robot_wrist(self, side: str) -> np.ndarray:
        return self.sim.gt.wrist_pose(self.sim.data, side)

    def time(self) -> float:
        return float(self.sim.time)

    def time_left(self) -> float:
        return float(self.info["time_limit"]) - self.time()

    def flange_to_wrist(self, T_flange: np.ndarray) -> np.ndarray:
        return np.asarray(T_flange, dtype=np.float64) @ self.shift

    def wrist_to_flange(self, T_wrist: np.ndarray) -> np.ndarray:
        return np.asarray(T_wrist, dtype=np.float64) @ invert_transform(self.shift)

    def uniform(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))

    def aim_error(self) -> np.ndarray:
        e = self.rng.normal(0.0, self.style.offset, 3)
        e[2] = 0.0
        return e

    # ------------------------------------------------------------------ body sense
    def _scratch_ik(self, side: str, keep_off: bool):
        """A scratch IK (one per kind, kept in ``notes``) synced to the robot's current arm joints,
        the other arm held where it is: the operator's body sense, with or without the controller's
        table and arm keep-off."""
        from services.controller.ik import ArmIK, IKConfig
        from shared import robot

        key = "ik_keepoff" if keep_off else "ik"
        ik = self.notes.get(key)
        if ik is None:
            ik = self.notes[key] = ArmIK(IKConfig(collision_avoidance=keep_off, max_velocity=(12.0,) * 7))
        q = self.sim.joint_state().position
        ik.sync(np.concatenate([q[robot.LEFT_ARM], q[robot.RIGHT_ARM]]))
        ik.set_target(other(side), ik.flange_pose(other(side)))
        return ik

    def reach_error(self, side: str, W: np.ndarray, iterations: int = 60) -> float:
        """How far (m, plus 0.1 m per rad) the robot's wrist would stay from ``W``: the operator's
        sense of what the robot can do, from a scratch IK (no collision limits) started at the
        robot's current arm joints. Used to pick a comfortable hand orientation."""
        ik = self._scratch_ik(side, keep_off=False)
        target = self.wrist_to_flange(W)
        ik.set_target(side, target)
        for _ in range(iterations):
            ik.step()
        dp, da = ik.errors(side, target)
        return dp + 0.1 * da

    def path_reach_error(self, side: str, path: list[np.ndarray], iterations: int = 6, settle: int = 40) -> float:
        """Like :meth:`reach_error`, but with the controller's table and arm keep-off, following the
        wrist poses of ``path`` in turn (``settle`` IK steps at the first and the last, ``iterations``
        between): where the robot's wrist would stay from the last pose (m, plus 0.1 m per rad).
        Slower than :meth:`reach_error`; for checking a chosen motion, not for searching."""
        ik = self._scratch_ik(side, keep_off=True)
        target = np.eye(4)
        for k, W in enumerate(path):
            target = self.wrist_to_flange(W)
            ik.set_target(side, target)
            for _ in range(settle if k in (0, len(path) - 1) else iterations):
                ik.step()
        dp, da = ik.errors(side, target)
        return dp + 0.1 * da

    def most_reachable(self, side: str, candidates: Iterable[np.ndarray]) -> np.ndarray:
        best, err = None, np.inf
        for W in candidates:
            e = self.reach_error(side, W)
            if e < err:
                best, err = W, e
            if e < 0.003:
                break
        assert best is not None
        return best

    # ------------------------------------------------------------------ grasp geometry
    def top_grasp(self, side: str, name: str, *, pitch: float | None = None, heading: float | None = None,
                  offset: np.ndarray | None = None, depth: float = 0.0) -> np.ndarray:
        """Wrist pose of the robot's top grasp around object ``name`` (center + offset)."""
        o = self.obj(name)
        size = o["size"]
        hh = float(size[2] if len(size) == 3 else (size[1] if len(size) == 2 else size[0]))
        c = self.pos(name) + (np.zeros(3) if offset is None else offset)
        if heading is None:
            if len(size) == 3:  # a box: snap the heading to one of its faces
                heading = grasp_heading(side, c[:2], np.pi / 2, fold_box_yaw(yaw_of(self.quat(name))))
            else:
                heading = grasp_heading(side, c[:2]) + float(self.rng.normal(0.0, self.style.heading_jitter))
        p, R = top_grasp_flange_pose(c, hh + depth, heading, pitch)
        return self.flange_to_wrist(make_transform(R, p))

    def held_offset(self, side: str, name: str) -> np.ndarray:
        """Object pose in the robot's (actual) wrist frame: where it sits in the hand."""
        return invert_transform(self.robot_wrist(side)) @ self.pose(name)

    def upright_wrist(self, side: str, name: str) -> np.ndarray:
        """Wrist orientation that turns the held object upright (the hand's pitch tilts objects in
        the grasp): the smallest rotation taking the object's most vertical axis to world +z,
        applied to the wrist. Spheres need none."""
        R_w = self.robot_wrist(side)[:3, :3]
        kind = str(self.obj(name).get("kind", ""))
        if kind in ("sphere", "ball"):
            return R_w
        R_o = self.rot(name)
        axes = R_o if len(self.obj(name)["size"]) == 3 else R_o[:, 2:3]  # boxes: any axis; round: their axis
        k = int(np.argmax(np.abs(axes[2])))
        a = axes[:, k] * np.sign(axes[2, k])
        v = np.cross(a, [0.0, 0.0, 1.0])
        sv = float(np.linalg.norm(v))
        if sv < 1e-6:
            return R_w
        ang = float(np.arctan2(sv, a[2]))
        from shared.geometry import axis_angle_to_matrix

        return axis_angle_to_matrix(v / sv, ang) @ R_w

    def face_toward(self, side: str, R_wrist: np.ndarray, xy: np.ndarray, blend: float = 1.0) -> np.ndarray:
        """``R_wrist`` turned about the vertical so the fingers point the comfortable way for a
        target at ``xy`` (away from the shoulder): arms reach much farther across the body that way."""
        from shared.geometry import axis_angle_to_matrix

        z = R_wrist[:, 2]
        cur = float(np.arctan2(z[1], z[0]))
        want = grasp_heading(side, np.asarray(xy)[:2])
        d = (want - cur + np.pi) % (2 * np.pi) - np.pi
        return axis_angle_to_matrix([0.0, 0.0, 1.0], blend * d) @ R_wrist

    def wrist_for_object(self, side: str, name: str, p_goal: np.ndarray, R_wrist: np.ndarray | None = None) -> np.ndarray:
        """Wrist pose (orientation ``R_wrist``, default the current wish) that puts the held
        object's centre at ``p_goal``."""
        off = self.held_offset(side, name)
        R = self.wrist[side][:3, :3] if R_wrist is None else np.asarray(R_wrist)
        return make_transform(R, np.asarray(p_goal, dtype=np.float64) - R @ off[:3, 3])

    def servo_object(self, side: str, name: str, p_goal: np.ndarray, R_goal: np.ndarray, seconds: float,
                     gain: float = 0.15, every: int = 3) -> Script:
        """Visual servoing of a held object: every few ticks, recompute from where the object sits in
        the hand now the wrist pose that puts it at (``p_goal``, ``R_goal``), and move part way.
        A person aligning a peg watches the peg, not their wrist; this absorbs slip and swing."""
        n = max(1, int(round(seconds / self.dt)))
        for k in range(n):
            if k % every == 0:
                off = self.held_offset(side, name)
                R_w = R_goal @ off[:3, :3].T
                target = make_transform(R_w, np.asarray(p_goal) - R_w @ off[:3, 3])
                self.wrist[side] = interpolate_pose(self.wrist[side], target, gain)
            yield

    def servo_position(self, side: str, name: str, p_goal: np.ndarray, seconds: float, gain: float = 0.2,
                       every: int = 3, tol: float = 0.002, abort: Callable[[], bool] | None = None) -> Script:
        """Move the hand so the held object's centre comes to ``p_goal`` (orientation kept), watching
        the object: it may sit in the hand differently than when it was grasped. Stops where it is
        if ``abort()`` (the object fell out: following it down would be nonsense)."""
        n = max(1, int(round(seconds / self.dt)))
        for k in range(n):
            if abort is not None and abort():
                return
            if k % every == 0:
                err = np.asarray(p_goal) - self.pos(name)
                if np.linalg.norm(err) < tol:
                    return
                if float(np.linalg.norm(self.wrist[side][:3, 3] - self.robot_wrist(side)[:3, 3])) > 0.02:
                    yield  # the arm is not following (out of reach): pushing the wish further only winds up
                    continue
                W = self.wrist[side].copy()
                W[:3, 3] += gain * err
                self.wrist[side] = W
            yield

    # ------------------------------------------------------------------ motion primitives (generators)
    def move(self, side: str, goal: np.ndarray, *, scale: float = 1.0, duration: float | None = None,
             hand: np.ndarray | None = None, abort: Callable[[], bool] | None = None) -> Script:
        """Minimum-jerk move of one wrist to ``goal`` (world), optionally shaping the hand on the way.

        Returns False if ``abort()`` became true on the way (checked every tick; the move stops
        where it is, as a person stops when they see the object slip)."""
        start = self.wrist[side].copy()
        h0 = self.hand[side].copy()
        d = duration if duration is not None else self.style.tempo.duration(start, goal, scale)
        n = max(1, int(round(d / self.dt)))
        for k in range(1, n + 1):
            if abort is not None and abort():
                return False
            u = min_jerk(k / n)
            self.wrist[side] = interpolate_pose(start, goal, u)
            if hand is not None:
                self.hand[side] = h0 + u * (np.asarray(hand) - h0)
            yield
        return True

    def move_via(self, side: str, via: np.ndarray, goal: np.ndarray, *, scale: float = 1.0, slow_scale: float = 0.5,
                 hand: np.ndarray | None = None) -> Script:
        """One continuous move to ``goal`` that comes in through ``via`` without stopping there.

        The position follows the cubic Bezier (start, via, via, goal): it heads for ``via`` and
        arrives along ``via -> goal`` (straight down onto a top grasp), its horizontal offset gone
        well before it is low. Orientation and hand shape reach ``via``'s by 75 % of the path. The
        time is the two legs' (the second at ``slow_scale``), timed by one minimum-jerk profile, so
        the hand is still only at ``goal``."""
        start = self.wrist[side].copy()
        h0 = self.hand[side].copy()
        p0, p1, p3 = start[:3, 3], np.asarray(via)[:3, 3], np.asarray(goal)[:3, 3]
        d = self.style.tempo.duration(start, via, scale) + self.style.tempo.duration(via, goal, slow_scale)
        n = max(1, int(round(d / self.dt)))
        for k in range(1, n + 1):
            u = min_jerk(k / n)
            r = min_jerk(min(1.0, u / 0.75))
            T = interpolate_pose(start, goal, r)
            a = 1.0 - u  # (start, via, via, goal): the two middle terms sum to 3ua * via
            T[:3, 3] = a ** 3 * p0 + 3.0 * u * a * p1 + u ** 3 * p3
            self.wrist[side] = T
            if hand is not None:
                self.hand[side] = h0 + r * (np.asarray(hand) - h0)
            yield

    def approach(self, side: str, pre: np.ndarray, goal: np.ndarray, *, hand: np.ndarray | None = None,
                 slow_scale: float = 0.5) -> Script:
        """Come to ``goal`` through the pre-contact pose ``pre`` in this operator's manner
        (:attr:`Style.approach`): stop there and pause, or sweep through it."""
        if self.style.sweeps:
            yield from self.move_via(side, pre, goal, slow_scale=slow_scale, hand=hand)
            return
        yield from self.move(side, pre, hand=hand)
        yield from self.hesitate()
        yield from self.move(side, goal, scale=slow_scale)

    def move_by(self, side: str, dp: Iterable[float], **kw: Any) -> Script:
        goal = self.wrist[side].copy()
        goal[:3, 3] += np.asarray(list(dp), dtype=np.float64)
        yield from self.move(side, goal, **kw)

    def hand_to(self, side: str, q: np.ndarray, duration: float | None = None) -> Script:
        h0 = self.hand[side].copy()
        d = duration if duration is not None else self.uniform(*self.style.close_time)
        n = max(1, int(round(d / self.dt)))
        for k in range(1, n + 1):
            self.hand[side] = h0 + min_jerk(k / n) * (np.asarray(q, dtype=np.float64) - h0)
            yield

    def hand_actual(self, side: str) -> np.ndarray:
        """The robot hand's joints as the operator sees them."""
        return np.asarray(self.sim.joint_state().position[_hand_slice(side)], dtype=np.float64).copy()

    def grip(self, side: str, q: np.ndarray, duration: float | None = None, squeeze: float = 0.3) -> Script:
        """Close toward ``q`` and, finger by finger, stop where the finger meets the object and
        squeeze a set amount past it: a person closes until they feel the object, then grips. A
        position-controlled finger that reaches its target pushes with no force, and one sent far
        past the object curls under it; this gives a firm grip at the contact either way."""
        h0 = self.hand[side].copy()
        q = np.asarray(q, dtype=np.float64)
        d = duration if duration is not None else 1.4 * self.uniform(*self.style.close_time)
        n = max(1, int(round(d / self.dt)))
        held: dict[int, float] = {}
        hist: list[np.ndarray] = []
        for k in range(1, n + 16):
            want = h0 + min_jerk(min(k / n, 1.0)) * (q - h0)
            act = self.hand_actual(side)
            hist.append(act)
            if len(hist) > 8 and k > 0.3 * n:
                moved = act - hist[-9]
                for j in range(1, 6):
                    if j not in held and want[j] - act[j] > 0.15 and moved[j] < 0.01:
                        held[j] = min(float(act[j]) + squeeze, float(q[j]))
            for j, v in held.items():
                want[j] = v
            self.hand[side] = want
            yield

    def wait(self, seconds: float) -> Script:
        for _ in range(max(0, int(round(seconds / self.dt)))):
            yield

    def hesitate(self) -> Script:
        yield from self.wait(self.uniform(*self.style.hesitation))

    def until(self, cond: Callable[[], bool], timeout: float) -> Script:
        """Hold still until ``cond()`` or ``timeout`` seconds."""
        for _ in range(int(round(timeout / self.dt))):
            if cond():
                return
            yield

    def together(self, *gens: Script) -> Script:
        """Run several primitives at once (both hands), tick-locked, until all have finished."""
        live = list(gens)
        while live:
            live = advance_all(live)
            if live:
                yield


def advance_all(gens: list[Script]) -> list[Script]:
    """One tick of every generator; the ones that have not finished yet."""
    live = []
    for g in gens:
        try:
            next(g)
            live.append(g)
        except StopIteration:
            pass
    return live


def _hand_slice(side: str) -> slice:
    from shared import robot

    return robot.HAND_SLICES[side]
