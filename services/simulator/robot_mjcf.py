"""The simulated robot as MJCF generated in Python: a torso, two RM75-like 7-DoF arms, two
RY-H2-like 6-DoF hands, and the head and chest cameras (paper appendix B).

Every dimension the rest of the stack may depend on is a named constant in this module (link
lengths, joint limits, the wrist's forward shift, camera poses and intrinsics), so there is one
place to read and change them. Names of joints, sites and cameras come from ``shared.robot``.

Frames
------
World: x forward (toward the table), y left, z up; the origin is on the floor under the torso.
Hand body: the wrist frame of DESIGN.md section 3 (+z toward the middle knuckle, +x out of the back
of the hand, +y = z cross x), with its origin at the hand's mounting flange. The ``{side}_wrist``
site sits ``WRIST_FORWARD_SHIFT`` further along +z so that wrist-to-fingertip length matches a
human hand (paper B.1.2); fingertips in that site's frame are directly comparable with human data.

Collision model
---------------
Primitives only (capsules, boxes, cylinders, spheres) for speed. Contact bits keep the pair count
small: the robot collides with the table and with objects but not with itself (the IK controller
keeps the arms apart); objects collide with everything.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

from services.simulator.mjcf import mat_to_quat, sub
from shared import robot

SIDES = ("left", "right")

# ----------------------------------------------------------------------------- contact bits
#: contype/conaffinity bits. A pair collides if (contype_a & conaffinity_b) or (contype_b & conaffinity_a).
BIT_STATIC, BIT_OBJECT, BIT_HAND, BIT_ARM, BIT_BODY = 1, 2, 4, 8, 16
CONTACT = {
    "static": (BIT_STATIC, 0),
    "object": (BIT_OBJECT, BIT_STATIC | BIT_OBJECT | BIT_HAND | BIT_ARM),
    "hand": (BIT_HAND, BIT_STATIC | BIT_OBJECT),
    "arm": (BIT_ARM, BIT_STATIC | BIT_OBJECT),
    "body": (BIT_BODY, BIT_OBJECT),
    "visual": (0, 0),
}

# ----------------------------------------------------------------------------- workspace
TABLE_HEIGHT = 0.75  #: table top above the floor (m)
TABLE_CENTER_XY = (0.56, 0.0)
TABLE_HALF_SIZE = (0.32, 0.62)  #: half extents in x (depth) and y (width)
TABLE_THICKNESS = 0.04

# ----------------------------------------------------------------------------- arms (RM75-like)
#: RM75 link offsets along the arm's axis (m): base to shoulder, upper arm, forearm, wrist to flange.
ARM_D1, ARM_D3, ARM_D5, ARM_D7 = 0.2405, 0.256, 0.210, 0.144
#: RM75 joint limits (rad): +-178, +-130, +-178, +-135, +-178, +-128, +-360 degrees.
ARM_LIMITS = tuple(math.radians(d) for d in (178.0, 130.0, 178.0, 135.0, 178.0, 128.0, 360.0))
#: Joint axes in the link frames of a straight-up RM75 (roll, pitch, roll, pitch, roll, pitch, roll).
ARM_AXES = ("0 0 1", "0 1 0", "0 0 1", "0 1 0", "0 0 1", "0 1 0", "0 0 1")
#: Mounting: arm bases on the chest sides, axis pointing outward and tilted down (a humanoid's shoulders).
ARM_MOUNT_TILT = math.radians(30.0)
ARM_MOUNT_X, ARM_MOUNT_Y, ARM_MOUNT_Z = 0.0, 0.03, 1.19
ARM_KP = (900.0, 900.0, 500.0, 500.0, 200.0, 200.0, 150.0)  #: position gains (N m / rad)
ARM_FORCE = (80.0, 80.0, 40.0, 40.0, 15.0, 15.0, 10.0)  #: torque limits (N m)
ARM_ARMATURE = (0.12, 0.12, 0.08, 0.08, 0.03, 0.03, 0.02)  #: reflected rotor inertia (kg m^2)
ARM_MASS = (1.3, 1.0, 1.4, 0.8, 1.0, 0.6, 0.4)  #: link masses (kg), about 6.5 kg per arm

#: Sign of each arm joint under the left/right mirror (y -> -y): rolls flip, pitches do not.
ARM_MIRROR = (-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0)
#: Home configuration: both wrists at (0.49, +-0.18, 1.03), 28 cm above the table and clear of the
#: tallest fixtures (laptop lid, cabinet), palms down, fingers forward and 30 deg down, elbows out
#: to the sides at shoulder height (mostly out of the head camera's view), every joint at least
#: 38 % of its range from a limit. Found once with :func:`services.simulator.kinematics.solve_arm_ik`
#: from random starts (the widest elbow among those solutions); the right arm is the mirror.
_HOME_LEFT = (-0.111, 1.147, 0.128, 1.46, -0.555, -1.302, -0.931)
HOME_ARM_Q = {
    "left": _HOME_LEFT,
    "right": tuple(q * s for q, s in zip(_HOME_LEFT, ARM_MIRROR, strict=True)),
}

# ----------------------------------------------------------------------------- hands (RY-H2-like)
PALM_LENGTH = 0.115  #: flange to knuckles along +z (m)
PALM_HALF_THICKNESS = 0.016
PALM_HALF_WIDTH = 0.043
FINGER_RADIUS = 0.0095
#: Per finger: lateral offset toward the thumb side (m), proximal and distal phalanx lengths (m).
FINGER_GEOMETRY = {
    "index": (0.022, 0.046, 0.040),
    "middle": (0.0, 0.049, 0.042),
    "ring": (-0.022, 0.046, 0.040),
    "little": (-0.043, 0.038, 0.034),
}
FINGER_RANGE = (0.0, 1.45)  #: proximal flexion (rad); the distal joint follows with FINGER_COUPLING
FINGER_COUPLING = 1.0
#: Thumb, described in its opposed posture (thumb_rot at its upper limit): the rotation axis is
#: parallel to the palm's +z through THUMB_AXIS_ORIGIN; a stub of THUMB_OFFSET toward the palm side
#: (-x) leads to the flexion joint. Flexion swings the thumb from THUMB_OPEN_DIR toward
#: THUMB_CLOSED_DIR (y components toward the thumb side), so that closing squeezes along +z
#: against the flexed fingers' pads: an antipodal grasp a few cm under the palm. At thumb_rot = 0
#: the thumb lies beside the palm, in its plane.
THUMB_AXIS_ORIGIN = (-0.012, 0.028, 0.030)
THUMB_OFFSET = 0.028
THUMB_OPEN_DIR = (-0.25, 0.80, 0.55)
THUMB_CLOSED_DIR = (-0.2, -0.55, 0.81)
THUMB_LENGTHS = (0.040, 0.032)
THUMB_RADIUS = 0.0105
THUMB_ROT_RANGE = (0.0, 1.55)
THUMB_FLEX_RANGE = (0.0, 1.4)
THUMB_COUPLING = 0.5
HAND_KP = {"thumb_rot": 4.0, "thumb_flex": 4.0, "index": 3.0, "middle": 3.0, "ring": 3.0, "little": 3.0}
HAND_FORCE = 1.2  #: actuator torque limit (N m): ~10 N at a fingertip, like the RY-H2
HAND_ARMATURE = 0.002
GRIP_FRICTION = (1.5, 0.02, 0.002)  #: sliding, torsional, rolling (condim 4: torsional friction resists spin)
#: each passive distal joint follows one actuated joint (the equality constraints below):
#: distal finger -> (actuated source joint, coupling ratio)
DISTAL_COUPLING = {"thumb": ("thumb_flex", THUMB_COUPLING), "index": ("index", FINGER_COUPLING),
                   "middle": ("middle", FINGER_COUPLING), "ring": ("ring", FINGER_COUPLING),
                   "little": ("little", FINGER_COUPLING)}


def hand_joint_values(side: str, q: np.ndarray) -> dict[str, float]:
    """Every hand joint's angle (the 6 actuated ones and the coupled distal ones) for the 6-D hand
    command ``q``, by joint name: what the hand settles to, for setting a pose directly."""
    vals = {f"{side}_hand_{j}": float(v) for j, v in zip(robot.HAND_JOINTS, q, strict=True)}
    for f, (src, c) in DISTAL_COUPLING.items():
        vals[f"{side}_hand_{f}_distal"] = vals[f"{side}_hand_{src}"] * c
    return vals

#: Hand joint presets (thumb_rot, thumb_flex, index, middle, ring, little), rad.
HAND_HOME = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
HAND_PREGRASP = (THUMB_ROT_RANGE[1], 0.0, 0.0, 0.0, 0.0, 0.0)  #: thumb opposed, everything open
HAND_CLOSED = (THUMB_ROT_RANGE[1], 1.2, FINGER_RANGE[1], FINGER_RANGE[1], FINGER_RANGE[1], FINGER_RANGE[1])
#: A top grasp that holds boxes, cylinders and spheres 3.6-7 cm across (see the scripted-grasp
#: test): fingers forward and pitched GRASP_PITCH down, back of the hand up, the object's centre at
#: :func:`grasp_point` in the hand (flange) frame; pre-shape HAND_PREGRASP, descend, close to HAND_CLOSED.
GRASP_PITCH = math.radians(20.0)


def grasp_point(half_height: float) -> tuple[float, float, float]:
    """Object centre in the flange frame for the top grasp: 1 cm under the palm, under the knuckles."""
    return (-(PALM_HALF_THICKNESS + 0.01 + half_height), 0.0, 0.118)


#: Human hand length (wrist crease to the middle fingertip), adult average of the ANSUR II survey
#: (about 0.194 m men, 0.181 m women).
HUMAN_HAND_LENGTH = 0.187
#: The robot's flange-to-middle-fingertip length with the fingers straight.
ROBOT_HAND_LENGTH = PALM_LENGTH + FINGER_GEOMETRY["middle"][1] + FINGER_GEOMETRY["middle"][2] + FINGER_RADIUS
#: The one place the forward shift lives: the wrist site is this far along +z from the flange,
#: so that wrist-to-middle-fingertip equals HUMAN_HAND_LENGTH (paper B.1.2). The controller applies
#: the inverse when it turns a predicted wrist pose into a flange pose.
WRIST_FORWARD_SHIFT = ROBOT_HAND_LENGTH - HUMAN_HAND_LENGTH


def thumb_sign(side: str) -> float:
    """+1 if the thumb is on the wrist frame's +y side (left hand), -1 otherwise (right hand).

    With +x out of the back of the hand and +z along the fingers, y = z cross x points from the
    little finger to the thumb for a left hand and the other way for a right hand.
    """
    if side not in SIDES:
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    return 1.0 if side == "left" else -1.0


# ----------------------------------------------------------------------------- cameras (D455-like)
@dataclass(frozen=True)
class CameraSpec:
    """A fixed sensor camera: pose by look-at, pinhole intrinsics by vertical field of view."""

    name: str
    pos: tuple[float, float, float]
    target: tuple[float, float, float]
    fovy_deg: float
    #: the rigid body the camera is mounted on
    body: str


HEAD_POS = (-0.01, 0.0, 1.48)  #: the (fixed) head body; the neck does not move in the paper's experiments

#: RealSense D455 depth: 87 x 58 deg at 16:9. Its 640x480 (4:3) stream is a centre crop with the
#: same vertical field: fy = 240 / tan(29 deg) = 433 px, fx = fy (square pixels), 73 deg horizontal.
D455_VFOV_DEG = 58.0
DEFAULT_IMAGE_SIZE = (640, 480)  #: (width, height)
CAMERA_SPECS = {
    "head": CameraSpec("head", (0.08, 0.0, 1.50), (0.54, 0.0, TABLE_HEIGHT), D455_VFOV_DEG, "head"),
    "chest": CameraSpec("chest", (0.09, 0.0, 1.10), (0.46, 0.0, TABLE_HEIGHT), D455_VFOV_DEG, "torso"),
}
assert tuple(CAMERA_SPECS) == robot.CAMERAS


def look_at_xyaxes(pos: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """MuJoCo camera ``xyaxes`` (x right, y up; the camera looks down its -z) looking at ``target``."""
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    x = np.cross(f, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    return np.concatenate([x, y])


# ----------------------------------------------------------------------------- builders
def _contact(kind: str) -> dict[str, int]:
    ct, ca = CONTACT[kind]
    return {"contype": ct, "conaffinity": ca}


def add_defaults(default: ET.Element) -> None:
    """Default classes for the robot (joint dynamics, actuator gains live on the elements)."""
    arm = sub(default, "default", class_="arm")
    sub(arm, "joint", damping=2.0)
    sub(arm, "geom", type="capsule", rgba="0.85 0.86 0.88 1", condim=3, friction="0.8 0.01 0.001", **_contact("arm"))
    hand = sub(default, "default", class_="hand")
    sub(hand, "joint", damping=0.05, armature=HAND_ARMATURE)
    sub(hand, "geom", type="capsule", rgba="0.12 0.12 0.13 1", condim=4, friction=GRIP_FRICTION, **_contact("hand"))
    body = sub(default, "default", class_="torso")
    sub(body, "geom", rgba="0.3 0.32 0.35 1", **_contact("body"))


def _mount_quat(side: str) -> np.ndarray:
    """Arm base orientation: base z points outward and down by ARM_MOUNT_TILT, base x forward."""
    s = 1.0 if side == "left" else -1.0
    z = np.array([0.0, s * math.cos(ARM_MOUNT_TILT), -math.sin(ARM_MOUNT_TILT)])
    x = np.array([1.0, 0.0, 0.0])
    y = np.cross(z, x)
    return mat_to_quat(np.stack([x, y, z], axis=-1))


def add_arm(parent: ET.Element, side: str) -> ET.Element:
    """One RM75-like arm; returns the flange body (where the hand attaches)."""
    s = 1.0 if side == "left" else -1.0
    names = robot.ARM_JOINT_NAMES[side]
    base = sub(parent, "body", name=f"{side}_arm_base", pos=(ARM_MOUNT_X, s * ARM_MOUNT_Y, ARM_MOUNT_Z),
               quat=_mount_quat(side), childclass="arm")
    sub(base, "geom", type="cylinder", size=(0.062, 0.05), pos=(0, 0, 0.03), mass=1.0, rgba="0.7 0.72 0.75 1")
    # Offsets of each link along its own z (the RM75 is a chain of rolls and pitches).
    offsets = (0.0, ARM_D1, 0.0, ARM_D3, 0.0, ARM_D5, 0.0)
    geoms = (  # (from z, to z, radius) of each link's capsule in its own frame
        (0.03, ARM_D1 - 0.06, 0.05),
        (-0.05, 0.05, 0.052),
        (0.06, ARM_D3 - 0.05, 0.045),
        (-0.045, 0.045, 0.046),
        (0.05, ARM_D5 - 0.045, 0.04),
        (-0.04, 0.04, 0.04),
        (0.04, ARM_D7 - 0.01, 0.035),
    )
    body = base
    for i in range(robot.ARM_DOF):
        body = sub(body, "body", name=f"{side}_arm_link{i + 1}", pos=(0, 0, offsets[i]), gravcomp=1)
        lim = ARM_LIMITS[i]
        sub(body, "joint", name=names[i], axis=ARM_AXES[i], range=(-lim, lim), armature=ARM_ARMATURE[i])
        z0, z1, r = geoms[i]
        if ARM_AXES[i] == "0 1 0":  # pitch joints: a short capsule across the joint axis
            sub(body, "geom", fromto=(0, z0, 0, 0, z1, 0), size=r, mass=ARM_MASS[i])
        else:
            sub(body, "geom", fromto=(0, 0, z0, 0, 0, z1), size=r, mass=ARM_MASS[i])
    return sub(body, "body", name=f"{side}_hand", pos=(0, 0, ARM_D7), gravcomp=1, childclass="hand")


def add_hand(hand: ET.Element, side: str) -> None:
    """A 6-DoF hand in the wrist frame: 4 fingers and a rotating, flexing thumb, distal joints coupled."""
    ts = thumb_sign(side)
    names = dict(zip(robot.HAND_JOINTS, robot.HAND_JOINT_NAMES[side], strict=True))
    sub(hand, "geom", name=f"{side}_flange", type="cylinder", size=(0.033, 0.012), pos=(0, 0, 0.012), mass=0.12,
        rgba="0.55 0.56 0.6 1")
    sub(hand, "geom", name=f"{side}_palm", type="box", pos=(0, -ts * 0.01, 0.024 + (PALM_LENGTH - 0.024) / 2),
        size=(PALM_HALF_THICKNESS, PALM_HALF_WIDTH, (PALM_LENGTH - 0.024) / 2), mass=0.3, rgba="0.45 0.46 0.5 1")
    sub(hand, "site", name=f"{side}_flange", pos=(0, 0, 0), size=0.006, rgba="0 0 1 0", group=4)
    sub(hand, "site", name=robot.WRIST_SITE[side], pos=(0, 0, WRIST_FORWARD_SHIFT), size=0.006, rgba="1 0 0 0",
        group=4)
    sub(hand, "site", name=f"{side}_palm_center", pos=(-PALM_HALF_THICKNESS, -ts * 0.01, 0.075), size=0.006,
        rgba="0 1 0 0", group=4)
    tips = dict(zip(("thumb", "index", "middle", "ring", "little"), robot.FINGERTIP_SITES[side], strict=True))
    for finger, (dy, l1, l2) in FINGER_GEOMETRY.items():
        prox = sub(hand, "body", name=f"{side}_{finger}_proximal", pos=(0, ts * dy, PALM_LENGTH))
        sub(prox, "joint", name=names[finger], axis="0 -1 0", range=FINGER_RANGE)
        sub(prox, "geom", fromto=(0, 0, 0, 0, 0, l1), size=FINGER_RADIUS, mass=0.02)
        dist = sub(prox, "body", name=f"{side}_{finger}_distal", pos=(0, 0, l1))
        sub(dist, "joint", name=f"{side}_hand_{finger}_distal", axis="0 -1 0",
            range=(0.0, FINGER_RANGE[1] * FINGER_COUPLING))
        sub(dist, "geom", name=f"{side}_{finger}_pad", fromto=(0, 0, 0, 0, 0, l2), size=FINGER_RADIUS * 0.95,
            mass=0.015, rgba="0.1 0.55 0.25 1")
        sub(dist, "site", name=tips[finger], pos=(0, 0, l2 + FINGER_RADIUS * 0.9), size=0.004, rgba="1 1 0 0", group=4)
    # Thumb: the body frame below is the opposed posture rotated back by the rotation range, so
    # that thumb_rot = upper limit reproduces THUMB_OPEN_DIR etc. exactly as documented above.
    m = np.array([1.0, ts, 1.0])
    u0 = np.asarray(THUMB_OPEN_DIR) * m
    u0 /= np.linalg.norm(u0)
    u1 = np.asarray(THUMB_CLOSED_DIR) * m
    u1 /= np.linalg.norm(u1)
    n = np.cross(u0, u1)
    n /= np.linalg.norm(n)
    l1, l2 = THUMB_LENGTHS
    back = THUMB_ROT_RANGE[1]
    tb = sub(hand, "body", name=f"{side}_thumb_base", pos=np.asarray(THUMB_AXIS_ORIGIN) * m,
             quat=(math.cos(back / 2), 0.0, 0.0, -ts * math.sin(back / 2)))
    sub(tb, "joint", name=names["thumb_rot"], axis=(0, 0, ts), range=THUMB_ROT_RANGE)
    sub(tb, "geom", fromto=(0, 0, 0, -THUMB_OFFSET, 0, 0), size=THUMB_RADIUS, mass=0.02)
    tp = sub(tb, "body", name=f"{side}_thumb_proximal", pos=(-THUMB_OFFSET, 0, 0))
    sub(tp, "joint", name=names["thumb_flex"], axis=n, range=THUMB_FLEX_RANGE)
    sub(tp, "geom", fromto=np.concatenate([np.zeros(3), l1 * u0]), size=THUMB_RADIUS, mass=0.025)
    td = sub(tp, "body", name=f"{side}_thumb_distal", pos=l1 * u0)
    sub(td, "joint", name=f"{side}_hand_thumb_distal", axis=n, range=(0.0, THUMB_FLEX_RANGE[1] * THUMB_COUPLING))
    sub(td, "geom", name=f"{side}_thumb_pad", fromto=np.concatenate([np.zeros(3), l2 * u0]),
        size=THUMB_RADIUS * 0.95, mass=0.015, rgba="0.1 0.55 0.25 1")
    sub(td, "site", name=tips["thumb"], pos=(l2 + THUMB_RADIUS * 0.9) * u0, size=0.004, rgba="1 1 0 0", group=4)


def add_torso(worldbody: ET.Element) -> None:
    """Fixed torso, neck and head; the chest and head cameras are mounted on them."""
    torso = sub(worldbody, "body", name="torso", pos=(0, 0, 0), childclass="torso")
    sub(torso, "geom", name="torso_column", type="box", pos=(-0.09, 0, 0.55), size=(0.09, 0.09, 0.55))
    sub(torso, "geom", name="chest", type="box", pos=(-0.04, 0, 1.05), size=(0.09, 0.11, 0.2))
    sub(torso, "geom", name="neck", type="cylinder", pos=(-0.03, 0, 1.34), size=(0.035, 0.1))
    head = sub(torso, "body", name="head", pos=HEAD_POS)
    sub(head, "geom", name="head_shell", type="box", size=(0.08, 0.09, 0.07), rgba="0.2 0.21 0.23 1")
    for spec in CAMERA_SPECS.values():
        mount = head if spec.body == "head" else torso
        origin = np.asarray(HEAD_POS) if spec.body == "head" else np.zeros(3)
        sub(mount, "camera", name=spec.name, mode="fixed", pos=np.asarray(spec.pos) - origin,
            xyaxes=look_at_xyaxes(np.asarray(spec.pos), np.asarray(spec.target)), fovy=spec.fovy_deg)
        # a small visual housing for the camera, outside its own view frustum
        sub(mount, "geom", type="box", size=(0.013, 0.062, 0.013), pos=np.asarray(spec.pos) - origin - [0.02, 0, 0],
            rgba="0.05 0.05 0.05 1", **_contact("visual"))


def add_robot(worldbody: ET.Element, actuator: ET.Element, equality: ET.Element) -> None:
    """Torso, both arms and hands, their position actuators (named as the joints) and couplings."""
    add_torso(worldbody)
    torso = worldbody.find("body[@name='torso']")
    assert torso is not None
    for side in SIDES:
        hand = add_arm(torso, side)
        add_hand(hand, side)
    # Actuators in shared.robot.JOINT_NAMES order, so ctrl[i] is command[i].
    arm_index = {n: i for side in SIDES for i, n in enumerate(robot.ARM_JOINT_NAMES[side])}
    for name in robot.JOINT_NAMES:
        if name in arm_index:
            i = arm_index[name]
            lim = ARM_LIMITS[i]
            sub(actuator, "position", name=name, joint=name, kp=ARM_KP[i], dampratio=1.0, ctrlrange=(-lim, lim),
                forcerange=(-ARM_FORCE[i], ARM_FORCE[i]))
        else:
            kind = name.split("_hand_", 1)[1]
            lo, hi = {"thumb_rot": THUMB_ROT_RANGE, "thumb_flex": THUMB_FLEX_RANGE}.get(kind, FINGER_RANGE)
            sub(actuator, "position", name=name, joint=name, kp=HAND_KP[kind], dampratio=1.0, ctrlrange=(lo, hi),
                forcerange=(-HAND_FORCE, HAND_FORCE))
    for side in SIDES:
        for finger in ("index", "middle", "ring", "little"):
            sub(equality, "joint", joint1=f"{side}_hand_{finger}_distal", joint2=f"{side}_hand_{finger}",
                polycoef=(0, FINGER_COUPLING, 0, 0, 0), solref="0.005 1")
        sub(equality, "joint", joint1=f"{side}_hand_thumb_distal", joint2=f"{side}_hand_thumb_flex",
            polycoef=(0, THUMB_COUPLING, 0, 0, 0), solref="0.005 1")


def joint_limits() -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of the 26 commanded joints in shared.robot order."""
    lo, hi = [], []
    for name in robot.JOINT_NAMES:
        if "_arm_" in name:
            lim = ARM_LIMITS[int(name[-1]) - 1]
            lo.append(-lim)
            hi.append(lim)
        else:
            kind = name.split("_hand_", 1)[1]
            a, b = {"thumb_rot": THUMB_ROT_RANGE, "thumb_flex": THUMB_FLEX_RANGE}.get(kind, FINGER_RANGE)
            lo.append(a)
            hi.append(b)
    return np.array(lo), np.array(hi)


__all__ = [
    "CAMERA_SPECS", "CameraSpec", "DEFAULT_IMAGE_SIZE", "HOME_ARM_Q", "HUMAN_HAND_LENGTH", "ROBOT_HAND_LENGTH",
    "TABLE_HEIGHT", "WRIST_FORWARD_SHIFT", "add_defaults", "add_robot", "grasp_point", "joint_limits", "thumb_sign",
]
