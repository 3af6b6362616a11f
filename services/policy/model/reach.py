"""The reach vector: where the act point lies as seen from each wrist, in the action's own frame.

Why: the action chunk moves each wrist relative to its current pose, in its current wrist frame
(``shared.layout.to_relative``). A point given as image coordinates (the pointer's answer) is a long
way from that: the expert would have to infer depth, the camera geometry and the wrist's pose before
the point tells it which way to move, and in session 15 it learned to ignore it. Back-projecting the
point (pointer cell + a predicted depth + the head camera's intrinsics) into the camera frame c_t and
expressing it in each wrist's frame gives the expert the quantity a reach is linear in.

Conventions follow ``shared`` (OpenCV camera axes, 6D rotation = first two columns); the normalised
intrinsics ``head_k`` = (fx / W, fy / H, (cx + 0.5) / W, (cy + 0.5) / H) match the pointer's
normalised coordinates ((u + 0.5) / W, (v + 0.5) / H), so nothing depends on the image size.
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from services.policy.model.config import REACH_SITES
from shared.layout import HAND_SLICES

#: number of reach features: per hand the scaled vector (3), its scaled length (1) and its direction (3)
REACH_FEATURES = 14


def normalised_intrinsics(K: NDArray, raw_hw: tuple[int, int]) -> NDArray:
    """(4,) float32 ``head_k`` of a raw-frame pinhole K and its image size (H, W)."""
    K = np.asarray(K, dtype=np.float64)
    h, w = raw_hw
    return np.array([K[0, 0] / w, K[1, 1] / h, (K[0, 2] + 0.5) / w, (K[1, 2] + 0.5) / h], dtype=np.float32)


def backproject(uv: torch.Tensor, depth: torch.Tensor, head_k: torch.Tensor) -> torch.Tensor:
    """(B, 3) camera-frame points of normalised image points (B, 2) at depths (B,) along +z."""
    fx, fy, cx, cy = head_k.float().unbind(-1)
    z = depth.float()
    x = (uv[:, 0].float() - cx) / fx * z
    y = (uv[:, 1].float() - cy) / fy * z
    return torch.stack([x, y, z], dim=-1)


def rot6d_to_matrix_torch(d6: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3), Gram-Schmidt as :func:`shared.geometry.rot6d_to_matrix` (columns b1, b2, b3)."""
    a1, a2 = d6[..., 0:3], d6[..., 3:6]
    b1 = nn.functional.normalize(a1, dim=-1, eps=1e-8)
    b2 = nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1, eps=1e-8)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def reach_vectors(point_cam: torch.Tensor, state_t: torch.Tensor, site: str = "wrist") -> torch.Tensor:
    """(B, 2, 3) the translation, in each wrist's frame, that a relative action needs to bring that
    hand's ``site`` onto the point, the hand's rotation and fingers unchanged: R_w^T (p - p_w) for the
    wrist, minus the fingertips' centroid (already in the wrist frame) for ``fingertips``.
    ``state_t`` (B, 48) in c_t."""
    if site not in REACH_SITES:
        raise ValueError(f"reach site {site!r} not in {REACH_SITES}")
    s = state_t.float()
    p = point_cam.float()
    out = []
    for hand in ("left", "right"):
        hs = HAND_SLICES[hand]
        R = rot6d_to_matrix_torch(s[:, hs.wrist_rot6d])
        r = torch.einsum("bji,bj->bi", R, p - s[:, hs.wrist_pos])
        if site == "fingertips":
            r = r - s[:, hs.fingertips].view(-1, 5, 3).mean(1)
        out.append(r)
    return torch.stack(out, dim=1)


def reach_features(point_cam: torch.Tensor, state_t: torch.Tensor, scale_m: float, site: str = "wrist") -> torch.Tensor:
    """(B, 14) features of :func:`reach_vectors`: the vector and its length in units of ``scale_m``,
    and its direction (the part a constant-speed reach follows)."""
    return vector_features(reach_vectors(point_cam, state_t, site), scale_m)


def vector_features(r: torch.Tensor, scale_m: float) -> torch.Tensor:
    """(B, 14) the features of :func:`reach_features` from reach vectors ``r`` (B, 2, 3) in metres:
    the one place their layout (per hand: vector, length, direction) is written."""
    n = r.norm(dim=-1, keepdim=True)
    return torch.cat([r / scale_m, n / scale_m, r / n.clamp_min(1e-3)], dim=-1).flatten(1)  # (B, 2 x 7)


def reach_directions(feats: torch.Tensor) -> torch.Tensor:
    """(B, 2, 3) the unit reach vectors of :func:`reach_features` (zero where the features are)."""
    return feats.view(-1, 2, 7)[..., 4:7]


def reach_metres(feats: torch.Tensor, scale_m: float) -> torch.Tensor:
    """(B, 2, 3) the reach vectors of :func:`reach_features` in metres (zero where the features are)."""
    return feats.view(-1, 2, 7)[..., 0:3] * scale_m


class ReachEmbedding(nn.Module):
    """(B, 14) reach features -> (B, D); the last layer starts at zero so an older expert is unchanged."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(REACH_FEATURES, hidden), nn.SiLU(), nn.Linear(hidden, hidden))

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        return self.mlp(feats.to(self.mlp[0].weight.dtype))
