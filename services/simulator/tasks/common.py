"""Shared randomisation for tasks: colours, object instances, placement, distractors, language.

The paper's robot data are collected on cluttered tables with randomised tablecloths, object
instances and poses, so that the instruction and not the scene decides what to do. Every task
draws from the same helpers: a target and look-alikes that differ in exactly one attribute
(colour or shape), unrelated clutter, and a random tablecloth.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.simulator.scene import SceneBuilder

#: Named colours that are easy to tell apart in a 320x240 image.
COLORS: dict[str, tuple[float, float, float, float]] = {
    "red": (0.86, 0.12, 0.12, 1.0),
    "blue": (0.14, 0.32, 0.86, 1.0),
    "green": (0.16, 0.68, 0.24, 1.0),
    "yellow": (0.95, 0.82, 0.12, 1.0),
    "orange": (0.98, 0.5, 0.1, 1.0),
    "purple": (0.55, 0.22, 0.72, 1.0),
    "white": (0.93, 0.93, 0.93, 1.0),
    "black": (0.1, 0.1, 0.1, 1.0),
    "pink": (0.96, 0.5, 0.7, 1.0),
}
#: Tablecloths: muted pairs (checker), so object colours stay distinct from the cloth.
CLOTHS = (
    ((0.55, 0.45, 0.35), (0.5, 0.41, 0.32)),
    ((0.42, 0.46, 0.5), (0.38, 0.42, 0.46)),
    ((0.62, 0.6, 0.55), (0.56, 0.54, 0.5)),
    ((0.35, 0.42, 0.36), (0.32, 0.38, 0.33)),
    ((0.5, 0.38, 0.42), (0.45, 0.34, 0.38)),
    ((0.7, 0.68, 0.62), (0.7, 0.68, 0.62)),
)

#: Where objects may be placed: inside both arms' comfortable reach for the top grasp.
WORKSPACE_X = (0.38, 0.62)
WORKSPACE_Y = (-0.30, 0.30)
#: Per hand: the band of y a hand reaches comfortably (it overlaps in the middle).
HAND_Y = {"left": (-0.06, 0.30), "right": (-0.30, 0.06)}


@dataclass(frozen=True)
class Shape:
    """An object instance: its noun in language and how to build it."""

    noun: str
    kind: str  # box, cylinder, sphere
    half: tuple[float, ...]  # (hx, hy, hz) | (r, hz) | (r,)

    @property
    def radius(self) -> float:
        """Footprint radius used for placement."""
        if self.kind == "box":
            return math.hypot(self.half[0], self.half[1])
        return self.half[0]

    @property
    def half_height(self) -> float:
        return self.half[2] if self.kind == "box" else (self.half[1] if self.kind == "cylinder" else self.half[0])


def random_shape(rng: np.random.Generator, noun: str) -> Shape:
    """A graspable instance of a noun with randomised size."""
    if noun == "cube":
        h = float(rng.uniform(0.021, 0.028))
        return Shape("cube", "box", (h, h, h))
    if noun == "block":
        return Shape("block", "box", (float(rng.uniform(0.025, 0.032)), float(rng.uniform(0.02, 0.026)),
                                      float(rng.uniform(0.022, 0.028))))
    if noun == "can":
        return Shape("can", "cylinder", (float(rng.uniform(0.024, 0.032)), float(rng.uniform(0.04, 0.055))))
    if noun == "ball":
        return Shape("ball", "sphere", (float(rng.uniform(0.024, 0.032)),))
    raise ValueError(f"unknown noun {noun!r}")


GRASPABLE_NOUNS = ("cube", "can", "ball", "block")


def add_shape(scene: SceneBuilder, name: str, shape: Shape, xy: Sequence[float], color: str, *, yaw: float = 0.0,
              mass: float = 0.08) -> None:
    rgba = COLORS[color]
    if shape.kind == "box":
        scene.add_box(name, xy, shape.half, rgba, yaw=yaw, mass=mass, color=color, kind=shape.noun)
    elif shape.kind == "cylinder":
        scene.add_cylinder(name, xy, shape.half[0], shape.half[1], rgba, mass=mass, color=color, kind=shape.noun,
                           yaw=yaw)
    else:
        scene.add_sphere(name, xy, shape.half[0], rgba, mass=mass, color=color)
    scene.objects[name].extra["noun"] = shape.noun


class Placer:
    """Rejection sampling of non-overlapping footprints on the table."""

    def __init__(self, rng: np.random.Generator, gap: float = 0.025) -> None:
        self.rng = rng
        self.gap = gap
        self.placed: list[tuple[float, float, float]] = []  # (x, y, radius)

    def free(self, x: float, y: float, r: float) -> bool:
        return all(math.hypot(x - px, y - py) >= r + pr + self.gap for px, py, pr in self.placed)

    def place(self, r: float, x_range: Sequence[float] = WORKSPACE_X, y_range: Sequence[float] = WORKSPACE_Y,
              tries: int = 400) -> tuple[float, float]:
        for _ in range(tries):
            x = float(self.rng.uniform(x_range[0] + r * 0.5, x_range[1] - r * 0.5))
            y = float(self.rng.uniform(y_range[0] + r * 0.5, y_range[1] - r * 0.5))
            if self.free(x, y, r):
                self.placed.append((x, y, r))
                return x, y
        raise RuntimeError("could not place an object without overlap; reduce clutter")

    def reserve(self, x: float, y: float, r: float) -> None:
        self.placed.append((x, y, r))

    def try_place(self, r: float, **kw: Sequence[float]) -> tuple[float, float] | None:
        try:
            return self.place(r, **kw)  # type: ignore[arg-type]
        except RuntimeError:
            return None


def pick_colors(rng: np.random.Generator, n: int, exclude: Sequence[str] = ()) -> list[str]:
    pool = [c for c in COLORS if c not in exclude]
    return [pool[i] for i in rng.choice(len(pool), size=n, replace=False)]


def pick_hand(rng: np.random.Generator) -> str:
    return "left" if rng.random() < 0.5 else "right"


def other_hand(side: str) -> str:
    return "right" if side == "left" else "left"


def setup_table(scene_kwargs: dict, rng: np.random.Generator) -> None:
    """Randomise the tablecloth and light direction (kwargs for SceneBuilder)."""
    a, b = CLOTHS[int(rng.integers(len(CLOTHS)))]
    scene_kwargs["table_rgba"] = (*a, 1.0)
    scene_kwargs["table_rgba2"] = (*b, 1.0)
    scene_kwargs["light_dir"] = (float(rng.uniform(-0.4, 0.4)), float(rng.uniform(-0.4, 0.4)), -1.0)


def add_clutter(scene: SceneBuilder, rng: np.random.Generator, placer: Placer, n: int, *,
                avoid: Sequence[tuple[str, str]] = (), prefix: str = "clutter") -> list[str]:
    """Up to ``n`` unrelated objects; never an exact (colour, noun) duplicate of ``avoid``."""
    names = []
    for i in range(n):
        for _ in range(20):
            noun = str(rng.choice(GRASPABLE_NOUNS))
            color = str(rng.choice(list(COLORS)))
            if (color, noun) not in avoid:
                break
        shape = random_shape(rng, noun)
        xy = placer.try_place(shape.radius)
        if xy is None:
            break
        name = f"{prefix}{i}"
        add_shape(scene, name, shape, xy, color, yaw=float(rng.uniform(-math.pi, math.pi)))
        names.append(name)
    return names


def location_phrase(xy: Sequence[float]) -> str:
    """Where an object is, in the camera-frame words of the paper's labelling prompt."""
    x, y = float(xy[0]), float(xy[1])
    depth = "upper" if x > 0.54 else ("lower" if x < 0.45 else "middle")
    side = "left" if y > 0.08 else ("right" if y < -0.08 else "")
    if not side:
        return "the middle of the table" if depth == "middle" else f"the {depth} middle of the table"
    return f"the {depth} {side} of the table"


def hand_phrase(side: str) -> str:
    return {"left": "the left hand", "right": "the right hand", "both": "both hands"}.get(side, "one hand")
