"""4D motion estimation (paper appendix A.1.2) behind small interfaces with CPU defaults.

Stages and their CPU defaults:

- camera-frame hands: :class:`MediaPipePnPHands` -- MediaPipe's metric world landmarks (a hand
  model of average size) posed in the camera by ``cv2.solvePnP`` against the image landmarks with
  the intrinsics; gives 21 metric keypoints per hand in the camera frame. Slot: :class:`HaWoRHands`.
- camera trajectory up to scale: :class:`LKVisualOdometry` -- LK feature tracks with hand boxes
  masked out, essential-matrix initialisation with ``recoverPose``, then PnP against triangulated
  map points (which keeps one scale along the clip), rotation-only fallback while there is too
  little parallax. Slot: :class:`DPVOTracker`.
- metric scale ``s = median_{t,(u,v) in B_t} D_metric / D_tracked`` (the paper's equation) over
  background map points, with a metric depth source: :class:`HandAnchorDepth` (CPU default: the
  known hand size is the metric anchor -- background points just around a hand lie on the surface
  it works on, at the hand's metric depth), :class:`NativeDepth` (a dataset's own depth maps) or
  the :class:`Any4DDepth` slot.
- world-space hands ``x_world = R^T (x_cam - p)`` and the 48-D states of DESIGN.md section 3.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np

from shared.geometry import invert_transform, make_transform, world_from_camera_points, wrist_frame_from_landmarks
from shared.layout import STATE_DIM, state_vector
from services.curation.hands import HandDetection

SIDES = ("left", "right")
FINGERTIPS = (4, 8, 12, 16, 20)


# ----------------------------------------------------------------------------- intrinsics
def default_intrinsics(width: int, height: int, hfov_deg: float = 90.0) -> np.ndarray:
    """Pinhole guess for clips without calibration; 90 deg is typical of head cameras."""
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=np.float64)


def scale_intrinsics(K: np.ndarray, sx: float, sy: float | None = None) -> np.ndarray:
    sy = sx if sy is None else sy
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[0, :] *= sx
    K2[1, :] *= sy
    return K2


# ----------------------------------------------------------------------------- camera-frame hands
@dataclass
class CameraHands:
    """Camera-frame hand keypoints for a run of frames: ``kp`` (T, 2, 21, 3) metres, NaN where missing."""

    kp: np.ndarray
    valid: np.ndarray  # (T, 2) bool, index 0 = left, 1 = right
    reproj_px: np.ndarray  # (T, 2) PnP reprojection RMS, NaN where missing


class HandReconstructor(Protocol):
    name: str

    def reconstruct(self, dets: list[list[HandDetection]], K: np.ndarray) -> CameraHands: ...


def ray_rotation(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Smallest rotation taking the optical axis onto the ray through pixel ``uv``."""
    d = np.linalg.solve(K, np.array([uv[0], uv[1], 1.0]))
    d /= np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, d)
    s, c = np.linalg.norm(v), float(z @ d)
    if s < 1e-9:
        return np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * ((1 - c) / s ** 2)


def translation_given_rotation(obj_rot: np.ndarray, px: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Linear least squares for t in  u = proj(K (X + t)) with X already rotated."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    du, dv = px[:, 0] - cx, px[:, 1] - cy
    n = len(px)
    A = np.zeros((2 * n, 3))
    b = np.zeros(2 * n)
    A[:n, 0], A[:n, 2], b[:n] = fx, -du, du * obj_rot[:, 2] - fx * obj_rot[:, 0]
    A[n:, 1], A[n:, 2], b[n:] = fy, -dv, dv * obj_rot[:, 2] - fy * obj_rot[:, 1]
    return np.linalg.lstsq(A, b, rcond=None)[0]


def pnp_hand(world: np.ndarray, px: np.ndarray, K: np.ndarray,
             guess: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Pose MediaPipe's hand-centred metric landmarks in the camera: returns (rvec, tvec, rms px).

    MediaPipe regresses world landmarks in the frame of its hand crop, i.e. about aligned with
    the ray through the hand. Starting Levenberg-Marquardt from that rotation (and the linear
    translation for it) keeps the solution out of the mirror-flip ambiguity of a near-planar
    hand that a global PnP solver falls into now and then.
    """
    obj = np.ascontiguousarray(world, dtype=np.float64)
    img = np.ascontiguousarray(px, dtype=np.float64)
    R0 = ray_rotation(K, img.mean(axis=0))
    t0 = translation_given_rotation(obj @ R0.T, img, K)
    if t0[2] <= 0:
        return None
    rvec, _ = cv2.Rodrigues(R0)
    tvec = t0.reshape(3, 1)
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, None, rvec, tvec)
    if tvec[2, 0] <= 0:
        return None
    return rvec, tvec, _rms(obj, img, K, rvec, tvec)


def _rms(obj, img, K, rvec, tvec) -> float:
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))


@dataclass
class MediaPipePnPHands:
    """Metric camera-frame hands from MediaPipe world landmarks + PnP (CPU default)."""

    max_reproj_px: float = 25.0
    flip_window: int = 5
    flip_deg: float = 60.0
    #: landmarks used for the pose (all 21; palm-only (0, 1, 5, 9, 13, 17) was worse on EgoDex)
    pnp_points: tuple[int, ...] = tuple(range(21))
    name: str = "mediapipe-pnp"

    def reconstruct(self, dets: list[list[HandDetection]], K: np.ndarray) -> CameraHands:
        T = len(dets)
        kp = np.full((T, 2, 21, 3), np.nan)
        valid = np.zeros((T, 2), dtype=bool)
        rms = np.full((T, 2), np.nan)
        prev: list[tuple[np.ndarray, np.ndarray] | None] = [None, None]
        for t, ds in enumerate(dets):
            seen = [False, False]
            for d in ds:
                if d.landmarks_world is None or d.landmarks_px is None or d.side is None:
                    continue
                j = SIDES.index(d.side)
                if seen[j]:
                    continue
                seen[j] = True
                idx = list(self.pnp_points)
                r = pnp_hand(d.landmarks_world[idx], d.landmarks_px[idx], K, prev[j])
                if r is None or r[2] > self.max_reproj_px:
                    prev[j] = None
                    continue
                rvec, tvec, e = r
                R, _ = cv2.Rodrigues(rvec)
                kp[t, j] = d.landmarks_world @ R.T + tvec.ravel()
                valid[t, j] = True
                rms[t, j] = e
                prev[j] = (rvec, tvec)
            for j in range(2):
                if not seen[j]:
                    prev[j] = None
        reject_rotation_flips(kp, valid, self.flip_window, self.flip_deg)
        rms[~valid] = np.nan
        return CameraHands(kp, valid, rms)


def reject_rotation_flips(kp: np.ndarray, valid: np.ndarray, window: int = 5, max_deg: float = 60.0) -> int:
    """Drop frames whose wrist orientation disagrees with most of its neighbours (in place).

    MediaPipe's world landmarks now and then come out mirrored or turned over for a frame or two
    (a near-planar hand seen edge-on); posed by PnP they make 90-170 deg wrist "jumps" that no
    hand makes in 33 ms. Such frames are marked missing and later interpolated.
    """
    from shared.geometry import rotation_angle

    dropped = 0
    for j, side in enumerate(SIDES):
        idx = np.flatnonzero(valid[:, j])
        if len(idx) < 3:
            continue
        R = np.zeros((len(idx), 3, 3))
        ok = np.ones(len(idx), bool)
        for k, t in enumerate(idx):
            try:
                R[k] = wrist_frame_from_landmarks(kp[t, j], side)[:3, :3]
            except ValueError:
                ok[k] = False
        bad = ~ok
        for k in range(len(idx)):
            if not ok[k]:
                continue
            nb = [m for m in range(max(0, k - window), min(len(idx), k + window + 1)) if m != k and ok[m]]
            if len(nb) < 2:
                continue
            ang = np.degrees(rotation_angle(np.swapaxes(R[nb], -1, -2) @ R[k]))
            if np.mean(ang > max_deg) > 0.5:
                bad[k] = True
        for k in np.flatnonzero(bad):
            valid[idx[k], j] = False
            kp[idx[k], j] = np.nan
            dropped += 1
    return dropped


@dataclass
class HaWoRHands:
    """Slot for HaWoR's ViT hand reconstructor (MANO in the camera frame), loaded from a local checkpoint.

    Needs the ``hawor`` package and its checkpoint plus the MANO model files on disk; raises a
    clear error when any is missing. Nothing is downloaded.
    """

    checkpoint: str
    mano_dir: str
    device: str = "cuda"
    name: str = "hawor"

    def __post_init__(self) -> None:
        for p in (self.checkpoint, self.mano_dir):
            if not os.path.exists(p):
                raise FileNotFoundError(f"HaWoR needs {p!r} on local disk (checkpoint and MANO files)")
        try:
            import hawor  # type: ignore[import-not-found]  # noqa: F401
        except ImportError as e:
            raise ImportError("the HaWoR back-end needs the 'hawor' package (github.com/ThunderVVV/HaWoR)") from e

    def reconstruct(self, dets: list[list[HandDetection]], K: np.ndarray) -> CameraHands:  # pragma: no cover
        raise NotImplementedError("HaWoR inference is wired by users who have its weights")


# ----------------------------------------------------------------------------- camera trajectory
@dataclass
class Trajectory:
    """Up-to-scale camera poses ``T_w_c`` (T, 4, 4); world = the first frame's camera."""

    T_w_c: np.ndarray
    tracked: np.ndarray  # (T,) bool: pose came from PnP/essential (False: rotation-only or held)
    initialized: bool
    # background map-point observations for the scale: frame index, u, v, tracked depth
    obs_frame: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    obs_uv: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    obs_depth: np.ndarray = field(default_factory=lambda: np.zeros(0))


class CameraTracker(Protocol):
    name: str

    def reset(self, K: np.ndarray, size: tuple[int, int]) -> None: ...

    def step(self, gray: np.ndarray, mask_boxes: list[np.ndarray]) -> None: ...

    def finish(self) -> Trajectory: ...


def _bearings(uv: np.ndarray, Kinv: np.ndarray) -> np.ndarray:
    h = np.c_[uv, np.ones(len(uv))] @ Kinv.T
    return h / np.linalg.norm(h, axis=1, keepdims=True)


def kabsch_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """R minimising sum |R a_i - b_i|^2 (unit bearings)."""
    H = a.T @ b
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    return Vt.T @ D @ U.T


def rotation_ransac(a: np.ndarray, b: np.ndarray, thresh_rad: float = 0.004, iters: int = 64,
                    rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rotation between bearing sets robust to moving objects (pure-rotation model)."""
    rng = rng or np.random.default_rng(0)
    n = len(a)
    best = np.ones(n, dtype=bool)
    best_n = -1
    for _ in range(iters):
        idx = rng.choice(n, 3, replace=False)
        R = kabsch_rotation(a[idx], b[idx])
        err = np.linalg.norm(a @ R.T - b, axis=1)
        inl = err < thresh_rad
        if inl.sum() > best_n:
            best_n, best = int(inl.sum()), inl
    return kabsch_rotation(a[best], b[best]), best


@dataclass
class LKVisualOdometry:
    """Monocular VO: LK tracks (hands masked), essential-matrix init, PnP on a triangulated map.

    Scale is arbitrary (the initial baseline is 1) but held along the clip by tracking against
    the same map; the metric scale comes later from a depth source.
    """

    max_features: int = 400
    min_features: int = 200
    min_distance: int = 12
    init_parallax_deg: float = 1.0
    tri_parallax_deg: float = 1.0
    min_init_points: int = 40
    min_pnp_points: int = 12
    fb_thresh_px: float = 1.0
    mask_pad: float = 0.1
    name: str = "lk-vo"

    def reset(self, K: np.ndarray, size: tuple[int, int]) -> None:
        self.K = np.asarray(K, dtype=np.float64)
        self.Kinv = np.linalg.inv(self.K)
        self.size = size  # (w, h)
        self.prev: np.ndarray | None = None
        self.pts = np.zeros((0, 2), np.float32)
        self.ids = np.zeros(0, np.int64)
        self.next_id = 0
        self.first_uv: dict[int, np.ndarray] = {}
        self.first_frame: dict[int, int] = {}
        self.X: dict[int, np.ndarray] = {}
        self.poses: list[np.ndarray] = []  # T_w_c
        self.tracked: list[bool] = []
        self.frame_obs: list[tuple[np.ndarray, np.ndarray]] = []
        self.initialized = False
        self.t = -1
        self.rng = np.random.default_rng(0)

    # -- helpers
    def _mask(self, boxes: list[np.ndarray]) -> np.ndarray:
        w, h = self.size
        m = np.full((h, w), 255, np.uint8)
        for b in boxes:
            x0, y0, x1, y1 = b
            bw, bh = x1 - x0, y1 - y0
            x0, x1 = (x0 - self.mask_pad * bw) * w, (x1 + self.mask_pad * bw) * w
            y0, y1 = (y0 - self.mask_pad * bh) * h, (y1 + self.mask_pad * bh) * h
            cv2.rectangle(m, (int(max(0, x0)), int(max(0, y0))), (int(min(w - 1, x1)), int(min(h - 1, y1))), 0, -1)
        return m

    def _replenish(self, gray: np.ndarray, mask: np.ndarray) -> None:
        if len(self.pts) >= self.min_features:
            return
        m = mask.copy()
        for p in self.pts:
            cv2.circle(m, (int(p[0]), int(p[1])), self.min_distance, 0, -1)
        new = cv2.goodFeaturesToTrack(gray, self.max_features - len(self.pts), 0.01, self.min_distance, mask=m,
                                      blockSize=7)
        if new is None:
            return
        new = new.reshape(-1, 2).astype(np.float32)
        ids = np.arange(self.next_id, self.next_id + len(new))
        self.next_id += len(new)
        for i, p in zip(ids, new):
            self.first_uv[int(i)] = p.astype(np.float64)
            self.first_frame[int(i)] = self.t
        self.pts = np.vstack([self.pts, new])
        self.ids = np.concatenate([self.ids, ids])

    def _pose_of(self, t: int) -> np.ndarray:
        return self.poses[t]

    def step(self, gray: np.ndarray, mask_boxes: list[np.ndarray]) -> None:
        self.t += 1
        mask = self._mask(mask_boxes)
        if self.prev is None:
            self.poses.append(np.eye(4))
            self.tracked.append(True)
            self.prev = gray
            self._replenish(gray, mask)
            self.frame_obs.append((self.ids.copy(), self.pts.astype(np.float64)))
            return
        # track prev -> cur with a forward-backward check
        if len(self.pts):
            p1, st, _ = cv2.calcOpticalFlowPyrLK(self.prev, gray, self.pts, None, winSize=(21, 21), maxLevel=3)
            p0r, st2, _ = cv2.calcOpticalFlowPyrLK(gray, self.prev, p1, None, winSize=(21, 21), maxLevel=3)
            fb = np.linalg.norm(p0r - self.pts, axis=1)
            w, h = self.size
            ok = (st.ravel() == 1) & (st2.ravel() == 1) & (fb < self.fb_thresh_px)
            ok &= (p1[:, 0] >= 0) & (p1[:, 0] < w) & (p1[:, 1] >= 0) & (p1[:, 1] < h)
            pi = np.clip(p1.astype(int), 0, [w - 1, h - 1])
            ok &= mask[pi[:, 1], pi[:, 0]] > 0
            prev_pts, self.pts, self.ids = self.pts[ok], p1[ok], self.ids[ok]
        else:
            prev_pts = self.pts
        pose = self._estimate(prev_pts)
        self.poses.append(pose)
        self.frame_obs.append((self.ids.copy(), self.pts.astype(np.float64)))
        if self.initialized:
            self._triangulate()
        self._replenish(gray, mask)
        self.prev = gray

    def _estimate(self, prev_pts: np.ndarray) -> np.ndarray:
        prev_pose = self.poses[-1]
        if self.initialized:
            have = np.array([int(i) in self.X for i in self.ids], dtype=bool)
            if have.sum() >= self.min_pnp_points:
                obj = np.array([self.X[int(i)] for i in self.ids[have]])
                img = self.pts[have].astype(np.float64)
                T_c_w = invert_transform(prev_pose)
                rv, _ = cv2.Rodrigues(T_c_w[:3, :3])
                tv = T_c_w[:3, 3].reshape(3, 1).copy()
                ok, rv, tv, inl = cv2.solvePnPRansac(obj, img, self.K, None, rvec=rv, tvec=tv,
                                                     useExtrinsicGuess=True, reprojectionError=2.0,
                                                     iterationsCount=100, flags=cv2.SOLVEPNP_ITERATIVE)
                if ok and inl is not None and len(inl) >= self.min_pnp_points:
                    inl = inl.ravel()
                    rv, tv = cv2.solvePnPRefineLM(obj[inl], img[inl], self.K, None, rv, tv)
                    # drop map points that disagree (moving objects)
                    bad = np.setdiff1d(np.arange(len(obj)), inl)
                    for i in self.ids[have][bad]:
                        self.X.pop(int(i), None)
                    R, _ = cv2.Rodrigues(rv)
                    self.tracked.append(True)
                    return invert_transform(make_transform(R, tv.ravel()))
        # rotation-only update from the previous frame
        R_rel = np.eye(3)
        if len(self.pts) >= 8:
            a = _bearings(prev_pts.astype(np.float64), self.Kinv)
            b = _bearings(self.pts.astype(np.float64), self.Kinv)
            R_rel, _ = rotation_ransac(a, b, rng=self.rng)  # b ~ R a : cur_from_prev
        pose = prev_pose.copy()
        pose[:3, :3] = prev_pose[:3, :3] @ R_rel.T
        self.tracked.append(False)
        if not self.initialized:
            pose = self._try_init(pose)
        return pose

    def _try_init(self, pose: np.ndarray) -> np.ndarray:
        """Essential matrix between a track's first frame and now, once parallax is enough."""
        if len(self.ids) < self.min_init_points:
            return pose
        ff = np.array([self.first_frame[int(i)] for i in self.ids])
        ref = int(np.bincount(ff).argmax())
        sel = ff == ref
        if sel.sum() < self.min_init_points:
            return pose
        p0 = np.array([self.first_uv[int(i)] for i in self.ids[sel]])
        p1 = self.pts[sel].astype(np.float64)
        T_w_ref = self.poses[ref]
        R_ref_cur = T_w_ref[:3, :3].T @ pose[:3, :3]
        a = _bearings(p0, self.Kinv)
        b = _bearings(p1, self.Kinv) @ R_ref_cur.T  # current rays rotated into the ref frame
        par = np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1, 1)))
        if np.median(par) < self.init_parallax_deg:
            return pose
        E, inl = cv2.findEssentialMat(p0, p1, self.K, method=cv2.RANSAC, prob=0.999, threshold=1.0)
        if E is None or E.shape != (3, 3):
            return pose
        n, R, tvec, inl2 = cv2.recoverPose(E, p0, p1, self.K, mask=inl.copy())
        if n < self.min_init_points:
            return pose
        T_cur_ref = make_transform(R, tvec.ravel())  # unit baseline
        T_w_cur = T_w_ref @ invert_transform(T_cur_ref)
        P0 = self.K @ np.eye(4)[:3]
        P1 = self.K @ T_cur_ref[:3]
        Xh = cv2.triangulatePoints(P0, P1, p0.T, p1.T)
        X_ref = (Xh[:3] / Xh[3]).T
        good = self._check_points(X_ref, T_cur_ref, p0, p1) & (inl2.ravel() > 0)
        if good.sum() < self.min_init_points:
            return pose
        X_w = X_ref @ T_w_ref[:3, :3].T + T_w_ref[:3, 3]
        for i, X in zip(self.ids[sel][good], X_w[good]):
            self.X[int(i)] = X
        self.initialized = True
        # re-pose the frames between ref and now against the new map
        cur = len(self.poses)  # index this pose will get
        for t in range(ref + 1, cur):
            self.poses[t] = self._repnp(t, self.poses[t])
        self.tracked[-1] = True
        return T_w_cur

    def _check_points(self, X_ref, T_cur_ref, p0, p1, max_err=2.0) -> np.ndarray:
        z0 = X_ref[:, 2]
        Xc = X_ref @ T_cur_ref[:3, :3].T + T_cur_ref[:3, 3]
        z1 = Xc[:, 2]
        ok = (z0 > 0) & (z1 > 0) & np.all(np.isfinite(X_ref), axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            u0 = X_ref[:, :2] / z0[:, None] * [self.K[0, 0], self.K[1, 1]] + self.K[:2, 2]
            u1 = Xc[:, :2] / z1[:, None] * [self.K[0, 0], self.K[1, 1]] + self.K[:2, 2]
        e = np.maximum(np.linalg.norm(u0 - p0, axis=1), np.linalg.norm(u1 - p1, axis=1))
        ok &= e < max_err
        # parallax of the point
        c1 = -T_cur_ref[:3, :3].T @ T_cur_ref[:3, 3]
        r0 = X_ref / np.linalg.norm(X_ref, axis=1, keepdims=True)
        r1 = X_ref - c1
        r1 /= np.linalg.norm(r1, axis=1, keepdims=True)
        par = np.degrees(np.arccos(np.clip(np.sum(r0 * r1, axis=1), -1, 1)))
        return ok & (par > 0.5 * self.tri_parallax_deg)

    def _repnp(self, t: int, guess: np.ndarray) -> np.ndarray:
        ids, uv = self.frame_obs[t]
        have = np.array([int(i) in self.X for i in ids], dtype=bool)
        if have.sum() < self.min_pnp_points:
            return guess
        obj = np.array([self.X[int(i)] for i in ids[have]])
        T_c_w = invert_transform(guess)
        rv, _ = cv2.Rodrigues(T_c_w[:3, :3])
        tv = T_c_w[:3, 3].reshape(3, 1).copy()
        ok, rv, tv, inl = cv2.solvePnPRansac(obj, uv[have], self.K, None, rvec=rv, tvec=tv, useExtrinsicGuess=True,
                                             reprojectionError=2.0, iterationsCount=100)
        if not ok or inl is None or len(inl) < self.min_pnp_points:
            return guess
        self.tracked[t] = True
        R, _ = cv2.Rodrigues(rv)
        return invert_transform(make_transform(R, tv.ravel()))

    def _triangulate(self) -> None:
        """New map points from tracks seen long enough ago with enough parallax."""
        cand = [k for k, i in enumerate(self.ids) if int(i) not in self.X and self.first_frame[int(i)] < self.t]
        if not cand:
            return
        cand = np.array(cand)
        T_w_cur = self.poses[-1]
        T_cur_w = invert_transform(T_w_cur)
        by_ref: dict[int, list[int]] = {}
        for k in cand:
            by_ref.setdefault(self.first_frame[int(self.ids[k])], []).append(int(k))
        for ref, ks in by_ref.items():
            if not self.tracked[ref]:
                continue
            T_w_ref = self.poses[ref]
            T_cur_ref = T_cur_w @ T_w_ref
            base = np.linalg.norm(T_cur_ref[:3, 3])
            if base < 1e-9:
                continue
            ks = np.array(ks)
            p0 = np.array([self.first_uv[int(self.ids[k])] for k in ks])
            p1 = self.pts[ks].astype(np.float64)
            a = _bearings(p0, self.Kinv)
            b = _bearings(p1, self.Kinv) @ T_cur_ref[:3, :3]  # rotate into ref: R^T b ; (b @ R) = (R^T b^T)^T
            par = np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1, 1)))
            sel = par > self.tri_parallax_deg
            if not sel.any():
                continue
            P0 = self.K @ np.eye(4)[:3]
            P1 = self.K @ T_cur_ref[:3]
            Xh = cv2.triangulatePoints(P0, P1, p0[sel].T, p1[sel].T)
            X_ref = (Xh[:3] / Xh[3]).T
            good = self._check_points(X_ref, T_cur_ref, p0[sel], p1[sel])
            X_w = X_ref @ T_w_ref[:3, :3].T + T_w_ref[:3, 3]
            for k, X in zip(ks[sel][good], X_w[good]):
                self.X[int(self.ids[k])] = X

    def finish(self) -> Trajectory:
        poses = np.array(self.poses) if self.poses else np.zeros((0, 4, 4))
        fr, uv, dep = [], [], []
        for t, (ids, pts) in enumerate(self.frame_obs):
            if not self.tracked[t]:
                continue
            have = np.array([int(i) in self.X for i in ids], dtype=bool)
            if not have.any():
                continue
            Xw = np.array([self.X[int(i)] for i in ids[have]])
            T_c_w = invert_transform(poses[t])
            z = (Xw @ T_c_w[:3, :3].T + T_c_w[:3, 3])[:, 2]
            pos = z > 0
            fr.append(np.full(pos.sum(), t))
            uv.append(pts[have][pos])
            dep.append(z[pos])
        cat = (lambda xs, shape: np.concatenate(xs) if xs else np.zeros(shape))
        return Trajectory(poses, np.array(self.tracked, dtype=bool), self.initialized,
                          cat(fr, (0,)).astype(np.int64), cat(uv, (0, 2)), cat(dep, (0,)))


@dataclass
class DPVOTracker:
    """Slot for DPVO (up-to-scale poses + keyframe depth) from a local checkpoint (``dpvo.pth``)."""

    checkpoint: str
    device: str = "cuda"
    name: str = "dpvo"

    def __post_init__(self) -> None:
        if not os.path.isfile(self.checkpoint):
            raise FileNotFoundError(f"DPVO checkpoint not found at {self.checkpoint!r}")
        try:
            import dpvo  # type: ignore[import-not-found]  # noqa: F401
        except ImportError as e:
            raise ImportError("the DPVO back-end needs the 'dpvo' package built with CUDA") from e

    def reset(self, K, size) -> None:  # pragma: no cover - needs CUDA + weights
        raise NotImplementedError("DPVO inference is wired by users who have its weights")

    def step(self, gray, mask_boxes) -> None:  # pragma: no cover
        raise NotImplementedError

    def finish(self) -> Trajectory:  # pragma: no cover
        raise NotImplementedError


# ----------------------------------------------------------------------------- metric depth and scale
class MetricDepth(Protocol):
    name: str

    def depth_at(self, frame: int, uv: np.ndarray) -> np.ndarray:
        """Metric depth (m) at pixels ``uv`` (N, 2) of ``frame``; NaN where it has none."""
        ...


@dataclass
class HandAnchorDepth:
    """Metric depth anchored on the hands' metric size (the CPU default).

    A hand's camera-frame keypoints are metric (PnP of a hand model of average size), and in
    egocentric manipulation the background right around a hand is the surface or object it works
    on, at about the hand's depth. So background pixels in a ring around each hand box (outside
    the box, within ``ring`` box sizes of it) get the median depth of that hand's keypoints. The
    median in the scale equation absorbs the ring's spread in front of and behind the hand.
    """

    boxes: list[list[np.ndarray]]  # per frame, per valid hand: normalised box
    hand_depth: list[list[float]]  # per frame, per box: median keypoint depth (m)
    size: tuple[int, int]  # work (w, h)
    ring: float = 0.5
    name: str = "hand-anchor"

    def depth_at(self, frame: int, uv: np.ndarray) -> np.ndarray:
        out = np.full(len(uv), np.nan)
        if frame >= len(self.boxes):
            return out
        w, h = self.size
        u, v = uv[:, 0] / w, uv[:, 1] / h
        for b, d in zip(self.boxes[frame], self.hand_depth[frame]):
            x0, y0, x1, y1 = b
            bw, bh = x1 - x0, y1 - y0
            inner = (u >= x0) & (u <= x1) & (v >= y0) & (v <= y1)
            outer = (u >= x0 - self.ring * bw) & (u <= x1 + self.ring * bw) & (v >= y0 - self.ring * bh) & (v <= y1 + self.ring * bh)
            sel = outer & ~inner & np.isnan(out)
            out[sel] = d
        return out


@dataclass
class NativeDepth:
    """A dataset's own metric depth maps (T, H, W) in metres, resampled to the work resolution."""

    depth: np.ndarray
    size: tuple[int, int]
    name: str = "native"

    def depth_at(self, frame: int, uv: np.ndarray) -> np.ndarray:
        D = self.depth[frame]
        sx, sy = D.shape[1] / self.size[0], D.shape[0] / self.size[1]
        x = np.clip((uv[:, 0] * sx).astype(int), 0, D.shape[1] - 1)
        y = np.clip((uv[:, 1] * sy).astype(int), 0, D.shape[0] - 1)
        d = D[y, x].astype(np.float64)
        d[~(d > 0)] = np.nan
        return d


@dataclass
class Any4DDepth:
    """Slot for Any4D metric depth from a local checkpoint (the paper's metric source)."""

    checkpoint: str
    device: str = "cuda"
    name: str = "any4d"

    def __post_init__(self) -> None:
        if not os.path.exists(self.checkpoint):
            raise FileNotFoundError(f"Any4D checkpoint not found at {self.checkpoint!r}")
        try:
            import any4d  # type: ignore[import-not-found]  # noqa: F401
        except ImportError as e:
            raise ImportError("the Any4D back-end needs the 'any4d' package") from e

    def depth_at(self, frame: int, uv: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError("Any4D inference is wired by users who have its weights")


def metric_scale(traj: Trajectory, depth: MetricDepth) -> tuple[float, int]:
    """The paper's s = median over background pixels of metric depth / tracked depth."""
    if not traj.initialized or len(traj.obs_depth) == 0:
        return 1.0, 0
    ratios = []
    for t in np.unique(traj.obs_frame):
        sel = traj.obs_frame == t
        d = depth.depth_at(int(t), traj.obs_uv[sel])
        r = d / traj.obs_depth[sel]
        ratios.append(r[np.isfinite(r) & (r > 0)])
    r = np.concatenate(ratios) if ratios else np.zeros(0)
    if len(r) == 0:
        return 1.0, 0
    return float(np.median(r)), int(len(r))


# ----------------------------------------------------------------------------- world hands and states
def interpolate_gaps(kp: np.ndarray, valid: np.ndarray, max_gap: int) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of keypoints over gaps of at most ``max_gap`` frames; hold at the ends."""
    kp = kp.copy()
    filled = valid.copy()
    T = len(valid)
    for j in range(valid.shape[1]):
        idx = np.flatnonzero(valid[:, j])
        if len(idx) == 0:
            continue
        for a, b in zip(idx[:-1], idx[1:]):
            if 1 < b - a <= max_gap + 1:
                w = (np.arange(a + 1, b) - a) / (b - a)
                kp[a + 1:b, j] = kp[a, j] * (1 - w)[:, None, None] + kp[b, j] * w[:, None, None]
                filled[a + 1:b, j] = True
        # hold the first/last seen pose at the ends (marked not filled if beyond the gap)
        first, last = idx[0], idx[-1]
        kp[:first, j] = kp[first, j]
        kp[last + 1:, j] = kp[last, j]
        filled[max(0, first - max_gap):first, j] = True
        filled[last + 1:last + 1 + max_gap, j] = True
        # long interior gaps: hold the previous pose
        for t in range(T):
            if not np.isfinite(kp[t, j]).all():
                kp[t, j] = kp[t - 1, j]
    return kp, filled


def smooth(kp: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average along time (edge-padded): MediaPipe depth jitters frame to frame."""
    if window <= 1 or len(kp) < 2:
        return kp
    r = window // 2
    pad = np.concatenate([np.repeat(kp[:1], r, 0), kp, np.repeat(kp[-1:], r, 0)])
    c = np.cumsum(np.concatenate([np.zeros_like(kp[:1]), pad]), axis=0)
    return (c[window:] - c[:-window]) / window


def states_from_world_keypoints(kp_w: np.ndarray) -> np.ndarray:
    """(T, 2, 21, 3) world keypoints -> (T, 48) states (wrist pose in world, tips in wrist frame)."""
    T = len(kp_w)
    S = np.zeros((T, STATE_DIM))
    for t in range(T):
        parts = []
        for j, side in enumerate(SIDES):
            try:
                Tw = wrist_frame_from_landmarks(kp_w[t, j], side)
            except ValueError:
                Tw = make_transform(np.eye(3), kp_w[t, j, 0])
            tips = (kp_w[t, j, list(FINGERTIPS)] - Tw[:3, 3]) @ Tw[:3, :3]
            parts.append((Tw, tips))
        S[t] = state_vector(parts[0][0], parts[0][1], parts[1][0], parts[1][1])
    return S


def actions_from_states(states: np.ndarray) -> np.ndarray:
    """Absolute next-state targets (T, 48); the last frame repeats. Chunks are made by the loader."""
    return np.concatenate([states[1:], states[-1:]], axis=0)


@dataclass
class MotionResult:
    T_c_w: np.ndarray  # (T, 4, 4) metric, world = first frame's camera
    kp_cam: np.ndarray  # (T, 2, 21, 3)
    kp_world: np.ndarray  # (T, 2, 21, 3)
    state: np.ndarray  # (T, 48)
    action: np.ndarray  # (T, 48)
    hand_valid: np.ndarray  # (T, 2) detected (not interpolated)
    hand_filled: np.ndarray  # (T, 2) detected or interpolated over a short gap
    scale: float
    scale_points: int
    stats: dict


def estimate_world_motion(hands: CameraHands, traj: Trajectory, depth: MetricDepth | None,
                          max_gap: int = 15, smooth_window: int = 5) -> MotionResult:
    """Scale the trajectory, put hands in world space and build the 48-D states and actions."""
    s, n = metric_scale(traj, depth) if depth is not None else (1.0, 0)
    T_w_c = traj.T_w_c.copy()
    T_w_c[:, :3, 3] *= s
    T_c_w = invert_transform(T_w_c)
    kp_cam, filled = interpolate_gaps(hands.kp, hands.valid, max_gap)
    kp_cam = smooth(kp_cam, smooth_window)
    kp_w = np.stack([world_from_camera_points(T_c_w[t], kp_cam[t].reshape(-1, 3)).reshape(2, 21, 3)
                     for t in range(len(kp_cam))]) if len(kp_cam) else kp_cam
    states = states_from_world_keypoints(kp_w) if len(kp_w) else np.zeros((0, STATE_DIM))
    stats = {
        "scale": s, "scale_points": n, "vo_initialized": bool(traj.initialized),
        "vo_tracked_frac": float(traj.tracked.mean()) if len(traj.tracked) else 0.0,
        "hand_detected_frac": hands.valid.mean(axis=0).tolist() if len(hands.valid) else [0.0, 0.0],
        "pnp_reproj_px_median": float(np.nanmedian(hands.reproj_px)) if np.isfinite(hands.reproj_px).any() else None,
    }
    return MotionResult(T_c_w, kp_cam, kp_w, states, actions_from_states(states), hands.valid.copy(), filled, s, n, stats)


def hand_anchor_from(dets: list[list[HandDetection]], hands: CameraHands, size: tuple[int, int],
                     ring: float = 0.5) -> HandAnchorDepth:
    boxes, depths = [], []
    for t, ds in enumerate(dets):
        b, d = [], []
        for det in ds:
            if det.side is None:
                continue
            j = SIDES.index(det.side)
            if hands.valid[t, j]:
                b.append(np.clip(det.box, 0, 1))
                d.append(float(np.median(hands.kp[t, j, :, 2])))
        boxes.append(b)
        depths.append(d)
    return HandAnchorDepth(boxes, depths, size, ring)
