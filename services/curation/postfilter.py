"""Post-filter (paper appendix A.1.4): episode-, chunk- and frame-level checks. Every drop has a reason.

- Episode level (dataset-wise): camera translation and rotation statistics per episode; an
  episode whose statistic falls outside [Q1 - 2.5 IQR, Q3 + 2.5 IQR] of its dataset is dropped.
- Chunk level: for every frame t, the states of the window [t - 5 s, t + 30 frames] are put into
  the current camera frame c_t (wrists relative to the camera, fingertips relative to the wrist,
  as in the 48-D layout). Any coordinate beyond 1.5 m on an axis drops the episode (per clip);
  dataset-wise IQR outliers on each canonical dimension drop it too.
- Frame level (per clip): camera <= 0.20 m and <= 28 deg per frame, wrist and fingertips <= 0.30 m
  per frame, wrist <= 41 deg per frame. Equal to the limit passes.

Per-clip checks run in the worker; dataset-wise ones need every episode's statistics and run when
a dataset is finalised (:func:`dataset_outliers`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.geometry import invert_transform, rot6d_to_matrix, rotation_angle
from shared.layout import HAND_SLICES, STATE_DIM, change_frame


@dataclass(frozen=True)
class PostFilterConfig:
    iqr_k: float = 2.5
    max_cam_trans_m: float = 0.20
    max_cam_rot_deg: float = 28.0
    max_wrist_trans_m: float = 0.30
    max_finger_trans_m: float = 0.30
    max_wrist_rot_deg: float = 41.0
    chunk_past_s: float = 5.0
    chunk_future_frames: int = 30
    abs_limit_m: float = 1.5
    #: dataset-wise IQR needs a distribution: below this many episodes it is skipped (and noted)
    min_episodes_for_iqr: int = 8
    #: the paper mentions hard rotation thresholds on head motion without a number; off by default
    max_cam_rot_total_deg: float | None = None
    canon_sample_rows: int = 256


def frame_deltas(T_c_w: np.ndarray, state: np.ndarray, hand_valid: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Frame-to-frame changes (T-1,) of camera and hands; hand deltas are 0 where a hand is missing."""
    T_w_c = invert_transform(T_c_w)
    cam_t = np.linalg.norm(np.diff(T_w_c[:, :3, 3], axis=0), axis=1)
    R = T_w_c[:, :3, :3]
    cam_r = np.degrees(rotation_angle(np.swapaxes(R[:-1], -1, -2) @ R[1:]))
    wt, wr, ft = [], [], []
    hv = np.ones((len(state), 2), bool) if hand_valid is None else np.asarray(hand_valid, bool)
    for j, side in enumerate(("left", "right")):
        s = HAND_SLICES[side]
        both = hv[:-1, j] & hv[1:, j]
        wt.append(np.where(both, np.linalg.norm(np.diff(state[:, s.wrist_pos], axis=0), axis=1), 0.0))
        Rw = rot6d_to_matrix(state[:, s.wrist_rot6d])
        wr.append(np.where(both, np.degrees(rotation_angle(np.swapaxes(Rw[:-1], -1, -2) @ Rw[1:])), 0.0))
        tips = state[:, s.fingertips].reshape(-1, 5, 3)
        ft.append(np.where(both, np.linalg.norm(np.diff(tips, axis=0), axis=2).max(axis=1), 0.0))
    return {"cam_trans": cam_t, "cam_rot": cam_r, "wrist_trans": np.max(wt, axis=0),
            "wrist_rot": np.max(wr, axis=0), "finger_trans": np.max(ft, axis=0)}


def frame_level_reasons(T_c_w: np.ndarray, state: np.ndarray, hand_valid: np.ndarray | None = None,
                        cfg: PostFilterConfig = PostFilterConfig()) -> list[str]:
    if len(state) < 2:
        return []
    d = frame_deltas(T_c_w, state, hand_valid)
    limits = {"cam_trans": (cfg.max_cam_trans_m, "m"), "cam_rot": (cfg.max_cam_rot_deg, "deg"),
              "wrist_trans": (cfg.max_wrist_trans_m, "m"), "wrist_rot": (cfg.max_wrist_rot_deg, "deg"),
              "finger_trans": (cfg.max_finger_trans_m, "m")}
    out = []
    for k, (lim, unit) in limits.items():
        bad = np.flatnonzero(d[k] > lim)
        if len(bad):
            out.append(f"frame jump: {k} {d[k][bad[0]]:.3f} {unit} > {lim} {unit} at frame {bad[0] + 1}")
    return out


def canonical_windows(T_c_w: np.ndarray, state: np.ndarray, fps: float,
                      cfg: PostFilterConfig = PostFilterConfig()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(min (48,), max (48,), sample (n, 48)) of all window states in their current camera frames."""
    T = len(state)
    past = int(round(cfg.chunk_past_s * fps))
    lo = np.full(STATE_DIM, np.inf)
    hi = np.full(STATE_DIM, -np.inf)
    rng = np.random.default_rng(0)
    samples = []
    per_t = max(1, cfg.canon_sample_rows // max(T, 1))
    for t in range(T):
        a, b = max(0, t - past), min(T, t + cfg.chunk_future_frames + 1)
        c = change_frame(state[a:b], T_c_w[t])
        lo = np.minimum(lo, c.min(axis=0))
        hi = np.maximum(hi, c.max(axis=0))
        samples.append(c[rng.integers(0, len(c), per_t)])
    sample = np.concatenate(samples) if samples else np.zeros((0, STATE_DIM))
    if len(sample) > cfg.canon_sample_rows:
        sample = sample[rng.choice(len(sample), cfg.canon_sample_rows, replace=False)]
    return lo, hi, sample


def position_dims() -> np.ndarray:
    """Mask of the 48 dims that are positions in metres (wrist xyz and fingertips)."""
    m = np.zeros(STATE_DIM, bool)
    for s in HAND_SLICES.values():
        m[s.wrist_pos] = True
        m[s.fingertips] = True
    return m


def chunk_limit_reasons(lo: np.ndarray, hi: np.ndarray, cfg: PostFilterConfig = PostFilterConfig()) -> list[str]:
    pos = position_dims()
    worst = np.maximum(np.abs(lo), np.abs(hi))
    bad = np.flatnonzero(pos & (worst > cfg.abs_limit_m))
    if len(bad):
        from shared.layout import DIM_NAMES

        return [f"chunk: {DIM_NAMES[bad[0]]} reaches {worst[bad[0]]:.2f} m > {cfg.abs_limit_m} m in the camera frame"]
    return []


def camera_stats(T_c_w: np.ndarray) -> dict[str, float]:
    """Per-episode camera motion statistics for the dataset-wise IQR."""
    T_w_c = invert_transform(T_c_w)
    p = T_w_c[:, :3, 3]
    R = T_w_c[:, :3, :3]
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1) if len(p) > 1 else np.zeros(1)
    rsteps = np.degrees(rotation_angle(np.swapaxes(R[:-1], -1, -2) @ R[1:])) if len(p) > 1 else np.zeros(1)
    from_first = np.degrees(rotation_angle(np.swapaxes(R[:1], -1, -2) @ R))
    return {
        "cam_trans_per_frame": float(steps.mean()),
        "cam_trans_extent": float(np.linalg.norm(p - p[0], axis=1).max()),
        "cam_rot_per_frame": float(rsteps.mean()),
        "cam_rot_extent": float(from_first.max()),
    }


def iqr_fences(values: np.ndarray, k: float = 2.5) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(values, np.float64)
    q1, q3 = np.percentile(v, 25, axis=0), np.percentile(v, 75, axis=0)
    iqr = q3 - q1
    return q1 - k * iqr, q3 + k * iqr


def dataset_outliers(episodes: list[dict], cfg: PostFilterConfig = PostFilterConfig()) -> tuple[dict[str, list[str]], dict]:
    """Dataset-wise episode- and chunk-level IQR drops.

    ``episodes``: dicts with ``key``, ``dataset``, ``camera_stats`` (dict), ``canon_min``,
    ``canon_max`` (48,) and ``canon_sample`` (n, 48). Returns ({key: reasons}, notes).
    """
    drops: dict[str, list[str]] = {}
    notes: dict = {}
    by_ds: dict[str, list[dict]] = {}
    for e in episodes:
        by_ds.setdefault(e["dataset"], []).append(e)
    for ds, eps in by_ds.items():
        if cfg.max_cam_rot_total_deg is not None:
            for e in eps:
                if e["camera_stats"]["cam_rot_extent"] > cfg.max_cam_rot_total_deg:
                    drops.setdefault(e["key"], []).append(
                        f"episode: head rotation {e['camera_stats']['cam_rot_extent']:.1f} deg > {cfg.max_cam_rot_total_deg}")
        if len(eps) < cfg.min_episodes_for_iqr:
            notes[ds] = f"IQR checks skipped: {len(eps)} episodes < {cfg.min_episodes_for_iqr}"
            continue
        names = sorted(eps[0]["camera_stats"])
        vals = np.array([[e["camera_stats"][n] for n in names] for e in eps])
        lo, hi = iqr_fences(vals, cfg.iqr_k)
        for e, v in zip(eps, vals):
            for n, x, a, b in zip(names, v, lo, hi):
                if x < a or x > b:
                    drops.setdefault(e["key"], []).append(f"episode: {n} {x:.4g} outside IQR fence [{a:.4g}, {b:.4g}]")
        pool = np.concatenate([np.asarray(e["canon_sample"]) for e in eps])
        clo, chi = iqr_fences(pool, cfg.iqr_k)
        from shared.layout import DIM_NAMES

        for e in eps:
            mn, mx = np.asarray(e["canon_min"]), np.asarray(e["canon_max"])
            bad = np.flatnonzero((mn < clo) | (mx > chi))
            if len(bad):
                d = bad[0]
                drops.setdefault(e["key"], []).append(
                    f"chunk: {DIM_NAMES[d]} [{mn[d]:.3f}, {mx[d]:.3f}] outside IQR fence [{clo[d]:.3f}, {chi[d]:.3f}]"
                    + (f" (+{len(bad) - 1} more dims)" if len(bad) > 1 else ""))
        notes[ds] = {"episodes": len(eps), "camera_fences": {n: [float(a), float(b)] for n, a, b in zip(names, lo, hi)}}
    return drops, notes
