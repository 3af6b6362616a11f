"""Relative motion mapping for seamless handover (paper section 4).

When the pedal is pressed at step t the mapper records, per hand i, the robot wrist pose
``T_R(t)``, the operator wrist pose ``T_H(t)``, the robot hand joints ``q_R(t)`` and the glove
state ``q_H(t)``. Afterwards, for t' >= t:

    T_R(t') = T_R(t) @ inv(T_H(t)) @ T_H(t')          q_R(t') = q_R(t) + q_H(t') - q_H(t)

so at the moment of the press the command equals the robot's own pose (no jump) and the operator
takes over by mimicking the robot's motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.geometry import invert_transform

SIDES = ("left", "right")


@dataclass
class Anchor:
    T_R: np.ndarray  # robot wrist pose (4x4) at the press, in the frame targets are given in
    T_H_inv: np.ndarray  # inverse of the operator wrist pose at the press (tracker frame)
    q_R: np.ndarray  # (6,) robot hand joints at the press
    q_H: np.ndarray  # (6,) glove angles at the press


class RelativeMotionMapper:
    def __init__(self, q_low: np.ndarray | None = None, q_high: np.ndarray | None = None):
        self.q_low = None if q_low is None else np.asarray(q_low, dtype=np.float64)
        self.q_high = None if q_high is None else np.asarray(q_high, dtype=np.float64)
        self.anchors: dict[str, Anchor] = {}

    @property
    def engaged(self) -> bool:
        return bool(self.anchors)

    def engage(self, T_R: dict[str, np.ndarray], T_H: dict[str, np.ndarray], q_R: dict[str, np.ndarray],
               q_H: dict[str, np.ndarray]) -> None:
        self.anchors = {
            side: Anchor(np.asarray(T_R[side], float).copy(), invert_transform(T_H[side]),
                         np.asarray(q_R[side], float).copy(), np.asarray(q_H[side], float).copy())
            for side in SIDES
        }

    def release(self) -> None:
        self.anchors = {}

    def wrist(self, side: str, T_H_now: np.ndarray) -> np.ndarray:
        a = self.anchors[side]
        return a.T_R @ a.T_H_inv @ np.asarray(T_H_now, dtype=np.float64)

    def hand(self, side: str, q_H_now: np.ndarray) -> np.ndarray:
        a = self.anchors[side]
        q = a.q_R + np.asarray(q_H_now, dtype=np.float64) - a.q_H
        if self.q_low is not None and self.q_high is not None:
            q = np.clip(q, self.q_low, self.q_high)
        return q
