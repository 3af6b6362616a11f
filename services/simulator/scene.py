"""The tabletop scene: physics options, table, lights, the robot, and builders for task objects.

A task adds its objects through :class:`SceneBuilder` helpers (free rigid bodies, containers made
of primitive walls, articulated furniture) and the builder compiles one ``MjModel`` per episode.
Compiling per reset (about 10 ms) lets a seed change object sizes and instances, not only poses.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from services.simulator import robot_mjcf as rm
from services.simulator.mjcf import sub, to_string, yaw_quat

PHYSICS_DT = 0.002  #: 500 Hz (paper/DESIGN.md)
OBJECT_FRICTION = (1.0, 0.01, 0.0005)


def _contact(kind: str) -> dict[str, int]:
    ct, ca = rm.CONTACT[kind]
    return {"contype": ct, "conaffinity": ca}


@dataclass
class ObjectInfo:
    """What a scripted expert needs to know about an object besides its pose (privileged info)."""

    name: str
    kind: str  # "box", "cylinder", "sphere", "container", "plate", "fixture", ...
    size: tuple[float, ...]  # half extents (box), (radius, half height) (cylinder), (radius,) (sphere)
    color: str = ""
    movable: bool = True
    extra: dict[str, float | str | list[float]] = field(default_factory=dict)


def half_height(size: Sequence[float]) -> float:
    """An object's half height from its :attr:`ObjectInfo.size` (box, cylinder or sphere layout)."""
    return float(size[2] if len(size) == 3 else (size[1] if len(size) == 2 else size[0]))


class SceneBuilder:
    """Builds the MJCF of one episode: base scene + robot + the task's objects."""

    def __init__(self, *, table_rgba: Sequence[float] = (0.55, 0.45, 0.35, 1.0),
                 table_rgba2: Sequence[float] | None = None, light_dir: Sequence[float] = (0.3, 0.2, -1.0)) -> None:
        self.root = ET.Element("mujoco", model="egosteer_tabletop")
        sub(self.root, "compiler", angle="radian", autolimits="true")
        # implicitfast: stable with stiff position servos; elliptic cones + impratio reduce grasp slip
        # (impratio 10 made a standing can walk across the table in 1 of 60 scenes; 5 grasps as well).
        # Sleeping: resting, untouched objects drop out of collision and the solver until something
        # touches them (about 2x faster on a cluttered table; idle objects are the common case).
        option = sub(self.root, "option", timestep=PHYSICS_DT, integrator="implicitfast", cone="elliptic", impratio=5,
                     iterations=30, ls_iterations=10)
        sub(option, "flag", sleep="enable")
        sub(self.root, "size", memory="40M")
        visual = sub(self.root, "visual")
        sub(visual, "global", offwidth=rm.DEFAULT_IMAGE_SIZE[0], offheight=rm.DEFAULT_IMAGE_SIZE[1])
        # Coarser tessellation of round primitives: llvmpipe is vertex-bound here (2x faster at 320x240).
        sub(visual, "quality", shadowsize=0, offsamples=0, numslices=16, numstacks=8)
        sub(visual, "headlight", ambient="0.35 0.35 0.35", diffuse="0.45 0.45 0.45", specular="0.05 0.05 0.05")
        sub(visual, "map", znear=0.01, zfar=50)
        self.asset = sub(self.root, "asset")
        self.default = sub(self.root, "default")
        rm.add_defaults(self.default)
        obj = sub(self.default, "default", class_="object")
        # condim 3 against the table and each other; hand pads are condim 4, and MuJoCo uses the
        # larger of the pair, so grasps keep torsional friction.
        sub(obj, "geom", condim=3, friction=OBJECT_FRICTION, **_contact("object"))
        static = sub(self.default, "default", class_="static")
        sub(static, "geom", condim=3, friction="0.9 0.01 0.001", **_contact("static"))
        marker = sub(self.default, "default", class_="marker")
        sub(marker, "geom", **_contact("visual"))
        self.worldbody = sub(self.root, "worldbody")
        self.contact = sub(self.root, "contact")
        self.actuator = sub(self.root, "actuator")
        self.equality = sub(self.root, "equality")
        self.objects: dict[str, ObjectInfo] = {}
        self._table(table_rgba, table_rgba2)
        sub(self.worldbody, "light", name="key", directional="true", dir=light_dir, pos="0.4 0 3",
            diffuse="0.55 0.55 0.55", specular="0.1 0.1 0.1", castshadow="false")
        rm.add_robot(self.worldbody, self.actuator, self.equality)

    # ------------------------------------------------------------------ base scene
    def _table(self, rgba: Sequence[float], rgba2: Sequence[float] | None) -> None:
        rgba2 = rgba if rgba2 is None else rgba2
        sub(self.asset, "texture", name="cloth_tex", type="2d", builtin="checker", rgb1=list(rgba)[:3],
            rgb2=list(rgba2)[:3], width=128, height=128)
        sub(self.asset, "material", name="cloth_mat", texture="cloth_tex", texrepeat="8 14")
        # plain floor: a textured plane filling half the head view costs ~1 ms a frame on llvmpipe
        sub(self.worldbody, "geom", name="floor", type="plane", size="3 3 0.1", rgba="0.3 0.31 0.33 1", class_="static")
        cx, cy = rm.TABLE_CENTER_XY
        hx, hy = rm.TABLE_HALF_SIZE
        table = sub(self.worldbody, "body", name="table", pos=(cx, cy, rm.TABLE_HEIGHT))
        sub(table, "geom", name="table_top", type="box", size=(hx, hy, rm.TABLE_THICKNESS / 2),
            pos=(0, 0, -rm.TABLE_THICKNESS / 2), material="cloth_mat", class_="static")
        for sx in (-1, 1):
            for sy in (-1, 1):
                sub(table, "geom", type="box", size=(0.025, 0.025, (rm.TABLE_HEIGHT - rm.TABLE_THICKNESS) / 2),
                    pos=(sx * (hx - 0.04), sy * (hy - 0.04), -(rm.TABLE_HEIGHT + rm.TABLE_THICKNESS) / 2),
                    rgba="0.3 0.25 0.2 1", class_="marker")

    # ------------------------------------------------------------------ helpers
    def _register(self, info: ObjectInfo) -> None:
        if info.name in self.objects:
            raise ValueError(f"duplicate object name {info.name!r}")
        self.objects[info.name] = info

    def _body(self, name: str, pos: Sequence[float], yaw: float, free: bool, quat: Sequence[float] | None = None,
              parent: ET.Element | None = None) -> ET.Element:
        q = yaw_quat(yaw) if quat is None else np.asarray(quat, float)
        body = sub(self.worldbody if parent is None else parent, "body", name=name, pos=pos, quat=q,
                   childclass="object")
        if free:
            sub(body, "freejoint", name=f"{name}_free")
        return body

    @staticmethod
    def table_z(height: float = 0.0) -> float:
        return rm.TABLE_HEIGHT + height

    # ------------------------------------------------------------------ rigid objects
    def add_box(self, name: str, xy: Sequence[float], half: Sequence[float], rgba: Sequence[float], *,
                yaw: float = 0.0, mass: float = 0.08, color: str = "", kind: str = "box", z: float | None = None,
                quat: Sequence[float] | None = None, friction: Sequence[float] | None = None) -> ET.Element:
        z = self.table_z(half[2]) if z is None else z
        body = self._body(name, (xy[0], xy[1], z), yaw, True, quat)
        sub(body, "geom", name=f"{name}_geom", type="box", size=half, rgba=rgba, mass=mass, friction=friction)
        self._register(ObjectInfo(name, kind, tuple(float(h) for h in half), color))
        return body

    def add_cylinder(self, name: str, xy: Sequence[float], radius: float, half_height: float, rgba: Sequence[float],
                     *, mass: float = 0.08, color: str = "", kind: str = "cylinder", yaw: float = 0.0,
                     z: float | None = None, quat: Sequence[float] | None = None) -> ET.Element:
        z = self.table_z(half_height) if z is None else z
        body = self._body(name, (xy[0], xy[1], z), yaw, True, quat)
        sub(body, "geom", name=f"{name}_geom", type="cylinder", size=(radius, half_height), rgba=rgba, mass=mass)
        self._register(ObjectInfo(name, kind, (radius, half_height), color))
        return body

    def add_sphere(self, name: str, xy: Sequence[float], radius: float, rgba: Sequence[float], *, mass: float = 0.05,
                   color: str = "", z: float | None = None) -> ET.Element:
        z = self.table_z(radius) if z is None else z
        body = self._body(name, (xy[0], xy[1], z), 0.0, True)
        # rolling friction keeps balls from rolling forever on the cloth
        sub(body, "geom", name=f"{name}_geom", type="sphere", size=(radius,), rgba=rgba, mass=mass,
            friction=(1.0, 0.01, 0.002), condim=6)
        self._register(ObjectInfo(name, "sphere", (radius,), color))
        return body

    def add_bottle(self, name: str, xy: Sequence[float], radius: float, half_height: float, rgba: Sequence[float], *,
                   lying: bool, yaw: float = 0.0, color: str = "", mass: float = 0.12) -> ET.Element:
        """A bottle: body cylinder plus a neck; its local +z is the bottle's axis (cap end)."""
        if lying:  # axis horizontal, along the yaw direction
            q = _quat_mul(yaw_quat(yaw), np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0]))
            z = self.table_z(radius)
        else:
            q = yaw_quat(yaw)
            z = self.table_z(half_height)
        body = self._body(name, (xy[0], xy[1], z), 0.0, True, q)
        sub(body, "geom", name=f"{name}_geom", type="cylinder", size=(radius, half_height), rgba=rgba, mass=mass)
        neck_r = radius * 0.45
        sub(body, "geom", name=f"{name}_neck", type="cylinder", size=(neck_r, 0.025),
            pos=(0, 0, half_height + 0.025), rgba=rgba, mass=mass * 0.1)
        sub(body, "geom", name=f"{name}_cap", type="cylinder", size=(neck_r * 1.1, 0.008),
            pos=(0, 0, half_height + 0.05), rgba="0.95 0.95 0.95 1", mass=mass * 0.05)
        self._register(ObjectInfo(name, "bottle", (radius, half_height), color))
        return body

    # ------------------------------------------------------------------ receptacles
    def add_plate(self, name: str, xy: Sequence[float], radius: float, rgba: Sequence[float], *, color: str = "",
                  mass: float = 0.25) -> ET.Element:
        """A flat plate with a low rim: objects resting on it are 'on the plate'."""
        half = 0.006
        body = self._body(name, (xy[0], xy[1], self.table_z(half)), 0.0, True)
        sub(body, "geom", name=f"{name}_geom", type="cylinder", size=(radius, half), rgba=rgba, mass=mass)
        self._register(ObjectInfo(name, "plate", (radius, half), color, extra={"top": 2 * half}))
        return body

    def add_ring_container(self, name: str, xy: Sequence[float], inner_radius: float, height: float,
                           rgba: Sequence[float], *, wall: float = 0.008, flare: float = 0.0, segments: int = 14,
                           color: str = "", kind: str = "bowl", mass: float = 0.3, free: bool = True,
                           base_quat: Sequence[float] | None = None, z: float | None = None) -> ET.Element:
        """A round container (bowl, bucket, cup) as a floor disc plus a ring of wall boxes.

        ``flare`` tilts the walls outward (rad) for a bowl; the local +z is the container's axis.
        """
        floor = 0.005
        zc = self.table_z(0.0) if z is None else z
        body = self._body(name, (xy[0], xy[1], zc), 0.0, free, base_quat)
        sub(body, "geom", name=f"{name}_floor", type="cylinder", size=(inner_radius + wall, floor / 2),
            pos=(0, 0, floor / 2), rgba=rgba, mass=mass * 0.3)
        seg_half = (inner_radius + wall) * math.tan(math.pi / segments) * 1.08
        for k in range(segments):
            a = 2 * math.pi * k / segments
            r = inner_radius + wall / 2 + math.sin(flare) * height / 2
            q = _quat_mul(yaw_quat(a), np.array([math.cos(flare / 2), 0.0, math.sin(flare / 2), 0.0]))
            sub(body, "geom", name=f"{name}_wall{k}", type="box",
                size=(wall / 2, seg_half + math.sin(flare) * height / 2 * math.tan(math.pi / segments), height / 2),
                pos=(r * math.cos(a), r * math.sin(a), floor + height / 2 * math.cos(flare)), quat=q, rgba=rgba,
                mass=mass * 0.7 / segments)
        top_radius = inner_radius + math.sin(flare) * height
        self._register(ObjectInfo(name, kind, (inner_radius, height / 2), color, movable=free,
                                  extra={"inner_radius": inner_radius, "rim_radius": top_radius,
                                         "height": height + floor, "floor": floor}))
        return body

    def add_box_container(self, name: str, xy: Sequence[float], inner_half: Sequence[float], height: float,
                          rgba: Sequence[float], *, wall: float = 0.008, yaw: float = 0.0, color: str = "",
                          kind: str = "tray", mass: float = 0.4, free: bool = True) -> ET.Element:
        """An open rectangular box (tray, bin) with a floor and four walls."""
        floor = 0.006
        hx, hy = inner_half
        body = self._body(name, (xy[0], xy[1], self.table_z(0.0)), yaw, free)
        sub(body, "geom", name=f"{name}_floor", type="box", size=(hx + wall, hy + wall, floor / 2),
            pos=(0, 0, floor / 2), rgba=rgba, mass=mass * 0.4)
        zc = floor + height / 2
        for i, (px, py, sx, sy) in enumerate(((hx + wall / 2, 0, wall / 2, hy + wall), (-hx - wall / 2, 0, wall / 2, hy + wall),
                                              (0, hy + wall / 2, hx, wall / 2), (0, -hy - wall / 2, hx, wall / 2))):
            sub(body, "geom", name=f"{name}_wall{i}", type="box", size=(sx, sy, height / 2), pos=(px, py, zc),
                rgba=rgba, mass=mass * 0.15)
        self._register(ObjectInfo(name, kind, (hx, hy, height / 2), color, movable=free,
                                  extra={"height": height + floor, "floor": floor, "wall": wall}))
        return body

    # ------------------------------------------------------------------ flat markers (no collision)
    def add_marker(self, name: str, xy: Sequence[float], half: Sequence[float], rgba: Sequence[float], *,
                   yaw: float = 0.0, color: str = "", kind: str = "target_zone") -> ET.Element:
        """A thin coloured patch on the cloth (target zone, stain); visual only."""
        body = sub(self.worldbody, "body", name=name, pos=(xy[0], xy[1], self.table_z(0.0006)), quat=yaw_quat(yaw))
        sub(body, "geom", name=f"{name}_geom", type="box", size=(half[0], half[1], 0.0006), rgba=rgba, class_="marker")
        self._register(ObjectInfo(name, kind, (half[0], half[1]), color, movable=False))
        return body

    def exclude(self, body1: str, body2: str) -> None:
        """No contacts between two bodies (a fixture and its moving part: MuJoCo's parent filter
        does not apply when the parent is welded to the world)."""
        sub(self.contact, "exclude", body1=body1, body2=body2)

    # ------------------------------------------------------------------ compile
    def xml(self) -> str:
        return to_string(self.root)

    def compile(self) -> mujoco.MjModel:
        model = mujoco.MjModel.from_xml_string(self.xml())
        # Sensor cameras: no shadows, no multisampling (DESIGN.md section 7: 10x faster on llvmpipe).
        model.light_castshadow[:] = 0
        model.vis.quality.offsamples = 0
        return model


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    from shared.geometry import quat_multiply

    return quat_multiply(a, b)


__all__ = ["ObjectInfo", "PHYSICS_DT", "SceneBuilder"]
