"""EgoSteer simulator: the bimanual dexterous robot in MuJoCo, its cameras, and a seeded task suite.

Headless by default: rendering uses EGL unless the caller chose another MuJoCo GL backend
(``MUJOCO_GL`` is read when mujoco is first imported, so it is set here, before any import of it).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] == "egl":
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
