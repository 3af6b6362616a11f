"""Ground truth in the unified episode format: wrist poses, fingertips in the wrist frame, the 48-D state.

The wrist is the shifted ``{side}_wrist`` site (DESIGN.md section 3), so a simulated episode's
state is directly comparable with a curated human one; fingertips are the five tip sites.
"""

from __future__ import annotations

import mujoco
import numpy as np

from shared import layout, robot
from shared.geometry import make_transform


class HandGroundTruth:
    """Cached site ids for fast per-frame state extraction."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.wrist = {s: model.site(robot.WRIST_SITE[s]).id for s in layout.HANDS}
        self.tips = {s: np.array([model.site(n).id for n in robot.FINGERTIP_SITES[s]]) for s in layout.HANDS}

    def wrist_pose(self, data: mujoco.MjData, side: str) -> np.ndarray:
        """T_w_wrist (4x4)."""
        i = self.wrist[side]
        return make_transform(data.site_xmat[i].reshape(3, 3).copy(), data.site_xpos[i].copy())

    def fingertips(self, data: mujoco.MjData, side: str) -> np.ndarray:
        """(5, 3) thumb..little in the wrist frame."""
        i = self.wrist[side]
        R = data.site_xmat[i].reshape(3, 3)
        return (data.site_xpos[self.tips[side]] - data.site_xpos[i]) @ R

    def state(self, data: mujoco.MjData) -> np.ndarray:
        """The 48-D world-frame state (left hand, then right)."""
        return layout.state_vector(
            self.wrist_pose(data, "left"), self.fingertips(data, "left"),
            self.wrist_pose(data, "right"), self.fingertips(data, "right"),
        )
