"""Hand-eye calibration and the wrist's forward shift: the one place camera-frame targets become
robot-base flange poses (paper appendix B.1.2; DESIGN.md section 3).

The policy and the arbiter speak the unified data's language: wrist poses of the *shifted* wrist
frame (wrist-to-fingertip length of a human hand) in the camera frame. The arm IK controls the
flange. So, once, here::

    T_base_flange = T_base_cam @ T_cam_wrist @ Trans(0, 0, -shift)

and the inverse for measured poses. Nothing upstream applies either transform.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from shared.geometry import invert_transform, is_rigid_transform, make_transform


@dataclass(frozen=True)
class HandEyeCalibration:
    """``T_base_cam`` maps camera-frame (OpenCV axes) points into the robot base; ``wrist_shift``
    is the distance (m) from the flange to the shifted wrist frame along the flange's +z."""

    T_base_cam: np.ndarray
    wrist_shift: float
    camera: str = "head"

    def __post_init__(self) -> None:
        if not is_rigid_transform(self.T_base_cam, atol=1e-5):
            raise ValueError("T_base_cam is not a rigid transform")
        if not np.isfinite(self.wrist_shift) or abs(self.wrist_shift) > 0.2:
            raise ValueError(f"implausible wrist shift {self.wrist_shift} m")

    @cached_property
    def T_cam_base(self) -> np.ndarray:
        return invert_transform(self.T_base_cam)

    @cached_property
    def T_wrist_flange(self) -> np.ndarray:
        """Flange pose in the shifted wrist frame."""
        return make_transform(p=np.array([0.0, 0.0, -self.wrist_shift]))

    @cached_property
    def T_flange_wrist(self) -> np.ndarray:
        return make_transform(p=np.array([0.0, 0.0, self.wrist_shift]))

    def flange_in_base(self, T_cam_wrist: np.ndarray) -> np.ndarray:
        """Target wrist pose in the camera frame -> flange pose in the robot base."""
        return self.T_base_cam @ np.asarray(T_cam_wrist, dtype=np.float64) @ self.T_wrist_flange

    def wrist_in_camera(self, T_base_flange: np.ndarray) -> np.ndarray:
        """Measured flange pose in the base -> shifted wrist pose in the camera frame."""
        return self.T_cam_base @ np.asarray(T_base_flange, dtype=np.float64) @ self.T_flange_wrist

    def base_to_camera(self, T_base_x: np.ndarray) -> np.ndarray:
        return self.T_cam_base @ np.asarray(T_base_x, dtype=np.float64)

    # ------------------------------------------------------------------ sources
    @classmethod
    def from_extrinsics(cls, T_c_w: np.ndarray, wrist_shift: float | None = None, camera: str = "head",
                        T_w_base: np.ndarray | None = None) -> "HandEyeCalibration":
        """From a camera's world-to-camera extrinsics (the simulator's, or a calibration result).

        ``T_w_base`` is the robot base in that world (identity in the simulator: the torso is the origin).
        """
        from services.simulator import robot_mjcf as rm

        T_w_base = np.eye(4) if T_w_base is None else np.asarray(T_w_base, dtype=np.float64)
        T_base_cam = invert_transform(T_w_base) @ invert_transform(np.asarray(T_c_w, dtype=np.float64))
        shift = rm.WRIST_FORWARD_SHIFT if wrist_shift is None else float(wrist_shift)
        return cls(T_base_cam, shift, camera)

    @classmethod
    def factory(cls, camera: str = "head") -> "HandEyeCalibration":
        """The nominal calibration from the robot model (the camera is fixed to the head/torso)."""
        import mujoco

        from services.controller.robot_model import build_arm_model
        from services.simulator.cameras import extrinsics

        model = build_arm_model()
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        return cls.from_extrinsics(extrinsics(data, model.camera(camera).id), camera=camera)

    def to_dict(self) -> dict:
        return {"T_base_cam": self.T_base_cam.tolist(), "wrist_shift": self.wrist_shift, "camera": self.camera}

    @classmethod
    def from_dict(cls, d: dict) -> "HandEyeCalibration":
        return cls(np.asarray(d["T_base_cam"], dtype=np.float64), float(d["wrist_shift"]), str(d.get("camera", "head")))
