"""Pick-and-place tasks (PnP-Easy, PnP-Medium, PnP-Hard)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from services.simulator import robot_mjcf as rm
from services.simulator.scene import SceneBuilder
from services.simulator.tasks.base import Category, Instructions, Task, TouchLog, World, world_point_in
from services.simulator.tasks.common import (
    COLORS, GRASPABLE_NOUNS, HAND_Y, Placer, Shape, add_clutter, add_shape, hand_phrase, location_phrase,
    pick_colors, pick_hand, random_shape,
)

LIFT_HEIGHT = 0.06  #: m above the start position that counts as "picked up"
REST_SPEED = 0.05  #: m/s below which a released object counts as resting


def place_in_hand(world: World, obj: str, side: str, half_height: float) -> None:
    """Teleport ``obj`` to the hand's top-grasp point and close the hand (arranged success states)."""
    flange = world.model.site(f"{side}_flange").id
    R = world.data.site_xmat[flange].reshape(3, 3)
    p = world.data.site_xpos[flange] + R @ np.asarray(rm.grasp_point(half_height))
    world.set_free_pose(obj, p)
    close_hand(world, side)


def close_hand(world: World, side: str) -> None:
    for j, v in rm.hand_joint_values(side, rm.HAND_CLOSED).items():
        world.set_joint_q(j, v)


class _SingleObjectTask(Task):
    """Common setup: a target object, look-alikes that differ in one attribute, and clutter."""

    target_nouns: tuple[str, ...] = GRASPABLE_NOUNS
    n_clutter: tuple[int, int] = (1, 3)

    def _pick_target(self) -> None:
        self.noun = str(self.rng.choice(self.target_nouns))
        self.color, self.alt_color = pick_colors(self.rng, 2)
        self.alt_noun = str(self.rng.choice([n for n in GRASPABLE_NOUNS if n != self.noun]))

    def _place_target(self, scene: SceneBuilder, placer: Placer, y_range: tuple[float, float]) -> None:
        """The target first (it must land in the named hand's band), receptacles and look-alikes after."""
        rng = self.rng
        self.shape: Shape = random_shape(rng, self.noun)
        self.target = f"{self.color}_{self.noun}"
        xy = placer.place(self.shape.radius, y_range=y_range)
        add_shape(scene, self.target, self.shape, xy, self.color, yaw=float(rng.uniform(-math.pi, math.pi)))
        self.target_xy = xy

    def _add_lookalikes(self, scene: SceneBuilder, placer: Placer) -> None:
        rng = self.rng
        # same noun, other colour; same colour, other noun: only the words disambiguate
        for name, noun, color in ((f"{self.alt_color}_{self.noun}", self.noun, self.alt_color),
                                  (f"{self.color}_{self.alt_noun}", self.alt_noun, self.color)):
            shape = random_shape(rng, noun)
            xy = placer.try_place(shape.radius)
            if xy is not None:
                add_shape(scene, name, shape, xy, color, yaw=float(rng.uniform(-math.pi, math.pi)))
        n = int(rng.integers(self.n_clutter[0], self.n_clutter[1] + 1))
        add_clutter(scene, rng, placer, n, avoid=[(self.color, self.noun)])

    def _resting_free(self, world: World, body: str) -> bool:
        return not world.hands_touching(body) and world.linear_speed(body) < REST_SPEED


# ============================================================================ PnP-Easy
class PickUpObject(_SingleObjectTask):
    name = "pick_up_object"
    category = Category.PNP_EASY
    time_limit = 20.0
    summary = "Pick up one named object with the named hand."
    success_rule = (f"target {LIFT_HEIGHT * 100:.0f} cm above its start, touched by the named hand, "
                    "never touched by the other")

    def build(self, scene: SceneBuilder) -> None:
        self.hand = pick_hand(self.rng)
        self._pick_target()
        placer = Placer(self.rng)
        self._place_target(scene, placer, HAND_Y[self.hand])
        self._add_lookalikes(scene, placer)
        self.objects = scene.objects
        self.touch = TouchLog((self.target,))

    def success(self, world: World) -> bool:
        lifted = world.pos(self.target)[2] - self.initial[self.target][2] >= LIFT_HEIGHT
        return lifted and self.hand in world.hands_touching(self.target) and self.touch.only(self.target, self.hand)

    def progress(self, world: World) -> float:
        lift = self.clip01((world.pos(self.target)[2] - self.initial[self.target][2]) / LIFT_HEIGHT)
        held = 1.0 if self.hand in world.hands_touching(self.target) else 0.0
        return 1.0 if self.success(world) else 0.3 * self.reach_score(world, self.target, self.hand) + 0.2 * held + 0.45 * lift

    def instructions(self) -> Instructions:
        o, h, loc = f"{self.color} {self.noun}", hand_phrase(self.hand), location_phrase(self.target_xy)
        return Instructions(
            gist=(f"Pick up the {o} with {h}.", f"Grasp the {o} using {h}.", f"Lift the {o} with {h}."),
            descriptive=(
                f"Grasp the {o} on {loc} with {h} and lift it off the table.",
                f"Use {h} to pick up the {o} lying on {loc}.",
                f"With {h}, lift the {o} from {loc}; leave the other objects alone.",
            ),
            sequential=(
                f"Reach toward the {o} on {loc} with {h}, close the hand around it, and lift it up.",
                f"Move {h} above the {o}, lower it, grasp the {o} firmly, then raise it above the table.",
            ),
        )

    def arrange_success(self, world: World) -> None:
        place_in_hand(world, self.target, self.hand, self.shape.half_height)
        world.forward()

    def roles(self) -> dict[str, Any]:
        return {"target": self.target}

    def goal(self, world: World) -> dict[str, Any]:
        return {"lift_height": LIFT_HEIGHT, "start_pos": self.initial[self.target].tolist()}


class PlaceOnPlate(_SingleObjectTask):
    name = "place_on_plate"
    category = Category.PNP_EASY
    time_limit = 25.0
    summary = "Put a named object on the plate of a named colour (two plates)."
    success_rule = "target resting on the named plate (within its rim, at its top), released, named hand only"

    def build(self, scene: SceneBuilder) -> None:
        rng = self.rng
        self.hand = pick_hand(rng)
        self._pick_target()
        placer = Placer(rng)
        self._place_target(scene, placer, HAND_Y[self.hand])
        self.plate_colors = pick_colors(rng, 2, exclude=(self.color, "black"))
        self.plates = []
        for c in self.plate_colors:
            r = float(rng.uniform(0.075, 0.09))
            xy = placer.place(r, y_range=HAND_Y[self.hand] if not self.plates else (-0.3, 0.3))
            scene.add_plate(f"{c}_plate", xy, r, COLORS[c], color=c)
            self.plates.append(f"{c}_plate")
        self.plate = self.plates[0]
        self._add_lookalikes(scene, placer)
        self.objects = scene.objects
        self.touch = TouchLog((self.target,))

    def _on_plate(self, world: World) -> bool:
        info = self.objects[self.plate]
        p = world_point_in(world, self.plate, world.pos(self.target))
        bottom = p[2] - self.shape.half_height
        return bool(math.hypot(p[0], p[1]) < info.size[0] - 0.01 and -0.015 < bottom - 2 * info.size[1] < 0.02)

    def success(self, world: World) -> bool:
        return self._on_plate(world) and self._resting_free(world, self.target) and self.touch.only(self.target, self.hand)

    def progress(self, world: World) -> float:
        if self.success(world):
            return 1.0
        d = float(np.linalg.norm(world.pos(self.target)[:2] - world.pos(self.plate)[:2]))
        start = float(np.linalg.norm(self.initial[self.target][:2] - self.initial[self.plate][:2]))
        return 0.2 * self.reach_score(world, self.target, self.hand) + 0.7 * self.clip01(1 - d / max(start, 1e-3))

    def instructions(self) -> Instructions:
        o, p, h = f"{self.color} {self.noun}", f"{self.plate_colors[0]} plate", hand_phrase(self.hand)
        loc = location_phrase(self.target_xy)
        return Instructions(
            gist=(f"Put the {o} on the {p} with {h}.", f"Place the {o} onto the {p} using {h}."),
            descriptive=(
                f"Pick up the {o} on {loc} with {h} and set it down on the {p}.",
                f"Use {h} to move the {o} onto the {p}, not the other plate.",
            ),
            sequential=(
                f"Reach for the {o} with {h}, grasp it, carry it over the {p}, lower it and release it.",
                f"Grasp the {o} on {loc} with {h}, lift it, move it above the {p}, and let go gently.",
            ),
        )

    def arrange_success(self, world: World) -> None:
        pp = world.pos(self.plate)
        world.set_free_pose(self.target, [pp[0], pp[1], pp[2] + self.objects[self.plate].size[1] + self.shape.half_height + 0.001])
        world.forward()

    def roles(self) -> dict[str, Any]:
        return {"target": self.target, "receptacle": self.plate, "distractor_receptacle": self.plates[1]}

    def goal(self, world: World) -> dict[str, Any]:
        info = self.objects[self.plate]
        return {"center": world.pos(self.plate).tolist(), "radius": info.size[0] - 0.01,
                "surface_z": float(world.pos(self.plate)[2] + info.size[1])}


# ============================================================================ PnP-Medium
class _ContainerTask(_SingleObjectTask):
    """Put the target into a round container (bowl or bucket)."""

    container_kind = "bowl"

    def _inside(self, world: World, body: str, radius: float) -> bool:
        info = self.objects[self.container]
        p = world_point_in(world, self.container, world.pos(body))
        return bool(math.hypot(p[0], p[1]) < info.extra["inner_radius"] + 0.005 and
                    p[2] < info.extra["height"] and p[2] > 0.0)

    def success(self, world: World) -> bool:
        return (self._inside(world, self.target, self.shape.radius) and self._resting_free(world, self.target)
                and self.touch.only(self.target, self.hand))

    def progress(self, world: World) -> float:
        if self.success(world):
            return 1.0
        d = float(np.linalg.norm(world.pos(self.target)[:2] - world.pos(self.container)[:2]))
        start = float(np.linalg.norm(self.initial[self.target][:2] - self.initial[self.container][:2]))
        lift = self.clip01((world.pos(self.target)[2] - self.initial[self.target][2]) / LIFT_HEIGHT)
        return 0.2 * self.reach_score(world, self.target, self.hand) + 0.2 * lift + 0.5 * self.clip01(1 - d / max(start, 1e-3))

    def arrange_success(self, world: World) -> None:
        c = world.pos(self.container)
        info = self.objects[self.container]
        world.set_free_pose(self.target, [c[0], c[1], c[2] + info.extra["floor"] + self.shape.half_height + 0.001])
        world.forward()

    def roles(self) -> dict[str, Any]:
        return {"target": self.target, "receptacle": self.container}

    def goal(self, world: World) -> dict[str, Any]:
        info = self.objects[self.container]
        return {"center": world.pos(self.container).tolist(), "inner_radius": info.extra["inner_radius"],
                "rim_z": float(world.pos(self.container)[2] + info.extra["height"])}


class PlaceInBowl(_ContainerTask):
    name = "place_in_bowl"
    category = Category.PNP_MEDIUM
    time_limit = 25.0
    summary = "Put a named object into the bowl (a 3-D container) beside a tray distractor."
    success_rule = "target inside the bowl (within its inner radius, below its rim), released, named hand only"

    def build(self, scene: SceneBuilder) -> None:
        rng = self.rng
        self.hand = pick_hand(rng)
        self.target_nouns = ("cube", "ball", "block")
        self._pick_target()
        placer = Placer(rng)
        self._place_target(scene, placer, HAND_Y[self.hand])
        bowl_color = pick_colors(rng, 1, exclude=(self.color,))[0]
        r_in = float(rng.uniform(0.065, 0.08))
        xy = placer.place(r_in + 0.04)
        self.container = "bowl"
        scene.add_ring_container("bowl", xy, r_in, float(rng.uniform(0.045, 0.055)), COLORS[bowl_color],
                                 flare=0.45, color=bowl_color, kind="bowl")
        self.bowl_color = bowl_color
        tray_color = pick_colors(rng, 1, exclude=(bowl_color,))[0]
        txy = placer.try_place(0.1)
        if txy is not None:
            scene.add_box_container("tray", txy, (0.07, 0.055), 0.03, COLORS[tray_color], color=tray_color,
                                    yaw=float(rng.uniform(-0.5, 0.5)))
        self._add_lookalikes(scene, placer)
        self.objects = scene.objects
        self.touch = TouchLog((self.target,))

    def instructions(self) -> Instructions:
        o, h, loc = f"{self.color} {self.noun}", hand_phrase(self.hand), location_phrase(self.target_xy)
        b = f"{self.bowl_color} bowl"
        return Instructions(
            gist=(f"Put the {o} in the bowl with {h}.", f"Place the {o} into the {b} using {h}."),
            descriptive=(
                f"Pick up the {o} on {loc} with {h} and drop it into the {b}.",
                f"Use {h} to move the {o} into the bowl, not the tray.",
            ),
            sequential=(
                f"Reach for the {o} with {h}, grasp it, lift it over the {b}, lower it inside and release it.",
                f"Grasp the {o} on {loc} with {h}, carry it above the bowl, and let it go inside the bowl.",
            ),
        )


class BallInBucket(_ContainerTask):
    name = "ball_in_bucket"
    category = Category.PNP_MEDIUM
    time_limit = 25.0
    summary = "Put the ball of a named colour into a tall, narrow bucket (cf. 'put tennis ball into bucket')."
    success_rule = "named ball inside the bucket (within its inner radius, below its rim), released, named hand only"

    def build(self, scene: SceneBuilder) -> None:
        rng = self.rng
        self.hand = pick_hand(rng)
        self.noun = "ball"
        colors = pick_colors(rng, 3)
        self.color = colors[0]
        placer = Placer(rng)
        bucket_color = pick_colors(rng, 1, exclude=colors)[0]
        self.container = "bucket"
        r_in = float(rng.uniform(0.05, 0.06))
        xy = placer.place(r_in + 0.03)
        scene.add_ring_container("bucket", xy, r_in, float(rng.uniform(0.085, 0.1)), COLORS[bucket_color],
                                 color=bucket_color, kind="bucket", mass=0.5, segments=16)
        self.bucket_color = bucket_color
        self.shape = Shape("ball", "sphere", (float(rng.uniform(0.028, 0.032)),))
        self.target = f"{self.color}_ball"
        self.target_xy = placer.place(self.shape.radius, y_range=HAND_Y[self.hand])
        add_shape(scene, self.target, self.shape, self.target_xy, self.color, mass=0.06)
        for c in colors[1:]:
            xy = placer.try_place(0.03)
            if xy is not None:
                add_shape(scene, f"{c}_ball", Shape("ball", "sphere", (float(rng.uniform(0.026, 0.032)),)), xy, c,
                          mass=0.06)
        add_clutter(scene, rng, placer, int(rng.integers(1, 3)), avoid=[(c, "ball") for c in colors])
        self.objects = scene.objects
        self.touch = TouchLog((self.target,))

    def instructions(self) -> Instructions:
        b, h, loc = f"{self.color} ball", hand_phrase(self.hand), location_phrase(self.target_xy)
        return Instructions(
            gist=(f"Put the {b} into the bucket with {h}.", f"Drop the {b} in the {self.bucket_color} bucket using {h}."),
            descriptive=(
                f"Pick up the {b} on {loc} with {h} and put it into the tall bucket.",
                f"Use {h} to place the {b}, not the other balls, inside the {self.bucket_color} bucket.",
            ),
            sequential=(
                f"Reach for the {b} with {h}, grasp it, lift it above the bucket opening, and release it inside.",
                f"Grasp the {b} on {loc} with {h}, raise it over the bucket rim, and drop it in.",
            ),
        )


# ============================================================================ PnP-Hard
class StackCubes(Task):
    name = "stack_cubes"
    category = Category.PNP_HARD
    time_limit = 30.0
    summary = "Stack one named cube on another named cube (three cubes, small tolerances)."
    success_rule = "top cube resting centred on the base cube (xy within 60 % of its half size, faces in contact), released"

    def build(self, scene: SceneBuilder) -> None:
        rng = self.rng
        self.hand = pick_hand(rng)
        self.colors = pick_colors(rng, 3)
        placer = Placer(rng, gap=0.03)
        self.half = {}
        for i, c in enumerate(self.colors):
            h = float(rng.uniform(0.022, 0.027))
            xy = placer.place(h * 1.5, y_range=HAND_Y[self.hand] if i < 2 else (-0.3, 0.3))
            add_shape(scene, f"{c}_cube", Shape("cube", "box", (h, h, h)), xy, c, yaw=float(rng.uniform(-0.8, 0.8)))
            self.half[f"{c}_cube"] = h
        self.top, self.base = f"{self.colors[0]}_cube", f"{self.colors[1]}_cube"
        self.top_xy = placer.placed[0][:2]
        add_clutter(scene, rng, placer, int(rng.integers(1, 3)), avoid=[(c, "cube") for c in self.colors])
        self.objects = scene.objects
        self.touch = TouchLog((self.top, self.base))

    def _stacked(self, world: World) -> bool:
        p = world_point_in(world, self.base, world.pos(self.top))
        ht, hb = self.half[self.top], self.half[self.base]
        return bool(abs(p[0]) < 0.6 * hb and abs(p[1]) < 0.6 * hb and abs(p[2] - (ht + hb)) < 0.01
                    and world.pos(self.base)[2] < self.table_z() + hb + 0.01)

    def success(self, world: World) -> bool:
        return (self._stacked(world) and not world.hands_touching(self.top) and not world.hands_touching(self.base)
                and world.linear_speed(self.top) < REST_SPEED and self.touch.only(self.top, self.hand))

    def progress(self, world: World) -> float:
        if self.success(world):
            return 1.0
        d = float(np.linalg.norm(world.pos(self.top)[:2] - world.pos(self.base)[:2]))
        start = float(np.linalg.norm(self.initial[self.top][:2] - self.initial[self.base][:2]))
        lift = self.clip01((world.pos(self.top)[2] - self.initial[self.top][2]) / (2 * self.half[self.base]))
        return 0.2 * self.reach_score(world, self.top, self.hand) + 0.3 * lift + 0.4 * self.clip01(1 - d / max(start, 1e-3))

    def instructions(self) -> Instructions:
        t, b, h = f"{self.colors[0]} cube", f"{self.colors[1]} cube", hand_phrase(self.hand)
        loc = location_phrase(self.top_xy)
        return Instructions(
            gist=(f"Stack the {t} on the {b} with {h}.", f"Put the {t} on top of the {b} using {h}."),
            descriptive=(
                f"Pick up the {t} on {loc} with {h} and place it squarely on top of the {b}.",
                f"Use {h} to stack the {t} onto the {b}; leave the third cube where it is.",
            ),
            sequential=(
                f"Reach for the {t} with {h}, grasp it, lift it above the {b}, align it, lower it and release it.",
                f"Grasp the {t} on {loc} with {h}, carry it over the {b}, set it down centred, and let go.",
            ),
        )

    def arrange_success(self, world: World) -> None:
        b = world.pos(self.base)
        world.set_free_pose(self.top, [b[0], b[1], b[2] + self.half[self.base] + self.half[self.top] + 0.0005],
                            world.quat(self.base))
        world.forward()

    def roles(self) -> dict[str, Any]:
        return {"target": self.top, "base": self.base}

    def goal(self, world: World) -> dict[str, Any]:
        b = world.pos(self.base)
        return {"center": [float(b[0]), float(b[1]), float(b[2] + self.half[self.base] + self.half[self.top])],
                "quat": world.quat(self.base).tolist(), "tolerance_xy": 0.6 * self.half[self.base]}


class PackTwoObjects(Task):
    name = "pack_two_objects"
    category = Category.PNP_HARD
    time_limit = 45.0
    summary = "Put two named objects into the box, one after the other (multi-step)."
    success_rule = "both targets inside the box (inside its walls, below the rim), released"

    def build(self, scene: SceneBuilder) -> None:
        rng = self.rng
        self.hand = "either"
        placer = Placer(rng)
        box_color = pick_colors(rng, 1, exclude=("black",))[0]
        self.box_color = box_color
        self.box_half = (float(rng.uniform(0.075, 0.09)), float(rng.uniform(0.065, 0.08)))
        bx = float(rng.uniform(0.47, 0.55))
        by = float(rng.uniform(-0.08, 0.08))
        placer.reserve(bx, by, math.hypot(*self.box_half) + 0.01)
        scene.add_box_container("box", (bx, by), self.box_half, 0.045, COLORS[box_color], color=box_color,
                                kind="box", yaw=float(rng.uniform(-0.4, 0.4)), mass=0.6)
        colors = pick_colors(rng, 4, exclude=(box_color,))
        nouns = [str(n) for n in rng.choice(["cube", "ball", "block"], size=2, replace=True)]
        self.targets, self.shapes, self.names = [], {}, []
        for i, (c, n) in enumerate(zip(colors[:2], nouns, strict=True)):
            shape = random_shape(rng, n)
            xy = placer.place(shape.radius, y_range=(0.06, 0.3) if i == 0 else (-0.3, -0.06))
            name = f"{c}_{n}"
            add_shape(scene, name, shape, xy, c, yaw=float(rng.uniform(-math.pi, math.pi)))
            self.targets.append(name)
            self.shapes[name] = shape
            self.names.append(f"{c} {n}")
        # look-alikes: same nouns in the two unused colours
        for c, n in zip(colors[2:], nouns, strict=True):
            shape = random_shape(rng, n)
            xy = placer.try_place(shape.radius)
            if xy is not None and f"{c}_{n}" not in scene.objects:
                add_shape(scene, f"{c}_{n}", shape, xy, c, yaw=float(rng.uniform(-math.pi, math.pi)))
        add_clutter(scene, rng, placer, int(rng.integers(0, 2)), avoid=[(c, n) for c, n in zip(colors[:2], nouns, strict=True)])
        self.objects = scene.objects

    def _in_box(self, world: World, body: str) -> bool:
        p = world_point_in(world, "box", world.pos(body))
        hx, hy = self.box_half
        return bool(abs(p[0]) < hx and abs(p[1]) < hy and 0.0 < p[2] < 0.051 + self.shapes[body].half_height)

    def success(self, world: World) -> bool:
        return all(self._in_box(world, t) and not world.hands_touching(t) and world.linear_speed(t) < REST_SPEED
                   for t in self.targets)

    def progress(self, world: World) -> float:
        if self.success(world):
            return 1.0
        return 0.45 * sum(self._in_box(world, t) for t in self.targets) + 0.05 * max(
            self.reach_score(world, t) for t in self.targets)

    def instructions(self) -> Instructions:
        a, b = self.names
        return Instructions(
            gist=(f"Put the {a} and the {b} into the box.", f"Pack the {a} and the {b} in the {self.box_color} box."),
            descriptive=(
                f"Pick up the {a} on the left side and the {b} on the right side and place both inside the "
                f"{self.box_color} box in the middle.",
                f"Move the {a} and then the {b} into the {self.box_color} box; leave everything else on the table.",
            ),
            sequential=(
                f"Grasp the {a} with the left hand, drop it into the box, then grasp the {b} with the right hand "
                "and drop it into the box too.",
                f"Reach for the {a}, lift it into the box and release it; then reach for the {b}, lift it into "
                "the box and release it.",
            ),
        )

    def arrange_success(self, world: World) -> None:
        c = world.pos("box")
        R = world.xmat("box")
        for k, t in enumerate(self.targets):
            off = R @ np.array([0.0, (k - 0.5) * self.box_half[1], 0.0])
            world.set_free_pose(t, [c[0] + off[0], c[1] + off[1], c[2] + 0.006 + self.shapes[t].half_height + 0.001])
        world.forward()

    def roles(self) -> dict[str, Any]:
        return {"targets": list(self.targets), "receptacle": "box"}

    def goal(self, world: World) -> dict[str, Any]:
        return {"center": world.pos("box").tolist(), "quat": world.quat("box").tolist(),
                "inner_half": list(self.box_half), "rim_z": float(world.pos("box")[2] + 0.051)}


TASKS = (PickUpObject, PlaceOnPlate, PlaceInBowl, BallInBucket, StackCubes, PackTwoObjects)
