"""Contact-rich tasks: wipe a stain with a sponge, insert a peg into a tight hole."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from services.simulator.mjcf import sub, yaw_quat
from services.simulator.scene import ObjectInfo, SceneBuilder
from services.simulator.tasks.base import Category, Instructions, Task, TouchLog, World, tilt, world_point_in
from services.simulator.tasks.common import (
    COLORS, HAND_Y, Placer, add_clutter, hand_phrase, location_phrase, pick_colors, pick_hand,
)


class WipeStain(Task):
    name = "wipe_stain"
    category = Category.CONTACT_RICH
    time_limit = 40.0
    summary = "Wipe the stain of a named colour off the table with a sponge (cf. 'wipe whiteboard')."
    success_rule = "90 % of the named stain's cells swept by the sponge's face while it presses on the table"

    CELL = 0.025
    GRID = (4, 3)
    CLEAN = 0.9

    def build(self, scene: SceneBuilder) -> None:
        rng = self.rng
        self.hand = pick_hand(rng)
        self.stain_colors = pick_colors(rng, 2, exclude=("white",))
        placer = Placer(rng, gap=0.03)
        sx, sy = self.GRID[0] * self.CELL / 2, self.GRID[1] * self.CELL / 2
        self.cells: dict[str, list[str]] = {}
        self.stains = []
        self.sponge_half = (0.045, 0.03, 0.016)
        for k, c in enumerate(self.stain_colors):
            x, y = placer.place(math.hypot(sx, sy), y_range=HAND_Y[self.hand] if k == 0 else (-0.3, 0.3))
            if k == 0:
                self.stain_xy = (x, y)
                sponge_xy = placer.place(0.06, y_range=HAND_Y[self.hand])
            yaw = float(rng.uniform(-0.6, 0.6))
            body = sub(scene.worldbody, "body", name=f"{c}_stain", pos=(x, y, scene.table_z(0.0006)), quat=yaw_quat(yaw))
            names = []
            for i in range(self.GRID[0]):
                for j in range(self.GRID[1]):
                    name = f"{c}_stain_cell{i}{j}"
                    px, py = (i + 0.5) * self.CELL - sx, (j + 0.5) * self.CELL - sy
                    shade = 0.85 + 0.15 * float(rng.random())
                    rgba = [*(np.asarray(COLORS[c][:3]) * shade), 1.0]
                    sub(body, "geom", name=name, type="box", size=(self.CELL / 2, self.CELL / 2, 0.0006), pos=(px, py, 0),
                        rgba=rgba, class_="marker")
                    names.append(name)
            scene.objects[f"{c}_stain"] = ObjectInfo(f"{c}_stain", "stain", (sx, sy), c, movable=False,
                                                     extra={"cell": self.CELL})
            self.cells[f"{c}_stain"] = names
            self.stains.append(f"{c}_stain")
        self.stain = self.stains[0]
        sponge_color = str(rng.choice(["yellow", "green", "blue"]))
        scene.add_box("sponge", sponge_xy, self.sponge_half, COLORS[sponge_color], yaw=float(rng.uniform(-0.8, 0.8)),
                      mass=0.04, color=sponge_color, kind="sponge", friction=(0.9, 0.01, 0.001))
        add_clutter(scene, rng, placer, int(rng.integers(1, 3)))
        self.objects = scene.objects
        self.clean: dict[str, set[str]] = {s: set() for s in self.stains}
        self.touch = TouchLog(("sponge",))

    def bind(self, world: World) -> None:
        super().bind(world)
        self._cell_ids = {s: np.array([world.model.geom(n).id for n in ns]) for s, ns in self.cells.items()}
        self._sponge_geom = world.model.geom("sponge_geom").id
        self._table = world.table_geom

    def _sponge_on_table(self, world: World) -> bool:
        n = world.data.ncon
        if n == 0:
            return False
        g = world.data.contact.geom[:n]
        return bool(np.any(((g[:, 0] == self._sponge_geom) & (g[:, 1] == self._table))
                           | ((g[:, 1] == self._sponge_geom) & (g[:, 0] == self._table))))

    def update(self, world: World) -> None:
        super().update(world)
        if tilt(world, "sponge") > math.radians(30) or not self._sponge_on_table(world):
            return
        R, p = world.xmat("sponge"), world.pos("sponge")
        hx, hy = self.sponge_half[0], self.sponge_half[1]
        for stain, ids in self._cell_ids.items():
            local = (world.data.geom_xpos[ids] - p) @ R  # cell centres in the sponge frame
            swept = (np.abs(local[:, 0]) < hx) & (np.abs(local[:, 1]) < hy)
            for k in np.nonzero(swept)[0]:
                name = self.cells[stain][int(k)]
                if name not in self.clean[stain]:
                    self.clean[stain].add(name)
                    world.model.geom_rgba[ids[k], 3] = 0.0  # the cell disappears from the images

    def fraction(self, stain: str | None = None) -> float:
        s = stain or self.stain
        return len(self.clean[s]) / len(self.cells[s])

    def success(self, world: World) -> bool:
        return self.fraction() >= self.CLEAN and self.touch.only("sponge", self.hand)

    def progress(self, world: World) -> float:
        if self.success(world):
            return 1.0
        return 0.15 * self.reach_score(world, "sponge", self.hand) + 0.85 * self.fraction() / self.CLEAN * 0.99

    def instructions(self) -> Instructions:
        st, h = f"{self.stain_colors[0]} stain", hand_phrase(self.hand)
        return Instructions(
            gist=(f"Wipe the {st} with the sponge using {h}.", f"Clean the {st} off the table with {h}."),
            descriptive=(
                f"Pick up the sponge with {h} and rub away the {st} on {location_phrase(self.stain_xy)}.",
                f"Use {h} to press the sponge on the table and wipe the {st} until it is gone; ignore the other stain.",
            ),
            sequential=(
                f"Grasp the sponge with {h}, put it flat on the {st}, press down and wipe back and forth across it, "
                "then lift it.",
                f"Reach for the sponge with {h}, move it onto the {st}, scrub in overlapping strokes, and set it aside.",
            ),
        )

    def arrange_success(self, world: World) -> None:
        for name, gid in zip(self.cells[self.stain], self._cell_ids[self.stain], strict=True):
            self.clean[self.stain].add(name)
            world.model.geom_rgba[gid, 3] = 0.0
        world.forward()

    def roles(self) -> dict[str, Any]:
        return {"tool": "sponge", "target": self.stain, "distractor": self.stains[1]}

    def goal(self, world: World) -> dict[str, Any]:
        ids = self._cell_ids[self.stain]
        dirty = [world.data.geom_xpos[g].tolist() for n, g in zip(self.cells[self.stain], ids, strict=True)
                 if n not in self.clean[self.stain]]
        return {"stain_center": world.pos(self.stain).tolist(), "stain_quat": world.quat(self.stain).tolist(),
                "stain_half": list(self.objects[self.stain].size), "dirty_cells": dirty,
                "clean_fraction": self.fraction(), "needed": self.CLEAN}


class InsertPeg(Task):
    name = "insert_peg"
    category = Category.CONTACT_RICH
    time_limit = 30.0
    summary = "Insert a square peg into the hole of the holder of a named colour (4 mm clearance)."
    success_rule = "peg upright (<12 deg) inside the named hole, its bottom below 2 cm of the 5 cm depth, released"

    HOLE = 0.017  #: hole half width
    DEPTH = 0.05

    def build(self, scene: SceneBuilder) -> None:
        rng = self.rng
        self.hand = pick_hand(rng)
        self.colors = pick_colors(rng, 2, exclude=("black",))
        placer = Placer(rng, gap=0.035)
        self.holders = []
        wall = 0.014
        out = self.HOLE + wall
        for k, c in enumerate(self.colors):
            x, y = placer.place(out * 1.45, y_range=HAND_Y[self.hand] if k == 0 else (-0.3, 0.3))
            body = sub(scene.worldbody, "body", name=f"{c}_holder", pos=(x, y, scene.table_z(0)),
                       quat=yaw_quat(float(rng.uniform(-0.6, 0.6))), childclass="object")
            hz = self.DEPTH / 2
            for i, (px, py, hx, hy) in enumerate(((out - wall / 2, 0, wall / 2, out), (-(out - wall / 2), 0, wall / 2, out),
                                                  (0, out - wall / 2, self.HOLE, wall / 2), (0, -(out - wall / 2), self.HOLE, wall / 2))):
                sub(body, "geom", name=f"{c}_holder_wall{i}", type="box", size=(hx, hy, hz), pos=(px, py, hz),
                    rgba=COLORS[c])
            scene.objects[f"{c}_holder"] = ObjectInfo(f"{c}_holder", "holder", (out, out, hz), c, movable=False,
                                                      extra={"hole_half": self.HOLE, "depth": self.DEPTH})
            self.holders.append(f"{c}_holder")
        self.holder = self.holders[0]
        self.peg_half = (0.013, 0.013, 0.045)
        peg_color = str(rng.choice(["white", "black"]))
        self.peg_xy = placer.place(0.03, y_range=HAND_Y[self.hand])
        scene.add_box("peg", self.peg_xy, self.peg_half, COLORS[peg_color], yaw=float(rng.uniform(-0.8, 0.8)),
                      mass=0.05, color=peg_color, kind="peg")
        add_clutter(scene, rng, placer, int(rng.integers(1, 3)))
        self.objects = scene.objects
        self.touch = TouchLog(("peg",))

    def _inserted(self, world: World) -> bool:
        p = world_point_in(world, self.holder, world.pos("peg"))
        bottom = p[2] - self.peg_half[2] * math.cos(tilt(world, "peg"))
        return bool(math.hypot(p[0], p[1]) < self.HOLE and bottom < self.DEPTH - 0.03 and tilt(world, "peg") < math.radians(12))

    def success(self, world: World) -> bool:
        return self._inserted(world) and not world.hands_touching("peg") and self.touch.only("peg", self.hand)

    def progress(self, world: World) -> float:
        if self.success(world):
            return 1.0
        d = float(np.linalg.norm(world.pos("peg")[:2] - world.pos(self.holder)[:2]))
        start = float(np.linalg.norm(self.initial["peg"][:2] - world.pos(self.holder)[:2]))
        return 0.2 * self.reach_score(world, "peg", self.hand) + 0.6 * self.clip01(1 - d / max(start, 1e-3))

    def instructions(self) -> Instructions:
        hd, h = f"{self.colors[0]} holder", hand_phrase(self.hand)
        return Instructions(
            gist=(f"Insert the peg into the {hd} with {h}.", f"Put the peg in the hole of the {hd} using {h}."),
            descriptive=(
                f"Pick up the standing peg on {location_phrase(self.peg_xy)} with {h} and push it down into the "
                f"square hole of the {hd}.",
                f"Use {h} to fit the peg into the {hd}, not the other one.",
            ),
            sequential=(
                f"Grasp the peg with {h}, lift it above the {hd}, align it with the square hole, lower it in, "
                "and release it.",
                f"Reach for the peg with {h}, carry it over the hole of the {hd}, insert it straight down, and let go.",
            ),
        )

    def arrange_success(self, world: World) -> None:
        c = world.pos(self.holder)
        world.set_free_pose("peg", [c[0], c[1], c[2] + self.peg_half[2] + 0.0005], world.quat(self.holder))
        world.forward()

    def roles(self) -> dict[str, Any]:
        return {"target": "peg", "receptacle": self.holder, "distractor": self.holders[1]}

    def goal(self, world: World) -> dict[str, Any]:
        c = world.pos(self.holder)
        return {"hole_center": [float(c[0]), float(c[1]), float(c[2] + self.DEPTH)], "hole_quat": world.quat(self.holder).tolist(),
                "hole_half": self.HOLE, "depth": self.DEPTH}


TASKS = (WipeStain, InsertPeg)
