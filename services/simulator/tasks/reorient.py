"""Reorientation tasks: stand a bottle up, pour the contents of a cup into a bowl."""

from __future__ import annotations

import math
from typing import Any

from services.simulator.scene import SceneBuilder
from services.simulator.tasks.base import Category, Instructions, Task, TouchLog, World, tilt, world_point_in
from services.simulator.tasks.common import (
    COLORS, HAND_Y, Placer, add_clutter, hand_phrase, location_phrase, pick_colors, pick_hand,
)

UPRIGHT = math.radians(15.0)


class UprightBottle(Task):
    name = "upright_bottle"
    category = Category.REORIENT
    time_limit = 30.0
    summary = "Stand up the lying bottle of a named colour (another bottle lies beside it)."
    success_rule = "named bottle standing on its base (axis within 15 deg of vertical, cap up), released, named hand only"

    def build(self, scene: SceneBuilder) -> None:
        rng = self.rng
        self.hand = pick_hand(rng)
        self.color, alt = pick_colors(rng, 2)
        placer = Placer(rng, gap=0.03)
        self.radius = float(rng.uniform(0.024, 0.03))
        self.half_height = float(rng.uniform(0.055, 0.07))
        foot = self.half_height + 0.06
        self.bottle = f"{self.color}_bottle"
        self.bottle_xy = placer.place(foot, y_range=HAND_Y[self.hand])
        yaw = float(rng.uniform(-math.pi, math.pi))
        scene.add_bottle(self.bottle, self.bottle_xy, self.radius, self.half_height, COLORS[self.color], lying=True,
                         yaw=yaw, color=self.color)
        xy = placer.try_place(foot)
        if xy is not None:
            scene.add_bottle(f"{alt}_bottle", xy, float(rng.uniform(0.024, 0.03)), float(rng.uniform(0.055, 0.07)),
                             COLORS[alt], lying=True, yaw=float(rng.uniform(-math.pi, math.pi)), color=alt)
        add_clutter(scene, rng, placer, int(rng.integers(1, 3)))
        self.objects = scene.objects
        self.touch = TouchLog((self.bottle,))

    def success(self, world: World) -> bool:
        standing = tilt(world, self.bottle) < UPRIGHT
        on_base = abs(world.pos(self.bottle)[2] - (self.table_z() + self.half_height)) < 0.01
        return (standing and on_base and not world.hands_touching(self.bottle)
                and world.linear_speed(self.bottle) < 0.05 and self.touch.only(self.bottle, self.hand))

    def progress(self, world: World) -> float:
        if self.success(world):
            return 1.0
        upright = self.clip01(1.0 - tilt(world, self.bottle) / (math.pi / 2))
        return 0.2 * self.reach_score(world, self.bottle, self.hand) + 0.7 * upright

    def instructions(self) -> Instructions:
        b, h, loc = f"{self.color} bottle", hand_phrase(self.hand), location_phrase(self.bottle_xy)
        return Instructions(
            gist=(f"Stand the {b} upright with {h}.", f"Set the {b} upright using {h}."),
            descriptive=(
                f"Pick up the {b} lying on {loc} with {h} and stand it on its base, cap up.",
                f"Use {h} to turn the fallen {b} upright; leave the other bottle lying.",
            ),
            sequential=(
                f"Grasp the middle of the lying {b} with {h}, lift it, rotate it until the cap points up, "
                "set it on the table and release it.",
                f"Reach for the {b} on {loc} with {h}, pick it up, turn it vertical, put it down standing, and let go.",
            ),
        )

    def arrange_success(self, world: World) -> None:
        p = world.pos(self.bottle)
        world.set_free_pose(self.bottle, [p[0], p[1], self.table_z() + self.half_height + 0.0005], [1, 0, 0, 0])
        world.forward()

    def roles(self) -> dict[str, Any]:
        return {"target": self.bottle}

    def goal(self, world: World) -> dict[str, Any]:
        return {"axis": world.up_axis(self.bottle).tolist(), "max_tilt": UPRIGHT,
                "stand_z": self.table_z() + self.half_height}


class PourIntoBowl(Task):
    name = "pour_into_bowl"
    category = Category.REORIENT
    time_limit = 35.0
    summary = "Pour the balls out of the cup of a named colour into the bowl (cf. 'pour water')."
    success_rule = "every ball of the named cup inside the bowl (within its inner radius, below its rim)"

    N_BALLS = 2

    def build(self, scene: SceneBuilder) -> None:
        rng = self.rng
        self.hand = pick_hand(rng)
        self.color, alt = pick_colors(rng, 2, exclude=("black",))
        placer = Placer(rng, gap=0.03)
        self.cup = f"{self.color}_cup"
        self.cup_inner = 0.027
        self.cup_xy = placer.place(0.05, y_range=HAND_Y[self.hand])
        scene.add_ring_container(self.cup, self.cup_xy, self.cup_inner, 0.075, COLORS[self.color], wall=0.006,
                                 segments=12, color=self.color, kind="cup", mass=0.08)
        ball_colors = pick_colors(rng, self.N_BALLS, exclude=(self.color,))
        self.balls = []
        for k, c in enumerate(ball_colors):
            name = f"ball{k}"
            dx = (k - (self.N_BALLS - 1) / 2) * 0.026
            scene.add_sphere(name, (self.cup_xy[0] + dx, self.cup_xy[1]), 0.0115, COLORS[c], mass=0.01,
                             color=c, z=scene.table_z(0.005 + 0.0125))
            self.balls.append(name)
        bowl_color = pick_colors(rng, 1, exclude=(self.color, alt))[0]
        self.bowl_color = bowl_color
        self.bowl_xy = placer.place(0.12)
        scene.add_ring_container("bowl", self.bowl_xy, float(rng.uniform(0.075, 0.085)), 0.05, COLORS[bowl_color],
                                 flare=0.45, color=bowl_color, kind="bowl", mass=0.4)
        xy = placer.try_place(0.05)
        if xy is not None:
            scene.add_ring_container(f"{alt}_cup", xy, self.cup_inner, 0.075, COLORS[alt], wall=0.006, segments=12,
                                     color=alt, kind="cup", mass=0.08)
        add_clutter(scene, rng, placer, int(rng.integers(0, 2)))
        self.objects = scene.objects
        self.touch = TouchLog((self.cup,))

    def _in_bowl(self, world: World, ball: str) -> bool:
        info = self.objects["bowl"]
        p = world_point_in(world, "bowl", world.pos(ball))
        return bool(math.hypot(p[0], p[1]) < info.extra["inner_radius"] + 0.01 and 0.0 < p[2] < info.extra["height"])

    def success(self, world: World) -> bool:
        return all(self._in_bowl(world, b) for b in self.balls) and self.touch.only(self.cup, self.hand)

    def progress(self, world: World) -> float:
        if self.success(world):
            return 1.0
        frac = sum(self._in_bowl(world, b) for b in self.balls) / len(self.balls)
        return 0.2 * self.reach_score(world, self.cup, self.hand) + 0.1 * self.clip01(tilt(world, self.cup) / 1.5) + 0.6 * frac

    def instructions(self) -> Instructions:
        c, h, b = f"{self.color} cup", hand_phrase(self.hand), f"{self.bowl_color} bowl"
        return Instructions(
            gist=(f"Pour the balls from the {c} into the bowl with {h}.", f"Empty the {c} into the {b} using {h}."),
            descriptive=(
                f"Pick up the {c} on {location_phrase(self.cup_xy)} with {h} and pour the balls inside it into the {b}.",
                f"Use {h} to tip the {c} over the {b} so both balls fall into the bowl.",
            ),
            sequential=(
                f"Grasp the {c} with {h}, lift it over the {b}, tilt it until the balls roll out into the bowl, "
                "then set the cup down.",
                f"Reach for the {c} with {h}, carry it above the bowl, turn it over to pour, and put it back upright.",
            ),
        )

    def arrange_success(self, world: World) -> None:
        c = world.pos("bowl")
        for k, b in enumerate(self.balls):
            world.set_free_pose(b, [c[0] + (k - 0.5) * 0.03, c[1], c[2] + 0.005 + 0.012])
        world.forward()

    def roles(self) -> dict[str, Any]:
        return {"target": self.cup, "contents": list(self.balls), "receptacle": "bowl"}

    def goal(self, world: World) -> dict[str, Any]:
        info = self.objects["bowl"]
        return {"center": world.pos("bowl").tolist(), "inner_radius": info.extra["inner_radius"],
                "rim_z": float(world.pos("bowl")[2] + info.extra["height"])}


TASKS = (UprightBottle, PourIntoBowl)
