"""The controller's own kinematic models of the robot, built from the simulator's MJCF generator.

The controller never steps physics; it needs two kinematic views of the same robot:

- :func:`build_arm_model`: torso, both arms, rigid hands and the table. Hand joints are removed so
  the IK's configuration is exactly the 14 arm joints (mink works on the whole ``nv``; freezing 22
  hand DoFs with equality constraints would triple the QP for nothing). The geoms used for collision
  avoidance get contact bits that pass mink's contype/conaffinity filter: in the physics model the
  arms do not collide with each other on purpose (the IK keeps them apart), so the filter would
  otherwise drop every arm-arm pair.
  The palm box and flange cylinder are stood in for by capsules: mink linearises each pair at one
  pair of witness points, and for a flat box face parallel to the table those points jump between
  corners from tick to tick, so the other corner sinks in (measured: 2.5 cm into the table). Two
  capsules along the palm's edges have stable witnesses and cover it.
- :func:`build_hand_model`: the full robot (hand joints included) for fingertip forward kinematics.

Both come from the same generator as the simulator, so link lengths, sites and limits agree by
construction; on a real robot these would load the robot's URDF/MJCF instead.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import mujoco
import numpy as np

from shared import robot

SIDES = ("left", "right")
#: Arm links checked against the other arm and the table (the shoulder links cannot reach either).
AVOID_LINKS = (3, 4, 5, 6, 7)
#: Contact bit given to collision-avoidance geoms in the controller's model only.
AVOID_BIT = 32


def _scene_xml() -> str:
    from services.simulator.scene import SceneBuilder

    return SceneBuilder().xml()


def build_hand_model() -> mujoco.MjModel:
    """The full robot and table (no task objects): hand joints, couplings and fingertip sites."""
    return mujoco.MjModel.from_xml_string(_scene_xml())


def build_arm_model() -> mujoco.MjModel:
    """Arms-only kinematic model: the 14 arm joints in shared.robot order, rigid open hands."""
    root = ET.fromstring(_scene_xml())
    for parent in root.iter():
        for child in list(parent):
            if child.tag == "joint" and "_hand_" in child.get("name", ""):
                parent.remove(child)
    for tag in ("actuator", "equality", "contact"):
        for el in root.findall(tag):
            root.remove(el)
    from services.simulator import robot_mjcf as rm

    for side in SIDES:
        hand = next(b for b in root.iter("body") if b.get("name") == f"{side}_hand")
        ts = rm.thumb_sign(side)
        y0 = -ts * 0.01
        r = rm.PALM_HALF_THICKNESS + 0.003
        for k, dy in enumerate((rm.PALM_HALF_WIDTH - r, -(rm.PALM_HALF_WIDTH - r))):
            ET.SubElement(hand, "geom", name=f"{side}_ik_palm{k}", type="capsule", size=f"{r}",
                          fromto=f"0 {y0 + dy} 0.03 0 {y0 + dy} {rm.PALM_LENGTH - 0.005}", contype="0",
                          conaffinity="0", rgba="0 0 0 0", group="5")
        ET.SubElement(hand, "geom", name=f"{side}_ik_flange", type="capsule", size="0.033", fromto="0 0 0 0 0 0.02",
                      contype="0", conaffinity="0", rgba="0 0 0 0", group="5")
    model = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
    names = [model.joint(j).name for j in range(model.njnt)]
    want = list(robot.ARM_JOINT_NAMES["left"] + robot.ARM_JOINT_NAMES["right"])
    if names != want:
        raise RuntimeError(f"arm model joints {names} are not {want}")
    for g in avoid_geoms(model)["left"] + avoid_geoms(model)["right"] + [model.geom("table_top").id]:
        model.geom_contype[g] = AVOID_BIT
        model.geom_conaffinity[g] = AVOID_BIT
    return model


def _body_geoms(model: mujoco.MjModel, body: str) -> list[int]:
    bid = model.body(body).id
    return [g for g in range(model.ngeom) if model.geom_bodyid[g] == bid]


def avoid_geoms(model: mujoco.MjModel) -> dict[str, list[int]]:
    """Per side: forearm/wrist link capsules plus the flange and palm stand-in capsules of
    :func:`build_arm_model` (fingers are left out: they must touch objects on the table, and the
    physics handles finger contact)."""
    out: dict[str, list[int]] = {}
    for side in SIDES:
        ids: list[int] = []
        for i in AVOID_LINKS:
            ids += _body_geoms(model, f"{side}_arm_link{i}")
        ids += [model.geom(f"{side}_ik_flange").id, model.geom(f"{side}_ik_palm0").id, model.geom(f"{side}_ik_palm1").id]
        out[side] = ids
    return out


@dataclass(frozen=True)
class ArmIndex:
    """qpos/dof addresses of each arm's joints in a model that has them."""

    qpos: dict[str, np.ndarray]
    dof: dict[str, np.ndarray]

    @classmethod
    def of(cls, model: mujoco.MjModel) -> "ArmIndex":
        return cls(
            {s: np.array([model.joint(n).qposadr[0] for n in robot.ARM_JOINT_NAMES[s]]) for s in SIDES},
            {s: np.array([model.joint(n).dofadr[0] for n in robot.ARM_JOINT_NAMES[s]]) for s in SIDES},
        )


def arm_limits(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of the 14 arm joints, shared.robot order."""
    names = robot.ARM_JOINT_NAMES["left"] + robot.ARM_JOINT_NAMES["right"]
    r = np.array([model.jnt_range[model.joint(n).id] for n in names])
    return r[:, 0].copy(), r[:, 1].copy()


class RobotFK:
    """The 48-D hand state (shared.layout) from the 26 joints, for services that only see joints.

    Uses the full robot model (arms and hands, distal couplings applied) and the same wrist and
    fingertip sites as the simulator's ground truth, so FK of measured joints equals the simulator's
    ``hand_state`` up to the couplings' compliance.
    """

    def __init__(self, model: mujoco.MjModel | None = None) -> None:
        from services.simulator import robot_mjcf as rm

        self.model = model if model is not None else build_hand_model()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._q = np.array([m.joint(n).qposadr[0] for n in robot.JOINT_NAMES])
        self._distal = []
        for s in SIDES:
            for f, (src, c) in rm.DISTAL_COUPLING.items():
                self._distal.append((m.joint(f"{s}_hand_{f}_distal").qposadr[0], m.joint(f"{s}_hand_{src}").qposadr[0], c))
        self._wrist = {s: m.site(robot.WRIST_SITE[s]).id for s in SIDES}
        self._tips = {s: np.array([m.site(n).id for n in robot.FINGERTIP_SITES[s]]) for s in SIDES}

    def state(self, q26: np.ndarray) -> np.ndarray:
        """48-D world-frame (robot base) state of joint vector ``q26``."""
        from shared.layout import state_vector

        d = self.data
        d.qpos[self._q] = np.asarray(q26, dtype=np.float64)
        for dst, src, c in self._distal:
            d.qpos[dst] = c * d.qpos[src]
        mujoco.mj_kinematics(self.model, d)
        parts = []
        for s in SIDES:
            w = self._wrist[s]
            R = d.site_xmat[w].reshape(3, 3).copy()
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, d.site_xpos[w]
            parts += [T, (d.site_xpos[self._tips[s]] - d.site_xpos[w]) @ R]
        return state_vector(*parts)
