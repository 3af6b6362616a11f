"""Task interface: a seeded episode definition with a scene, a success predicate and instructions.

One ``Task`` instance is one episode: its constructor draws every random choice from the seed (so
the seed fully determines the initial state), :meth:`Task.build` adds its objects to the scene,
and after compilation :meth:`Task.bind` resolves names to ids. Predicates read simulator state
through :class:`World` only, so they can be evaluated on any ``(model, data)`` pair.
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import mujoco
import numpy as np

from services.simulator import robot_mjcf as rm
from services.simulator.scene import ObjectInfo, SceneBuilder

SIDES = ("left", "right")


class Category(str, enum.Enum):
    """The paper's seven task categories (appendix B.2)."""

    PNP_EASY = "PnP-Easy"
    PNP_MEDIUM = "PnP-Medium"
    PNP_HARD = "PnP-Hard"
    NON_PREHENSILE = "Non-prehensile"
    REORIENT = "Reorient"
    BIMANUAL = "Bimanual"
    CONTACT_RICH = "Contact-rich"


@dataclass(frozen=True)
class Instructions:
    """Paraphrases at the paper's three levels of detail (B.1.4): gist, descriptive, sequential."""

    gist: tuple[str, ...]
    descriptive: tuple[str, ...]
    sequential: tuple[str, ...]

    def level(self, level: int) -> tuple[str, ...]:
        if level not in (1, 2, 3):
            raise ValueError(f"instruction level must be 1, 2 or 3, got {level}")
        return (self.gist, self.descriptive, self.sequential)[level - 1]

    def all(self) -> list[str]:
        return [*self.gist, *self.descriptive, *self.sequential]


class World:
    """Read-mostly view of the simulator state for predicates, progress and privileged info."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.model, self.data = model, data
        # geom -> hand index (0 left, 1 right, -1 not a hand); "hand" = anything below {side}_hand.
        self.geom_hand = np.full(model.ngeom, -1, dtype=np.int8)
        for k, side in enumerate(SIDES):
            root = model.body(f"{side}_hand").id
            for g in range(model.ngeom):
                b = int(model.geom_bodyid[g])
                while b > 0 and b != root:
                    b = int(model.body_parentid[b])
                if b == root:
                    self.geom_hand[g] = k
        self.table_geom = model.geom("table_top").id
        self.palm_site = {s: model.site(f"{s}_palm_center").id for s in SIDES}

    # ------------------------------------------------------------------ poses
    def body_id(self, name: str) -> int:
        return self.model.body(name).id

    def pos(self, name: str) -> np.ndarray:
        return self.data.xpos[self.model.body(name).id].copy()

    def quat(self, name: str) -> np.ndarray:
        return self.data.xquat[self.model.body(name).id].copy()

    def xmat(self, name: str) -> np.ndarray:
        return self.data.xmat[self.model.body(name).id].reshape(3, 3).copy()

    def up_axis(self, name: str) -> np.ndarray:
        """The body's local +z in the world (the axis of bottles, cups, pegs)."""
        return self.xmat(name)[:, 2]

    def linear_speed(self, name: str) -> float:
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_BODY, self.model.body(name).id, vel, 0)
        return float(np.linalg.norm(vel[3:]))

    def palm(self, side: str) -> np.ndarray:
        return self.data.site_xpos[self.palm_site[side]].copy()

    def joint_q(self, name: str) -> float:
        return float(self.data.qpos[self.model.joint(name).qposadr[0]])

    def set_joint_q(self, name: str, value: float) -> None:
        self.data.qpos[self.model.joint(name).qposadr[0]] = value

    def set_free_pose(self, body: str, pos: Iterable[float], quat: Iterable[float] | None = None) -> None:
        """Teleport a free body (tests and arranged states); velocities are zeroed."""
        j = self.model.body(body).jntadr[0]
        if j < 0 or self.model.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError(f"{body!r} is not a free body")
        a, v = self.model.jnt_qposadr[j], self.model.jnt_dofadr[j]
        self.data.qpos[a : a + 3] = np.asarray(list(pos), float)
        if quat is not None:
            q = np.asarray(list(quat), float)
            self.data.qpos[a + 3 : a + 7] = q / np.linalg.norm(q)
        self.data.qvel[v : v + 6] = 0.0

    def forward(self) -> None:
        mujoco.mj_forward(self.model, self.data)

    # ------------------------------------------------------------------ contacts
    def _contact_bodies(self) -> np.ndarray:
        n = self.data.ncon
        if n == 0:
            return np.zeros((0, 2), dtype=np.int64)
        return self.data.contact.geom[:n]

    def hands_touching(self, body: str) -> set[str]:
        """Which hands ('left', 'right') touch any geom of ``body`` (or of its children)."""
        bid = self.model.body(body).id
        geoms = self._contact_bodies()
        if len(geoms) == 0:
            return set()
        owners = self.model.geom_bodyid[geoms]
        roots = self.model.body_rootid[owners]
        mine = (owners == bid) | (roots == bid)
        out: set[str] = set()
        for k in range(2):
            other = geoms[:, 1 - k]
            hit = mine[:, k] & (self.geom_hand[other] >= 0)
            for h in np.unique(self.geom_hand[other[hit]]):
                out.add(SIDES[int(h)])
        return out

    def touching(self, body_a: str, body_b: str) -> bool:
        a, b = self.model.body(body_a).id, self.model.body(body_b).id
        geoms = self._contact_bodies()
        if len(geoms) == 0:
            return False
        owners = self.model.body_rootid[self.model.geom_bodyid[geoms]]
        return bool(np.any(((owners[:, 0] == a) & (owners[:, 1] == b)) | ((owners[:, 0] == b) & (owners[:, 1] == a))))

    def on_table(self, body: str) -> bool:
        bid = self.model.body(body).id
        geoms = self._contact_bodies()
        if len(geoms) == 0:
            return False
        owners = self.model.geom_bodyid[geoms]
        return bool(np.any(((owners[:, 0] == bid) & (geoms[:, 1] == self.table_geom))
                           | ((owners[:, 1] == bid) & (geoms[:, 0] == self.table_geom))))


def world_point_in(world: World, body: str, p: np.ndarray) -> np.ndarray:
    """A world point in a body's frame (for container-relative checks)."""
    return world.xmat(body).T @ (np.asarray(p, float) - world.pos(body))


def tilt(world: World, body: str) -> float:
    """Angle (rad) between the body's +z and the world's +z."""
    return float(np.arccos(np.clip(world.up_axis(body)[2], -1.0, 1.0)))


@dataclass
class TouchLog:
    """Latched record of which hand touched which tracked body during the episode."""

    bodies: tuple[str, ...]
    touched: dict[str, set[str]] = field(default_factory=dict)

    def update(self, world: World) -> None:
        for b in self.bodies:
            self.touched.setdefault(b, set()).update(world.hands_touching(b))

    def only(self, body: str, side: str) -> bool:
        """True unless the *other* hand has touched ``body`` (touching with ``side`` is not required)."""
        other = "right" if side == "left" else "left"
        return other not in self.touched.get(body, set())


class Task(ABC):
    """Base class of every task; one instance per episode (seeded)."""

    name: ClassVar[str]
    category: ClassVar[Category]
    time_limit: ClassVar[float]  # seconds of simulated time
    success_rule: ClassVar[str]  # one line, for TASKS.md
    summary: ClassVar[str] = ""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        #: 'left', 'right' or 'both'; tasks that let either hand act use 'either'.
        self.hand: str = "either"
        self.objects: dict[str, ObjectInfo] = {}
        self.touch = TouchLog(())

    # ------------------------------------------------------------------ lifecycle
    def scene_kwargs(self) -> dict[str, Any]:
        """Randomised look of the table (cloth, light) for :class:`SceneBuilder`; drawn first from the seed."""
        from services.simulator.tasks.common import setup_table

        kw: dict[str, Any] = {}
        setup_table(kw, self.rng)
        return kw

    @abstractmethod
    def build(self, scene: SceneBuilder) -> None:
        """Add the task's objects (and distractors) to the scene; all randomness from ``self.rng``."""

    def bind(self, world: World) -> None:
        """Called once after compilation and settling: cache ids, record initial poses."""
        self.initial = {n: world.pos(n) for n, o in self.objects.items() if o.movable}

    def initial_joints(self) -> dict[str, float]:
        """Initial values of articulated objects' joints (e.g. an open lid), applied before settling."""
        return {}

    def update(self, world: World) -> None:
        """Called after every control step: latch stateful facts (touches, presses, wiping)."""
        self.touch.update(world)

    @abstractmethod
    def success(self, world: World) -> bool: ...

    def failure(self, world: World) -> bool:
        """An irrecoverable wrong outcome (e.g. the wrong button pressed); ends the episode."""
        return False

    @abstractmethod
    def progress(self, world: World) -> float:
        """A dense score in [0, 1]; 1 when the task is solved (for evaluation curves, not training)."""

    @abstractmethod
    def instructions(self) -> Instructions: ...

    @abstractmethod
    def arrange_success(self, world: World) -> None:
        """Put the simulator into a state that satisfies :meth:`success` (tests, documentation)."""

    def privileged(self, world: World) -> dict[str, Any]:
        """What a scripted expert needs: hand, roles of objects, their poses and sizes, the goal."""
        objs = {}
        for n, o in self.objects.items():
            objs[n] = {
                "kind": o.kind, "size": list(o.size), "color": o.color, "movable": o.movable,
                "pos": world.pos(n).tolist(), "quat": world.quat(n).tolist(), **o.extra,
            }
        return {"task": self.name, "hand": self.hand, "roles": self.roles(), "goal": self.goal(world),
                "objects": objs}

    def roles(self) -> dict[str, str | list[str]]:
        """Task-relevant object names by role ('target', 'receptacle', ...)."""
        return {}

    def goal(self, world: World) -> dict[str, Any]:
        """Goal description in world coordinates (region, height, joint value...)."""
        return {}

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def clip01(x: float) -> float:
        return float(min(1.0, max(0.0, x)))

    def reach_score(self, world: World, body: str, side: str | None = None, scale: float = 0.3) -> float:
        """1 when a palm is at the body, falling linearly to 0 at ``scale`` metres."""
        sides = SIDES if side in (None, "either", "both") else (side,)
        d = min(float(np.linalg.norm(world.palm(s) - world.pos(body))) for s in sides)
        return self.clip01(1.0 - d / scale)

    @staticmethod
    def table_z() -> float:
        return rm.TABLE_HEIGHT
