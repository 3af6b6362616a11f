"""Reconstruction metrics of the paper's table (appendix A.1.2), all in millimetres.

- RPE: relative translation error between frame pairs ``delta`` apart, no alignment (so it sees
  metric-scale errors).
- ATE: RMSE of camera positions after one Sim(3) (Umeyama) alignment of the whole trajectory.
- WA-MPJPE: mean joint error after one Sim(3) per 100-frame segment (all joints of the segment).
- W-MPJPE: mean joint error after an SE(3) fitted on the first frame of each segment only.
"""

from __future__ import annotations

import numpy as np

from shared.geometry import invert_transform


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) minimising |dst - (s R src + t)|^2 over point sets (N, 3)."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = (xs ** 2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var) if with_scale and var > 1e-12 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def ate_mm(est_pos: np.ndarray, gt_pos: np.ndarray) -> float:
    s, R, t = umeyama(est_pos, gt_pos, True)
    e = gt_pos - (s * est_pos @ R.T + t)
    return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))) * 1000)


def rpe_mm(est_T_w_c: np.ndarray, gt_T_w_c: np.ndarray, delta: int = 1) -> float:
    """RMSE of the translation of inv(rel_gt) @ rel_est over all pairs (i, i + delta)."""
    errs = []
    for i in range(len(gt_T_w_c) - delta):
        rg = invert_transform(gt_T_w_c[i]) @ gt_T_w_c[i + delta]
        re = invert_transform(est_T_w_c[i]) @ est_T_w_c[i + delta]
        errs.append(np.linalg.norm((invert_transform(rg) @ re)[:3, 3]))
    return float(np.sqrt(np.mean(np.square(errs))) * 1000) if errs else float("nan")


def _segments(T: int, seg: int) -> list[tuple[int, int]]:
    out = [(a, min(a + seg, T)) for a in range(0, T, seg)]
    if len(out) > 1 and out[-1][1] - out[-1][0] < seg // 2:  # fold a short tail into the previous one
        out[-2] = (out[-2][0], out[-1][1])
        out.pop()
    return out


def wa_mpjpe_mm(est: np.ndarray, gt: np.ndarray, seg: int = 100, mask: np.ndarray | None = None) -> float:
    """est, gt: (T, J, 3) world joints; one Sim(3) per segment over all its joints."""
    mask = np.ones(est.shape[:2], bool) if mask is None else mask
    errs = []
    for a, b in _segments(len(est), seg):
        m = mask[a:b]
        if m.sum() < 3:
            continue
        s, R, t = umeyama(est[a:b][m], gt[a:b][m], True)
        e = np.linalg.norm(gt[a:b][m] - (s * est[a:b][m] @ R.T + t), axis=1)
        errs.append(e)
    return float(np.mean(np.concatenate(errs)) * 1000) if errs else float("nan")


def w_mpjpe_mm(est: np.ndarray, gt: np.ndarray, seg: int = 100, mask: np.ndarray | None = None) -> float:
    """SE(3) fitted on the first frame of each segment, applied to the whole segment."""
    mask = np.ones(est.shape[:2], bool) if mask is None else mask
    errs = []
    for a, b in _segments(len(est), seg):
        f = next((t for t in range(a, b) if mask[t].sum() >= 3), None)
        if f is None:
            continue
        _, R, t = umeyama(est[f][mask[f]], gt[f][mask[f]], False)
        m = mask[a:b]
        e = np.linalg.norm(gt[a:b][m] - (est[a:b][m] @ R.T + t), axis=1)
        errs.append(e)
    return float(np.mean(np.concatenate(errs)) * 1000) if errs else float("nan")
