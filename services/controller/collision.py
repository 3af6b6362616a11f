"""Collision avoidance as a QP inequality: a per-tick distance barrier between geom pairs.

Same construction as :class:`mink.CollisionAvoidanceLimit` (the normal Jacobian at the witness
points of ``mj_geomDistance``), with two changes found necessary on this robot:

- units: the rows bound the displacement ``dq`` of one tick, ``-d'(q) dq <= gain (d - d_min)``, so
  at most ``gain`` of the remaining gap closes per tick (mink 1.3 divides that bound by ``dt``
  although its QP variable is a displacement, which made it ~100x too loose at 100 Hz: a palm
  driven at the table went 2.5 cm into it);
- recovery: below ``d_min`` the bound turns negative (capped at ``max_recovery`` per tick), so a pair
  that got too close, e.g. when the witness points of two nearly parallel capsules jump to their
  other ends between ticks, is pushed back out instead of merely not getting closer.

Pairs farther apart than ``detection_distance`` (by their bounding spheres, vectorised) cost nothing.
"""

from __future__ import annotations

from collections.abc import Sequence

import mink
import mujoco
import numpy as np
from mink.limits.limit import Constraint


class SeparationLimit(mink.Limit):
    def __init__(
        self,
        model: mujoco.MjModel,
        pairs: Sequence[tuple[int, int]],
        *,
        min_distance: float,
        detection_distance: float = 0.08,
        gain: float = 0.5,
        max_recovery: float = 0.002,
    ) -> None:
        if not 0 < gain <= 1:
            raise ValueError("gain must be in (0, 1]")
        self.model = model
        self.pairs = np.array(sorted({(min(a, b), max(a, b)) for a, b in pairs}), dtype=np.int64).reshape(-1, 2)
        self.min_distance = float(min_distance)
        self.detection_distance = max(float(detection_distance), self.min_distance + 1e-3)
        self.gain = float(gain)
        self.max_recovery = float(max_recovery)
        self._rsum = model.geom_rbound[self.pairs[:, 0]] + model.geom_rbound[self.pairs[:, 1]]
        self._fromto = np.zeros(6)
        self._jac1 = np.zeros((3, model.nv))
        self._jac2 = np.zeros((3, model.nv))
        self.active = 0

    def distances(self, data: mujoco.MjData, cutoff: float = 1.0) -> np.ndarray:
        out = np.empty(len(self.pairs))
        for k, (a, b) in enumerate(self.pairs):
            out[k] = mujoco.mj_geomDistance(self.model, data, int(a), int(b), cutoff, self._fromto)
        return out

    def compute_qp_inequalities(self, configuration: mink.Configuration, dt: float) -> Constraint:
        del dt  # the bound is per tick by construction (see the module docstring)
        model, data = self.model, configuration.data
        if len(self.pairs) == 0:
            return Constraint()
        xpos = data.geom_xpos
        diff = xpos[self.pairs[:, 0]] - xpos[self.pairs[:, 1]]
        reach = self._rsum + self.detection_distance
        near = np.nonzero(np.einsum("ij,ij->i", diff, diff) <= reach * reach)[0]
        rows, bounds = [], []
        fromto, jac1, jac2 = self._fromto, self._jac1, self._jac2
        for k in near:
            g1, g2 = int(self.pairs[k, 0]), int(self.pairs[k, 1])
            dist = mujoco.mj_geomDistance(model, data, g1, g2, self.detection_distance, fromto)
            if dist >= self.detection_distance - 1e-12:
                continue
            normal = fromto[3:] - fromto[:3]
            n = np.linalg.norm(normal)
            if n < 1e-12:
                continue
            normal /= n
            mujoco.mj_jac(model, data, jac2, None, fromto[3:], model.geom_bodyid[g2])
            mujoco.mj_jac(model, data, jac1, None, fromto[:3], model.geom_bodyid[g1])
            row = normal @ (jac2 - jac1)  # rate of change of the witness separation
            sign = -1.0 if dist >= 0 else 1.0  # when penetrating the witness vector is reversed
            rows.append(sign * row)
            bounds.append(max(self.gain * (dist - self.min_distance), -self.max_recovery))
        self.active = len(rows)
        if not rows:
            return Constraint()
        return Constraint(G=np.vstack(rows), h=np.array(bounds))
