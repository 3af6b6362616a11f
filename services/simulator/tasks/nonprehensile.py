"""Non-prehensile tasks: push, press, and articulated objects (laptop lid, drawers)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from services.simulator.mjcf import sub, yaw_quat
from services.simulator.scene import ObjectInfo, SceneBuilder
from services.simulator.tasks.base import Category, Instructions, Task, TouchLog, World, world_point_in
from services.simulator.tasks.common import (
    COLORS, HAND_Y, Placer, Shape, add_clutter, add_shape, hand_phrase, location_phrase, pick_colors, pick_hand,
)


class PushToTarget(Task):
    name = "push_to_target"
    category = Category.NON_PREHENSILE
    time_limit = 25.0
    summary = "Push a named block onto the square of a named colour without lifting it."
    success_rule = "block centre inside the named square, never lifted more than 2 cm, named hand only"

    MAX_LIFT = 0.02

    def build(self, scene: SceneBuilder) -> None:
        rng = self.rng
        self.hand = pick_hand(rng)
        self.color, alt = pick_colors(rng, 2)
        self.zone_colors = pick_colors(rng, 2, exclude=(self.color, alt))
        placer = Placer(rng)
        half = (float(rng.uniform(0.03, 0.036)), float(rng.uniform(0.03, 0.036)), float(rng.uniform(0.018, 0.024)))
        self.shape = Shape("block", "box", half)
        y_lo, y_hi = HAND_Y[self.hand]
        self.block = f"{self.color}_block"
        self.block_xy = placer.place(self.shape.radius, y_range=(y_lo, y_hi))
        add_shape(scene, self.block, self.shape, self.block_xy, self.color, mass=0.15,
                  yaw=float(rng.uniform(-0.5, 0.5)))
        # zones: the named one 10-20 cm from the block, inside the hand's band
        self.zone_half = float(rng.uniform(0.05, 0.06))
        self.zones = []
        for k, c in enumerate(self.zone_colors):
            for _ in range(200):
                if k == 0:
                    a = rng.uniform(-math.pi, math.pi)
                    d = rng.uniform(0.11, 0.2)
                    x, y = self.block_xy[0] + d * math.cos(a), self.block_xy[1] + d * math.sin(a)
                    ok = 0.38 < x < 0.62 and y_lo < y < y_hi
                else:
                    x, y = rng.uniform(0.38, 0.62), rng.uniform(-0.28, 0.28)
                    ok = True
                if ok and placer.free(float(x), float(y), self.zone_half * 1.2):
                    break
            else:
                raise RuntimeError("could not place the target zone")
            placer.reserve(float(x), float(y), self.zone_half * 1.2)
            scene.add_marker(f"{c}_square", (x, y), (self.zone_half, self.zone_half), COLORS[c], color=c,
                             kind="target_zone")
            self.zones.append(f"{c}_square")
        self.zone = self.zones[0]
        add_shape(scene, f"{alt}_block", Shape("block", "box", half), placer.place(self.shape.radius), alt, mass=0.15)
        add_clutter(scene, rng, placer, int(rng.integers(1, 3)), avoid=[(self.color, "block")])
        self.objects = scene.objects
        self.touch = TouchLog((self.block,))
        self.max_rise = 0.0

    def bind(self, world: World) -> None:
        super().bind(world)
        self.rest_z = float(world.pos(self.block)[2])

    def update(self, world: World) -> None:
        super().update(world)
        self.max_rise = max(self.max_rise, float(world.pos(self.block)[2]) - self.rest_z)

    def _in_zone(self, world: World) -> bool:
        p = world_point_in(world, self.zone, world.pos(self.block))
        return bool(abs(p[0]) < self.zone_half and abs(p[1]) < self.zone_half)

    def success(self, world: World) -> bool:
        return (self._in_zone(world) and self.max_rise < self.MAX_LIFT and self.touch.only(self.block, self.hand)
                and abs(world.pos(self.block)[2] - self.rest_z) < 0.005)

    def progress(self, world: World) -> float:
        if self.success(world):
            return 1.0
        d = float(np.linalg.norm(world.pos(self.block)[:2] - world.pos(self.zone)[:2]))
        start = float(np.linalg.norm(self.initial[self.block][:2] - world.pos(self.zone)[:2]))
        return 0.2 * self.reach_score(world, self.block, self.hand) + 0.7 * self.clip01(1 - d / max(start, 1e-3))

    def instructions(self) -> Instructions:
        b, z, h = f"{self.color} block", f"{self.zone_colors[0]} square", hand_phrase(self.hand)
        loc = location_phrase(self.block_xy)
        return Instructions(
            gist=(f"Push the {b} onto the {z} with {h}.", f"Slide the {b} into the {z} using {h}."),
            descriptive=(
                f"Push the {b} on {loc} across the table with {h} until it sits on the {z}.",
                f"Use {h} to slide the {b} onto the {z} without picking it up.",
            ),
            sequential=(
                f"Place {h} behind the {b}, push it along the table toward the {z}, and stop when it is inside.",
                f"Reach {h} to the far side of the {b} from the {z}, press it against the block, and slide it onto the square.",
            ),
        )

    def arrange_success(self, world: World) -> None:
        z = world.pos(self.zone)
        world.set_free_pose(self.block, [z[0], z[1], self.rest_z])
        world.forward()

    def roles(self) -> dict[str, Any]:
        return {"target": self.block, "goal_zone": self.zone, "distractor_zone": self.zones[1]}

    def goal(self, world: World) -> dict[str, Any]:
        return {"center": world.pos(self.zone).tolist(), "half": self.zone_half, "max_lift": self.MAX_LIFT}


class PressButton(Task):
    name = "press_button"
    category = Category.NON_PREHENSILE
    time_limit = 15.0
    summary = "Press the button of a named colour on a panel of three."
    success_rule = "named button pushed down at least 60 % of its travel; pressing another button fails the episode"

    TRAVEL = 0.01
    PRESSED = 0.6

    def build(self, scene: SceneBuilder) -> None:
        rng = self.rng
        self.hand = pick_hand(rng)
        self.colors = pick_colors(rng, 3, exclude=("white", "black"))
        placer = Placer(rng)
        x = float(rng.uniform(0.44, 0.56))
        y = float(rng.uniform(-0.12, 0.12))
        yaw = float(rng.uniform(-0.35, 0.35))
        placer.reserve(x, y, 0.17)
        half = (0.05, 0.15, 0.02)
        panel = sub(scene.worldbody, "body", name="button_panel", pos=(x, y, scene.table_z(half[2])), quat=yaw_quat(yaw),
                    childclass="object")
        sub(panel, "geom", name="button_panel_geom", type="box", size=half, rgba="0.25 0.25 0.28 1")
        order = rng.permutation(3)
        self.buttons = []
        for k, i in enumerate(order):
            c = self.colors[i]
            b = sub(panel, "body", name=f"{c}_button", pos=(0, (k - 1) * 0.095, half[2]))
            sub(b, "joint", name=f"{c}_button_press", type="slide", axis="0 0 1", range=(-self.TRAVEL, 0),
                stiffness=180, damping=2.0, springref=0)
            sub(b, "geom", name=f"{c}_button_cap", type="cylinder", size=(0.022, 0.009), pos=(0, 0, 0.009),
                rgba=COLORS[c], mass=0.01)
            scene.exclude("button_panel", f"{c}_button")
            scene.objects[f"{c}_button"] = ObjectInfo(f"{c}_button", "button", (0.022, 0.009), c, movable=False,
                                                       extra={"travel": self.TRAVEL})
            self.buttons.append(f"{c}_button")
        scene.objects["button_panel"] = ObjectInfo("button_panel", "fixture", half, "", movable=False)
        self.target = f"{self.colors[0]}_button"
        self.panel_xy = (x, y)
        add_clutter(scene, rng, placer, int(rng.integers(1, 4)))
        self.objects = scene.objects
        self.pressed: set[str] = set()

    def depth(self, world: World, button: str) -> float:
        return -world.joint_q(f"{button}_press") / self.TRAVEL

    def update(self, world: World) -> None:
        super().update(world)
        for b in self.buttons:
            if self.depth(world, b) >= self.PRESSED:
                self.pressed.add(b)

    def success(self, world: World) -> bool:
        return (self.target in self.pressed or self.depth(world, self.target) >= self.PRESSED) and not self.failure(world)

    def failure(self, world: World) -> bool:
        return any(b in self.pressed for b in self.buttons if b != self.target)

    def progress(self, world: World) -> float:
        if self.success(world):
            return 1.0
        return 0.5 * self.reach_score(world, self.target, self.hand) + 0.4 * self.clip01(self.depth(world, self.target) / self.PRESSED)

    def instructions(self) -> Instructions:
        b, h = f"{self.colors[0]} button", hand_phrase(self.hand)
        return Instructions(
            gist=(f"Press the {b} with {h}.", f"Push the {b} using {h}."),
            descriptive=(
                f"Press down the {b} on the panel in {location_phrase(self.panel_xy)} with {h}.",
                f"Use {h} to push the {b}, not the other two buttons.",
            ),
            sequential=(
                f"Move {h} above the {b}, press it straight down, then lift the hand away.",
                f"Reach toward the panel with {h}, push the {b} until it clicks, and release.",
            ),
        )

    def arrange_success(self, world: World) -> None:
        world.set_joint_q(f"{self.target}_press", -self.TRAVEL)
        world.forward()
        self.update(world)

    def roles(self) -> dict[str, Any]:
        return {"target": self.target, "distractors": [b for b in self.buttons if b != self.target]}

    def goal(self, world: World) -> dict[str, Any]:
        p = world.pos(self.target)
        return {"press_point": [float(p[0]), float(p[1]), float(p[2] + 0.018)], "travel": self.TRAVEL,
                "pressed_fraction": self.PRESSED}


class CloseLaptop(Task):
    name = "close_laptop"
    category = Category.NON_PREHENSILE
    time_limit = 25.0
    summary = "Close the lid of an open laptop (a hinged, articulated object)."
    success_rule = "lid angle below 0.15 rad (closed)"

    CLOSED = 0.15

    def build(self, scene: SceneBuilder) -> None:
        rng = self.rng
        self.hand = "either"
        placer = Placer(rng)
        x = float(rng.uniform(0.5, 0.56))
        y = float(rng.uniform(-0.1, 0.1))
        yaw = float(rng.uniform(-0.35, 0.35))
        placer.reserve(x, y, 0.19)
        self.color = str(rng.choice(["black", "white", "blue"]))
        rgba = {"black": (0.15, 0.15, 0.17, 1), "white": (0.82, 0.83, 0.85, 1), "blue": (0.2, 0.3, 0.55, 1)}[self.color]
        hx, hy, hz = 0.08, 0.12, 0.009
        base = sub(scene.worldbody, "body", name="laptop", pos=(x, y, scene.table_z(hz)), quat=yaw_quat(yaw),
                   childclass="object")
        sub(base, "geom", name="laptop_base", type="box", size=(hx, hy, hz), rgba=rgba, mass=1.2)
        sub(base, "geom", name="laptop_keys", type="box", size=(hx * 0.6, hy * 0.85, 0.0008),
            pos=(-0.01, 0, hz + 0.0008), rgba="0.3 0.3 0.32 1", contype=0, conaffinity=0)
        lid = sub(base, "body", name="laptop_lid", pos=(hx, 0, hz))
        # Open past upright, resting against the hinge stop (a lid short of upright would fall shut:
        # MuJoCo's friction loss is soft and creeps under gravity); the stop angle is randomised.
        self.start_angle = float(rng.uniform(1.65, 1.85))
        sub(lid, "joint", name="laptop_hinge", type="hinge", axis="0 1 0", range=(0.0, self.start_angle + 0.01),
            damping=0.08, frictionloss=0.12)
        sub(lid, "geom", name="laptop_lid_geom", type="box", size=(hx, hy, 0.005), pos=(-hx, 0, 0.005), rgba=rgba,
            mass=0.3)
        sub(lid, "geom", name="laptop_screen", type="box", size=(hx * 0.85, hy * 0.88, 0.0008), pos=(-hx, 0, 0.0002),
            rgba="0.05 0.1 0.2 1", contype=0, conaffinity=0)
        scene.exclude("laptop", "laptop_lid")
        scene.objects["laptop"] = ObjectInfo("laptop", "laptop", (hx, hy, hz), self.color, movable=False,
                                             extra={"lid_length": 2 * hx})
        self.laptop_xy = (x, y)
        add_clutter(scene, rng, placer, int(rng.integers(1, 4)))
        self.objects = scene.objects

    def initial_joints(self) -> dict[str, float]:
        return {"laptop_hinge": self.start_angle}

    def angle(self, world: World) -> float:
        return world.joint_q("laptop_hinge")

    def success(self, world: World) -> bool:
        return self.angle(world) < self.CLOSED

    def progress(self, world: World) -> float:
        if self.success(world):
            return 1.0
        return 0.2 * self.reach_score(world, "laptop_lid") + 0.7 * self.clip01(1 - self.angle(world) / self.start_angle)

    def instructions(self) -> Instructions:
        loc = location_phrase(self.laptop_xy)
        return Instructions(
            gist=("Close the laptop.", "Shut the laptop lid.", "Fold the laptop closed."),
            descriptive=(
                f"Close the lid of the {self.color} laptop on {loc} until it lies flat on the keyboard.",
                f"Push the open screen of the {self.color} laptop down so the laptop is closed.",
            ),
            sequential=(
                "Reach to the top edge of the laptop screen, pull it forward past upright, then press it down flat.",
                "Hook over the top edge of the lid, tilt the lid toward the keyboard, and push it shut.",
            ),
        )

    def arrange_success(self, world: World) -> None:
        world.set_joint_q("laptop_hinge", 0.02)
        world.forward()

    def roles(self) -> dict[str, Any]:
        return {"target": "laptop_lid", "joint": "laptop_hinge"}

    def goal(self, world: World) -> dict[str, Any]:
        lid = world.model.body("laptop_lid").id
        R = world.data.xmat[lid].reshape(3, 3)
        edge = world.data.xpos[lid] + R @ np.array([-0.16, 0.0, 0.01])
        return {"joint": "laptop_hinge", "angle": self.angle(world), "closed_below": self.CLOSED,
                "hinge_pos": world.data.xpos[lid].tolist(), "lid_edge": edge.tolist()}


class OpenDrawer(Task):
    name = "open_drawer"
    category = Category.NON_PREHENSILE
    time_limit = 25.0
    summary = "Pull open the named (top or bottom) drawer of a two-drawer cabinet."
    success_rule = "named drawer pulled out at least 8 cm while the other stays within 3 cm"

    OPEN = 0.08
    RANGE = 0.14

    def build(self, scene: SceneBuilder) -> None:
        rng = self.rng
        self.hand = pick_hand(rng)
        self.which = str(rng.choice(["top", "bottom"]))
        placer = Placer(rng)
        x = float(rng.uniform(0.62, 0.66))
        y = float(rng.uniform(-0.06, 0.06)) + (0.08 if self.hand == "left" else -0.08)
        yaw = float(rng.uniform(-0.25, 0.25))
        placer.reserve(x - 0.06, y, 0.16)
        self.color = pick_colors(rng, 1, exclude=("black",))[0]
        rgba = COLORS[self.color]
        d, w, h, t = 0.09, 0.13, 0.075, 0.008  # half depth, half width, half height, wall
        cab = sub(scene.worldbody, "body", name="cabinet", pos=(x, y, scene.table_z(0)), quat=yaw_quat(yaw),
                  childclass="object")
        for name, size, pos in (("back", (t, w, h), (d - t, 0, h)), ("left", (d, t, h), (0, w - t, h)),
                                ("right", (d, t, h), (0, -(w - t), h)), ("top", (d, w, t), (0, 0, 2 * h - t)),
                                ("shelf", (d, w, t / 2), (0, 0, h)), ("floor", (d, w, t / 2), (0, 0, t / 2))):
            sub(cab, "geom", name=f"cabinet_{name}", type="box", size=size, pos=pos, rgba=rgba)
        for label, zc in (("bottom", h / 2 + t / 4), ("top", 1.5 * h + t / 4)):
            body = sub(cab, "body", name=f"{label}_drawer", pos=(0, 0, zc))
            sub(body, "joint", name=f"{label}_drawer_slide", type="slide", axis="-1 0 0", range=(0, self.RANGE),
                damping=4.0, frictionloss=1.0)
            dh = h / 2 - t
            dw = w - t - 0.003
            dd = d - t - 0.004
            sub(body, "geom", type="box", size=(dd, dw, 0.003), pos=(-0.004, 0, -dh + 0.003), rgba=rgba, mass=0.1)
            for sy in (-1, 1):
                sub(body, "geom", type="box", size=(dd, 0.003, dh * 0.8), pos=(-0.004, sy * (dw - 0.003), -dh * 0.2),
                    rgba=rgba, mass=0.03)
            sub(body, "geom", type="box", size=(0.003, dw, dh * 0.8), pos=(dd - 0.004, 0, -dh * 0.2), rgba=rgba, mass=0.03)
            sub(body, "geom", name=f"{label}_drawer_front", type="box", size=(0.005, w - 0.002, dh + 0.002),
                pos=(-d - 0.004, 0, 0), rgba="0.85 0.85 0.82 1", mass=0.08)
            sub(body, "geom", name=f"{label}_drawer_handle", type="capsule", fromto=(-d - 0.035, -0.045, 0, -d - 0.035, 0.045, 0),
                size=0.007, rgba="0.3 0.3 0.32 1", mass=0.02)
            for sy in (-1, 1):
                sub(body, "geom", type="capsule", fromto=(-d - 0.009, sy * 0.045, 0, -d - 0.035, sy * 0.045, 0), size=0.006,
                    rgba="0.3 0.3 0.32 1", mass=0.005)
            scene.exclude("cabinet", f"{label}_drawer")
            scene.objects[f"{label}_drawer"] = ObjectInfo(f"{label}_drawer", "drawer", (dd, dw, dh), self.color,
                                                          movable=False, extra={"range": self.RANGE})
        scene.objects["cabinet"] = ObjectInfo("cabinet", "cabinet", (d, w, h), self.color, movable=False)
        self.cabinet_xy = (x, y)
        add_clutter(scene, rng, placer, int(rng.integers(1, 4)))
        self.objects = scene.objects

    def opening(self, world: World, label: str) -> float:
        return world.joint_q(f"{label}_drawer_slide")

    def success(self, world: World) -> bool:
        other = "bottom" if self.which == "top" else "top"
        return self.opening(world, self.which) >= self.OPEN and self.opening(world, other) < 0.03

    def progress(self, world: World) -> float:
        if self.success(world):
            return 1.0
        return 0.3 * self.reach_score(world, f"{self.which}_drawer", self.hand) + 0.6 * self.clip01(
            self.opening(world, self.which) / self.OPEN)

    def instructions(self) -> Instructions:
        dr, h = f"{self.which} drawer", hand_phrase(self.hand)
        return Instructions(
            gist=(f"Open the {dr} with {h}.", f"Pull out the {dr} using {h}."),
            descriptive=(
                f"Pull the {dr} of the {self.color} cabinet at {location_phrase(self.cabinet_xy)} open with {h}.",
                f"Use {h} to slide the {dr} of the cabinet out; keep the other drawer closed.",
            ),
            sequential=(
                f"Reach {h} to the handle of the {dr}, hook behind it, and pull the drawer toward the body.",
                f"Grasp the handle of the {dr} with {h}, pull the drawer out, and let go.",
            ),
        )

    def arrange_success(self, world: World) -> None:
        world.set_joint_q(f"{self.which}_drawer_slide", self.OPEN + 0.02)
        world.forward()

    def roles(self) -> dict[str, Any]:
        return {"target": f"{self.which}_drawer", "handle": f"{self.which}_drawer_handle",
                "joint": f"{self.which}_drawer_slide"}

    def goal(self, world: World) -> dict[str, Any]:
        g = world.model.geom(f"{self.which}_drawer_handle").id
        return {"joint": f"{self.which}_drawer_slide", "opening": self.opening(world, self.which),
                "open_at_least": self.OPEN, "handle_pos": world.data.geom_xpos[g].tolist(),
                "pull_dir": (-world.xmat("cabinet")[:, 0]).tolist()}


TASKS = (PushToTarget, PressButton, CloseLaptop, OpenDrawer)
