"""Bimanual tasks: hand an object from one hand to the other; lift a wide box with both hands."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from services.simulator.kinematics import solve_arm_ik
from services.simulator.scene import SceneBuilder
from services.simulator.tasks.base import Category, Instructions, Task, TouchLog, World, tilt
from services.simulator.tasks.common import (
    COLORS, Placer, add_clutter, add_shape, hand_phrase, location_phrase, other_hand, pick_colors,
    pick_hand, random_shape,
)
from services.simulator.tasks.pnp import place_in_hand

HELD_HEIGHT = 0.05


class Handover(Task):
    name = "handover"
    category = Category.BIMANUAL
    time_limit = 30.0
    summary = "Pick up a named object with one hand and pass it to the other hand in the air."
    success_rule = (f"object {HELD_HEIGHT * 100:.0f} cm above its start, held by the receiving hand only, "
                    "after the giving hand held it")

    def build(self, scene: SceneBuilder) -> None:
        rng = self.rng
        self.giver = pick_hand(rng)
        self.receiver = other_hand(self.giver)
        self.hand = "both"
        self.noun = str(rng.choice(["cube", "can", "block"]))
        self.color, alt = pick_colors(rng, 2)
        placer = Placer(rng)
        self.shape = random_shape(rng, self.noun)
        self.target = f"{self.color}_{self.noun}"
        y = (0.14, 0.28) if self.giver == "left" else (-0.28, -0.14)
        self.target_xy = placer.place(self.shape.radius, y_range=y)
        add_shape(scene, self.target, self.shape, self.target_xy, self.color, yaw=float(rng.uniform(-math.pi, math.pi)))
        look = random_shape(rng, self.noun)
        xy = placer.try_place(look.radius)
        if xy is not None:
            add_shape(scene, f"{alt}_{self.noun}", look, xy, alt, yaw=float(rng.uniform(-math.pi, math.pi)))
        add_clutter(scene, rng, placer, int(rng.integers(1, 3)), avoid=[(self.color, self.noun)])
        self.objects = scene.objects
        self.touch = TouchLog((self.target,))

    def success(self, world: World) -> bool:
        hands = world.hands_touching(self.target)
        lifted = world.pos(self.target)[2] - self.initial[self.target][2] >= HELD_HEIGHT
        gave = self.giver in self.touch.touched.get(self.target, set())
        return lifted and gave and hands == {self.receiver}

    def progress(self, world: World) -> float:
        if self.success(world):
            return 1.0
        touched = self.touch.touched.get(self.target, set())
        lift = self.clip01((world.pos(self.target)[2] - self.initial[self.target][2]) / HELD_HEIGHT)
        recv = 1.0 if self.receiver in world.hands_touching(self.target) else 0.0
        return 0.15 * self.reach_score(world, self.target, self.giver) + 0.15 * (self.giver in touched) + 0.3 * lift + 0.3 * recv

    def instructions(self) -> Instructions:
        o, g, r = f"{self.color} {self.noun}", hand_phrase(self.giver), hand_phrase(self.receiver)
        return Instructions(
            gist=(f"Hand over the {o} from {g} to {r}.", f"Pass the {o} from {g} to {r}."),
            descriptive=(
                f"Pick up the {o} on {location_phrase(self.target_xy)} with {g} and pass it to {r} in the air.",
                f"Lift the {o} with {g}, then give it to {r} so that only {r} holds it.",
            ),
            sequential=(
                f"Grasp the {o} with {g} and lift it; bring it to the middle, close {r} around it, then open {g}.",
                f"Reach for the {o} with {g}, raise it toward {r}, let {r} grasp it, and release it from {g}.",
            ),
        )

    def arrange_success(self, world: World) -> None:
        self.touch.touched.setdefault(self.target, set()).add(self.giver)
        place_in_hand(world, self.target, self.receiver, self.shape.half_height)
        world.forward()

    def roles(self) -> dict[str, Any]:
        return {"target": self.target, "giver": self.giver, "receiver": self.receiver}

    def goal(self, world: World) -> dict[str, Any]:
        return {"held_height": HELD_HEIGHT, "start_pos": self.initial[self.target].tolist()}


class LiftBox(Task):
    name = "lift_box"
    category = Category.BIMANUAL
    time_limit = 25.0
    summary = "Lift a box too wide for one hand with both hands, keeping it level."
    success_rule = f"box {HELD_HEIGHT * 100:.0f} cm above its start, touched by both hands, tilted under 20 deg"

    def build(self, scene: SceneBuilder) -> None:
        rng = self.rng
        self.hand = "both"
        self.color = pick_colors(rng, 1)[0]
        placer = Placer(rng)
        self.half = (float(rng.uniform(0.06, 0.075)), float(rng.uniform(0.13, 0.155)), float(rng.uniform(0.05, 0.065)))
        x, y = float(rng.uniform(0.46, 0.52)), float(rng.uniform(-0.03, 0.03))
        placer.reserve(x, y, math.hypot(self.half[0], self.half[1]) + 0.02)
        scene.add_box("box", (x, y), self.half, COLORS[self.color], yaw=float(rng.uniform(-0.2, 0.2)), mass=0.4,
                      color=self.color, kind="big_box")
        self.box_xy = (x, y)
        add_clutter(scene, rng, placer, int(rng.integers(1, 4)))
        self.objects = scene.objects

    def success(self, world: World) -> bool:
        lifted = world.pos("box")[2] - self.initial["box"][2] >= HELD_HEIGHT
        return lifted and world.hands_touching("box") == {"left", "right"} and tilt(world, "box") < math.radians(20)

    def progress(self, world: World) -> float:
        if self.success(world):
            return 1.0
        both = len(world.hands_touching("box")) / 2
        lift = self.clip01((world.pos("box")[2] - self.initial["box"][2]) / HELD_HEIGHT)
        reach = 0.5 * (self.reach_score(world, "box", "left") + self.reach_score(world, "box", "right"))
        return 0.2 * reach + 0.3 * both + 0.4 * lift

    def instructions(self) -> Instructions:
        b = f"{self.color} box"
        return Instructions(
            gist=(f"Lift the {b} with both hands.", f"Raise the {b} using both hands."),
            descriptive=(
                f"Hold the wide {b} in {location_phrase(self.box_xy)} from both sides and lift it off the table.",
                f"Press both hands against the left and right sides of the {b} and raise it, keeping it level.",
            ),
            sequential=(
                f"Place the left hand on the left side and the right hand on the right side of the {b}, squeeze "
                "inward, and lift it together.",
                f"Reach both hands to the ends of the {b}, press them against it, lift it a few centimetres, and hold it.",
            ),
        )

    def arrange_success(self, world: World) -> None:
        # A state, not a trajectory: palms moved (IK) onto the top of the raised box, 1 mm inside it.
        c = self.initial["box"]
        z_top = float(c[2]) + HELD_HEIGHT + 0.01 + self.half[2]
        for side, s in (("left", 1.0), ("right", -1.0)):
            sid = world.model.site(f"{side}_palm_center").id
            R = world.data.site_xmat[sid].reshape(3, 3).copy()
            target = np.array([c[0], c[1] + s * (self.half[1] - 0.04), z_top - 0.001])
            solve_arm_ik(world.model, world.data, side, f"{side}_palm_center", target, R, iterations=200, rot_weight=0.5)
        world.set_free_pose("box", [c[0], c[1], z_top - self.half[2]], [1, 0, 0, 0])
        world.forward()

    def roles(self) -> dict[str, Any]:
        return {"target": "box"}

    def goal(self, world: World) -> dict[str, Any]:
        R = world.xmat("box")
        c = world.pos("box")
        return {"held_height": HELD_HEIGHT, "start_pos": self.initial["box"].tolist(),
                "left_face": (c + R @ np.array([0, self.half[1], 0])).tolist(),
                "right_face": (c - R @ np.array([0, self.half[1], 0])).tolist(), "half": list(self.half)}


TASKS = (Handover, LiftBox)
