"""The simulated robot's joint layout: the contract between simulator, controller and recorder.

Two 7-DoF arms (RM75-like) and two 6-DoF hands (RY-H2-like: thumb rotation, thumb flexion, four
finger flexions; distal joints are coupled inside the hand and not commanded). The command and
state vectors are ordered: left arm, right arm, left hand, right hand (26 numbers).
"""

from __future__ import annotations

ARM_DOF = 7
HAND_DOF = 6
NUM_JOINTS = 2 * ARM_DOF + 2 * HAND_DOF  # 26

HAND_JOINTS = ("thumb_rot", "thumb_flex", "index", "middle", "ring", "little")

ARM_JOINT_NAMES = {side: tuple(f"{side}_arm_j{i}" for i in range(1, ARM_DOF + 1)) for side in ("left", "right")}
HAND_JOINT_NAMES = {side: tuple(f"{side}_hand_{j}" for j in HAND_JOINTS) for side in ("left", "right")}

JOINT_NAMES: tuple[str, ...] = (
    ARM_JOINT_NAMES["left"] + ARM_JOINT_NAMES["right"] + HAND_JOINT_NAMES["left"] + HAND_JOINT_NAMES["right"]
)

LEFT_ARM = slice(0, ARM_DOF)
RIGHT_ARM = slice(ARM_DOF, 2 * ARM_DOF)
LEFT_HAND = slice(2 * ARM_DOF, 2 * ARM_DOF + HAND_DOF)
RIGHT_HAND = slice(2 * ARM_DOF + HAND_DOF, NUM_JOINTS)
ARM_SLICES = {"left": LEFT_ARM, "right": RIGHT_ARM}
HAND_SLICES = {"left": LEFT_HAND, "right": RIGHT_HAND}

#: Site names the MJCF must define (wrist frame of DESIGN.md section 3, with the forward shift,
#: and the five fingertips thumb..little), and the camera names.
WRIST_SITE = {side: f"{side}_wrist" for side in ("left", "right")}
FINGERTIP_SITES = {side: tuple(f"{side}_tip_{f}" for f in ("thumb", "index", "middle", "ring", "little")) for side in ("left", "right")}
CAMERAS = ("head", "chest")
