"""Sensor cameras: pinhole intrinsics, OpenCV extrinsics, and one-pass RGB + depth rendering.

MuJoCo cameras look down their -z with +y up; the project's camera frame is OpenCV's (x right,
y down, z forward), so ``R_world_cv = R_world_mj @ diag(1, -1, -1)``. MuJoCo renders a symmetric
frustum with square pixels from the vertical field of view, so ``fx = fy = (H / 2) / tan(fovy / 2)``
and the principal point is the image centre, ``((W - 1) / 2, (H - 1) / 2)`` in OpenCV's convention
(integer coordinates at pixel centres). Depth is planar (z along the optical axis, metres), as
a RealSense reports it, with 0 where the ray hits nothing.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import mujoco
import numpy as np

from shared.geometry import invert_transform, make_transform

#: MuJoCo camera axes -> OpenCV camera axes.
MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def intrinsics(model: mujoco.MjModel, camera: str | int, width: int, height: int) -> Intrinsics:
    """Pinhole intrinsics of a fixed MuJoCo camera rendered at ``width x height``."""
    cam_id = model.camera(camera).id
    fovy = math.radians(float(model.cam_fovy[cam_id]))  # MJCF fovy is always in degrees
    f = (height / 2.0) / math.tan(fovy / 2.0)
    return Intrinsics(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)


def camera_pose_world(data: mujoco.MjData, cam_id: int) -> np.ndarray:
    """T_w_c: the camera's pose in the world with OpenCV axes."""
    R = data.cam_xmat[cam_id].reshape(3, 3) @ MJ_TO_CV
    return make_transform(R, data.cam_xpos[cam_id])


def extrinsics(data: mujoco.MjData, cam_id: int) -> np.ndarray:
    """T_c_w: world-to-camera (OpenCV axes), the episode format's extrinsics."""
    return invert_transform(camera_pose_world(data, cam_id))


@dataclass
class CameraFrame:
    """One camera's frame with its calibration: what a curated episode stores per frame."""

    name: str
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray | None  # (H, W) float32, metres along the optical axis; 0 = no return
    K: np.ndarray  # (3, 3)
    T_c_w: np.ndarray  # (4, 4)
    time_ns: int


def _gl_context(width: int, height: int):  # -> a mujoco GLContext
    """A headless GL context: EGL unless ``MUJOCO_GL`` names another backend.

    ``mujoco.GLContext`` is bound when mujoco is first imported, which may have happened before
    our package set ``MUJOCO_GL``; choosing the backend module here makes rendering headless anyway.
    """
    backend = os.environ.get("MUJOCO_GL", "egl").lower()
    if backend == "egl":
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
        from mujoco.osmesa import GLContext  # type: ignore[no-redef]
    else:
        GLContext = mujoco.GLContext  # type: ignore[misc]  # noqa: N806
    return GLContext(width, height)


class CameraRenderer:
    """Offscreen renderer that reads RGB and depth from a single pass.

    One GL context for the simulator's lifetime; the MuJoCo render context is rebuilt when the
    model changes (each reset compiles a new model). ``mujoco.Renderer`` renders twice for RGB +
    depth; one pass halves the cost, which matters at 2 cameras x 30 Hz on a CPU rasteriser.
    """

    def __init__(self, max_width: int = 640, max_height: int = 480, max_geom: int = 4000) -> None:
        self.max_width, self.max_height, self.max_geom = max_width, max_height, max_geom
        self._gl = _gl_context(max_width, max_height)
        self._gl.make_current()
        self._model: mujoco.MjModel | None = None
        self._con: mujoco.MjrContext | None = None
        self._scene: mujoco.MjvScene | None = None
        self._opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED

    def bind(self, model: mujoco.MjModel) -> None:
        if model is self._model:
            return
        if model.vis.global_.offwidth < self.max_width or model.vis.global_.offheight < self.max_height:
            raise ValueError("model offscreen buffer is smaller than the renderer's maximum size")
        self._gl.make_current()
        if self._con is not None:
            self._con.free()
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=self.max_geom)
        self._model = model

    def render(self, model: mujoco.MjModel, data: mujoco.MjData, camera: str, width: int, height: int,
               depth: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        if width > self.max_width or height > self.max_height:
            raise ValueError(f"{width}x{height} exceeds the renderer's {self.max_width}x{self.max_height}")
        self.bind(model)
        assert self._scene is not None and self._con is not None
        self._gl.make_current()
        self._cam.fixedcamid = model.camera(camera).id
        mujoco.mjv_updateScene(model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        rect = mujoco.MjrRect(0, 0, width, height)
        mujoco.mjr_render(rect, self._scene, self._con)
        rgb = np.empty((height, width, 3), dtype=np.uint8)
        zbuf = np.empty((height, width), dtype=np.float32) if depth else None
        mujoco.mjr_readPixels(rgb, zbuf, rect, self._con)
        rgb = np.ascontiguousarray(rgb[::-1])  # OpenGL rows are bottom-up
        if zbuf is None:
            return rgb, None
        return rgb, self._linear_depth(model, zbuf[::-1])

    @staticmethod
    def _linear_depth(model: mujoco.MjModel, z: np.ndarray) -> np.ndarray:
        """Reversed-Z window depth in [0, 1] (1 = near) to metres along the optical axis."""
        extent = model.stat.extent
        near = np.float32(model.vis.map.znear * extent)
        far = np.float32(model.vis.map.zfar * extent)
        # glFrustum's c and d, remapped the way MuJoCo's reversed-Z projection remaps them.
        c = np.float32(-0.5) * (-(far + near) / (far - near)) - np.float32(0.5)
        d = np.float32(-0.5) * (-(np.float32(2) * far * near) / (far - near))
        depth = (d / (z.astype(np.float64) + c)).astype(np.float32)
        depth[z <= 0.0] = 0.0  # nothing hit (background): 0, as a RealSense reports "no return"
        return np.ascontiguousarray(depth)

    def close(self) -> None:
        if self._gl is None:
            return
        try:
            self._gl.make_current()
            if self._con is not None:
                self._con.free()
        finally:
            self._con = None
            self._gl.free()
            self._gl = None  # type: ignore[assignment]

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown, GL already gone
            pass
