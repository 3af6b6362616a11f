"""EgoSmith on one clip: decode -> pre-filter -> 4D motion -> labelling -> post-filter -> episodes.

One streaming pass over the video does everything that needs pixels: the camera gate (LK), hand
detection (batched), the visual odometry (hand boxes masked) and a small JPEG copy of each frame
for storage and labelling; decoding runs ahead in its own thread. Segments are cut after the
pass; each becomes an episode candidate, which the per-clip post-filter checks. Dataset-wise
checks (IQR) run in :func:`finalize`, over all clips of a job, before the final shards are written.

Natively annotated sources (EgoDex: ``clip.mp4`` beside ``clip.hdf5``) skip the detector and the
whole 4D motion stage: the hand gate uses boxes of the projected native joints.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from collections import Counter
from dataclasses import dataclass, field

import cv2
import numpy as np

from shared.geometry import invert_transform
from services.curation import episode_format as ef
from services.curation.decode import VideoError, VideoReader
from services.curation.hands import HandDetection, HandDetector, SideTracker, box_from_landmarks, make_detector
from services.curation.labelling import LabelClient, LabelConfig, LabelResult, fallback_label, pick_frames
from services.curation.motion import (CameraHands, LKVisualOdometry, MediaPipePnPHands, actions_from_states,
                                      default_intrinsics, estimate_world_motion, hand_anchor_from, scale_intrinsics,
                                      states_from_world_keypoints)
from services.curation.postfilter import (PostFilterConfig, camera_stats, canonical_windows, chunk_limit_reasons,
                                          dataset_outliers, frame_level_reasons)
from services.curation.prefilter import CameraGate, PrefilterConfig, Segment, hand_gate, segments_from_valid

PIPELINE_VERSION = "egosmith-cpu-0.1"


class Aborted(RuntimeError):
    """The caller's progress callback asked to stop (a cancelled job, a lost lease)."""
STAGES = ("decode", "prefilter", "motion", "label", "postfilter", "write")


@dataclass
class PipelineConfig:
    dataset: str = "default"
    work_long_side: int = 960
    rgb_long_side: int = 480
    jpeg_quality: int = 90
    detector: str = "mediapipe"
    detector_weights: str | None = None
    batch_size: int = 8
    prefilter: PrefilterConfig = field(default_factory=PrefilterConfig)
    postfilter: PostFilterConfig = field(default_factory=PostFilterConfig)
    hfov_deg: float = 90.0  # intrinsics guess when a clip has none
    K: list | None = None  # 3x3 at native resolution, overrides the guess
    max_gap: int = 15
    smooth_window: int = 5
    label: LabelConfig | None = None
    instructions: list[str] | None = None  # job-given, used when no endpoint is configured
    use_native: bool = True
    max_frames: int | None = None  # frames of one work unit (None: to the end)
    start_frame: int = 0  # where the unit starts in the video (long videos are split into units)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        if d.get("label"):
            d["label"].pop("api_key", None)
        return d


@dataclass
class StageStats:
    kept: int = 0
    dropped: Counter = field(default_factory=Counter)
    frames_in: int = 0
    frames_out: int = 0
    seconds: float = 0.0

    def as_dict(self) -> dict:
        return {"kept": self.kept, "dropped": dict(self.dropped), "frames_in": self.frames_in,
                "frames_out": self.frames_out, "seconds": round(self.seconds, 4),
                "fps": round(self.frames_in / self.seconds, 2) if self.seconds > 0 else None}


@dataclass
class Report:
    stages: dict[str, StageStats] = field(default_factory=lambda: {s: StageStats() for s in STAGES})
    drops: list[dict] = field(default_factory=list)
    clips: list[dict] = field(default_factory=list)
    seconds_in: float = 0.0
    seconds_out: float = 0.0
    wall_s: float = 0.0

    def drop(self, stage: str, clip: str, reason: str, segment: str | None = None, frames: int = 0) -> None:
        self.stages[stage].dropped[reason.split(":")[0] if stage == "postfilter" else reason] += 1
        self.drops.append({"stage": stage, "clip": clip, "segment": segment, "reason": reason, "frames": frames})

    def merge(self, other: "Report") -> None:
        for s in STAGES:
            a, b = self.stages[s], other.stages[s]
            a.kept += b.kept
            a.dropped.update(b.dropped)
            a.frames_in += b.frames_in
            a.frames_out += b.frames_out
            a.seconds += b.seconds
        self.drops += other.drops
        self.clips += other.clips
        self.seconds_in += other.seconds_in
        self.seconds_out += other.seconds_out
        self.wall_s += other.wall_s

    def as_dict(self) -> dict:
        return {"stages": {k: v.as_dict() for k, v in self.stages.items()}, "drops": self.drops, "clips": self.clips,
                "hours_in": self.seconds_in / 3600, "hours_out": self.seconds_out / 3600, "wall_s": round(self.wall_s, 3),
                "fps_end_to_end": round(self.stages["decode"].frames_in / self.wall_s, 2) if self.wall_s > 0 else None}

    @classmethod
    def from_dict(cls, d: dict) -> "Report":
        r = cls()
        for k, v in d.get("stages", {}).items():
            r.stages[k] = StageStats(v["kept"], Counter(v["dropped"]), v["frames_in"], v["frames_out"], v["seconds"])
        r.drops, r.clips = list(d.get("drops", [])), list(d.get("clips", []))
        r.seconds_in, r.seconds_out = d.get("hours_in", 0) * 3600, d.get("hours_out", 0) * 3600
        r.wall_s = d.get("wall_s", 0.0)
        return r


@dataclass
class Components:
    """The swappable back-ends; defaults are the CPU ones."""

    detector: HandDetector | None = None
    hands: object = field(default_factory=MediaPipePnPHands)
    tracker_factory: object = LKVisualOdometry
    label_client: LabelClient | None = None


@dataclass
class Scan:
    """Everything the single pass over a clip's pixels produced."""

    n: int
    fps: float
    work_size: tuple[int, int]
    rgb_size: tuple[int, int]
    cam_ok: np.ndarray
    cam_frac: np.ndarray
    hand_ok: np.ndarray
    dets: list[list[HandDetection]]
    jpegs: list[bytes]
    traj: object | None
    timings: dict[str, float]
    decode_error: str | None = None


def file_sha256(path: str, limit: int | None = None) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
            if limit is not None and f.tell() >= limit:
                break
    return h.hexdigest()


def native_annotation_path(video: str) -> str | None:
    p = os.path.splitext(video)[0] + ".hdf5"
    return p if os.path.isfile(p) else None


# ----------------------------------------------------------------------------- the pass
def scan_clip(path: str, cfg: PipelineConfig, comps: Components, K_work: np.ndarray | None,
              native_boxes: list[list[HandDetection]] | None = None, progress=None) -> Scan:
    reader = VideoReader(path, cfg.work_long_side, max_frames=cfg.max_frames, start_frame=cfg.start_frame)
    info = reader.info
    wsize = (info.work_width, info.work_height)
    s = min(1.0, cfg.rgb_long_side / max(wsize)) if cfg.rgb_long_side else 1.0
    rsize = (max(2, int(round(wsize[0] * s / 2)) * 2), max(2, int(round(wsize[1] * s / 2)) * 2))
    gate = CameraGate(cfg.prefilter)
    det = comps.detector
    if native_boxes is None and det is not None:
        det.reset()
    sides = SideTracker()
    tracker = None
    if native_boxes is None and K_work is not None:
        tracker = comps.tracker_factory()
        tracker.reset(K_work, wsize)
    tm = Counter()
    left = max(0, info.n_frames_header - cfg.start_frame)
    total = min(left, cfg.max_frames) if cfg.max_frames else left
    cam_ok, cam_frac, hand_ok, dets, jpegs = [], [], [], [], []
    pending: list = []

    def flush() -> None:
        if not pending:
            return
        t0 = time.perf_counter()
        if native_boxes is not None:
            out = [native_boxes[f.index] if f.index < len(native_boxes) else [] for f, _ in pending]
        else:
            out = det.detect([cv2.cvtColor(f.bgr, cv2.COLOR_BGR2RGB) for f, _ in pending])
            out = [sides(d) for d in out]
        t1 = time.perf_counter()
        tm["detect"] += t1 - t0
        for (f, gray), d in zip(pending, out):
            hand_ok.append(hand_gate(d, cfg.prefilter).ok)
            dets.append(d)
            if tracker is not None:
                tracker.step(gray, [x.box for x in d])
        tm["vo"] += time.perf_counter() - t1
        pending.clear()
        if progress is not None and progress(len(dets), total) is False:
            raise Aborted("stopped by the caller")

    t_wait = time.perf_counter()
    try:
        for f in reader:
            t0 = time.perf_counter()
            tm["decode_wait"] += t0 - t_wait
            gray = cv2.cvtColor(f.bgr, cv2.COLOR_BGR2GRAY)
            r = gate(gray)
            cam_ok.append(r.ok)
            cam_frac.append(r.translation_frac)
            t1 = time.perf_counter()
            tm["camera_gate"] += t1 - t0
            small = cv2.resize(f.bgr, rsize, interpolation=cv2.INTER_AREA) if rsize != wsize else f.bgr
            jpegs.append(cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])[1].tobytes())
            tm["jpeg"] += time.perf_counter() - t1
            pending.append((f, gray))
            if len(pending) >= cfg.batch_size:
                flush()
            t_wait = time.perf_counter()
        flush()
    finally:
        if det is not None and hasattr(det, "close") and native_boxes is None:
            pass  # detector stays open for the next clip (reset() re-arms it)
    t0 = time.perf_counter()
    traj = tracker.finish() if tracker is not None else None
    tm["vo"] += time.perf_counter() - t0
    return Scan(len(cam_ok), info.fps, wsize, rsize, np.array(cam_ok, bool), np.array(cam_frac), np.array(hand_ok, bool),
                dets, jpegs, traj, dict(tm), reader.error)


# ----------------------------------------------------------------------------- native (EgoDex)
def native_hand_boxes(native: dict, work_size: tuple[int, int], K_work: np.ndarray, pad: float) -> list[list[HandDetection]]:
    """Boxes of the projected native joints, with the detector's padding; score = native confidence."""
    out = []
    w, h = work_size
    for t in range(len(native["T_c_w"])):
        dets = []
        Tc = native["T_c_w"][t]
        for j, side in enumerate(("left", "right")):
            pc = native["kp_world"][t, j] @ Tc[:3, :3].T + Tc[:3, 3]
            if np.any(pc[:, 2] <= 0.01):
                continue
            uv = pc[:, :2] / pc[:, 2:] * [K_work[0, 0], K_work[1, 1]] + K_work[:2, 2]
            box = box_from_landmarks(uv / [w, h], pad)
            if box[2] < 0 or box[0] > 1 or box[3] < 0 or box[1] > 1:
                continue  # entirely outside the image
            dets.append(HandDetection(box, float(native["confidence"][t, j]), side, uv))
        out.append(dets)
    return out


def reconstruct_video(path: str, cfg: PipelineConfig = PipelineConfig(), comps: Components | None = None,
                      K_native: np.ndarray | None = None):
    """4D motion of a whole clip from its pixels alone, no gating (the accuracy benchmark's path).

    Returns (MotionResult, Scan, K_work)."""
    from services.curation.decode import probe

    comps = comps or Components()
    info = probe(path, cfg.work_long_side)
    K_native = default_intrinsics(info.width, info.height, cfg.hfov_deg) if K_native is None else np.asarray(K_native)
    K_work = scale_intrinsics(K_native, info.work_width / info.width, info.work_height / info.height)
    if comps.detector is None:
        comps.detector = make_detector(cfg.detector, cfg.detector_weights)
    scan = scan_clip(path, cfg, comps, K_work)
    hands = comps.hands.reconstruct(scan.dets, K_work)
    anchor = hand_anchor_from(scan.dets, hands, scan.work_size)
    return estimate_world_motion(hands, scan.traj, anchor, cfg.max_gap, cfg.smooth_window), scan, K_work


# ----------------------------------------------------------------------------- one clip
@dataclass
class ClipResult:
    episodes: list[ef.Episode]
    candidates: list[dict]  # dataset-wise statistics per episode for finalize()
    report: Report
    scan: Scan | None = None  # the pass's per-frame results (diagnostics, re-gating with other thresholds)


def prefilter_segments(scan: Scan, cfg: PrefilterConfig, n_limit: int | None = None) -> tuple[np.ndarray, list[Segment]]:
    """Per-frame validity and segments from a scan, re-gating its detections with ``cfg``.

    Detections and LK fits do not depend on the thresholds, so another profile (a per-dataset
    area bound, say) re-runs in microseconds without touching the pixels again.
    """
    hand_ok = np.array([hand_gate(d, cfg).ok for d in scan.dets], bool)
    cam_ok = np.asarray(scan.cam_frac) <= cfg.max_translation_frac
    valid = cam_ok & hand_ok
    if n_limit is not None:
        valid = valid[:n_limit]
    return valid, segments_from_valid(valid, cfg.min_invalid_run, cfg.min_segment_frames)


def _rgb_from_jpegs(jpegs: list[bytes]) -> np.ndarray:
    return np.stack([cv2.cvtColor(cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
                     for b in jpegs])


def curate_clip(path: str, cfg: PipelineConfig = PipelineConfig(), comps: Components | None = None,
                clip_id: str | None = None, encode_rgb: bool = True, progress=None) -> ClipResult:
    """Run all stages on one clip. Never raises for bad input: the reason lands in the report.

    ``progress(frames_done, frames_total)`` is called after every detector batch; returning False
    raises :class:`Aborted` (the one exception this function lets through).
    """
    t_start = time.perf_counter()
    comps = comps or Components()
    rep = Report()
    clip_id = clip_id or ef.make_key(os.path.splitext(os.path.basename(path))[0])
    if cfg.start_frame:
        clip_id = ef.make_key(clip_id, f"f{cfg.start_frame:07d}")  # units of one long video stay distinct
    clip_rec: dict = {"clip": clip_id, "path": path, "verdict": "rejected", "segments": []}
    rep.clips.append(clip_rec)
    try:
        from services.curation.decode import probe

        info = probe(path, cfg.work_long_side)
    except VideoError as e:
        rep.drop("decode", clip_id, f"unreadable: {e}")
        clip_rec["reason"] = str(e)
        rep.wall_s = time.perf_counter() - t_start
        return ClipResult([], [], rep)
    sx = info.work_width / info.width
    native = None
    npath = native_annotation_path(path) if cfg.use_native else None
    if npath:
        from services.curation.egodex import load_egodex

        try:
            native = load_egodex(npath)
            a0 = cfg.start_frame
            a1 = a0 + cfg.max_frames if cfg.max_frames else None
            for k in ("T_w_c", "T_c_w", "kp_world", "confidence"):
                native[k] = native[k][a0:a1]
        except Exception as e:  # a broken annotation file falls back to reconstruction
            clip_rec["native_error"] = f"{type(e).__name__}: {e}"
            native = None
    if native is not None:
        K_native = native["K"]
        sx = info.work_width / native["native_size"][0]
    elif cfg.K is not None:
        K_native = np.asarray(cfg.K, np.float64)
    else:
        K_native = default_intrinsics(info.width, info.height, cfg.hfov_deg)
    K_work = scale_intrinsics(K_native, sx, info.work_height / (info.height if native is None else native["native_size"][1]))
    if native is None and comps.detector is None:
        comps.detector = make_detector(cfg.detector, cfg.detector_weights)
    pad = getattr(comps.detector, "box_pad", 0.15)
    nboxes = native_hand_boxes(native, (info.work_width, info.work_height), K_work, pad) if native is not None else None
    try:
        scan = scan_clip(path, cfg, comps, K_work, nboxes, progress)
    except VideoError as e:
        rep.drop("decode", clip_id, f"no frames: {e}")
        clip_rec["reason"] = str(e)
        rep.wall_s = time.perf_counter() - t_start
        return ClipResult([], [], rep)
    n = scan.n
    rep.seconds_in = n / scan.fps
    st = rep.stages
    st["decode"].frames_in = st["decode"].frames_out = n
    st["decode"].kept = 1
    st["decode"].seconds = scan.timings.get("decode_wait", 0.0)
    if scan.decode_error:
        clip_rec["decode_error"] = scan.decode_error
    if info.n_frames_header and n < info.n_frames_header - 1:
        clip_rec["truncated"] = f"decoded {n} of {info.n_frames_header} frames"
    clip_rec.update(frames=n, fps=scan.fps, camera_gate_pass=float(scan.cam_ok.mean()) if n else 0.0,
                    hand_gate_pass=float(scan.hand_ok.mean()) if n else 0.0)

    # ---- pre-filter: segments
    valid, segs = prefilter_segments(scan, cfg.prefilter, len(native["T_c_w"]) if native is not None else None)
    st["prefilter"].frames_in = n
    st["prefilter"].seconds = scan.timings.get("camera_gate", 0.0) + scan.timings.get("detect", 0.0)
    if not segs:
        why = []
        if n and scan.cam_ok.mean() < 0.5:
            why.append("camera moved")
        if n and scan.hand_ok.mean() < 0.5:
            why.append("fewer than two valid hands")
        reason = "no segment passed the gates" + (f" ({', '.join(why)})" if why else "")
        rep.drop("prefilter", clip_id, reason, frames=n)
        clip_rec["reason"] = reason
        rep.wall_s = time.perf_counter() - t_start
        return ClipResult([], [], rep, scan)
    st["prefilter"].kept = len(segs)
    st["prefilter"].frames_out = sum(len(s) for s in segs)

    # ---- 4D motion for the whole clip, then sliced per segment
    t0 = time.perf_counter()
    if native is not None:
        T_c_w_all = native["T_c_w"]
        kp_w_all = native["kp_world"]
        hv_all = native["confidence"] > 0.5
        motion_stats = {"source": "native", "scale": 1.0}
    else:
        hands: CameraHands = comps.hands.reconstruct(scan.dets, K_work)
        anchor = hand_anchor_from(scan.dets, hands, scan.work_size)
        mres = estimate_world_motion(hands, scan.traj, anchor, cfg.max_gap, cfg.smooth_window)
        T_c_w_all, kp_w_all, hv_all = mres.T_c_w, mres.kp_world, mres.hand_valid
        motion_stats = {"source": "reconstructed", **mres.stats}
    st["motion"].seconds = time.perf_counter() - t0 + scan.timings.get("vo", 0.0)
    st["motion"].frames_in = st["prefilter"].frames_out
    K_rgb = scale_intrinsics(K_work, scan.rgb_size[0] / scan.work_size[0], scan.rgb_size[1] / scan.work_size[1])

    cands: list[tuple[Segment, str, dict]] = []
    for i, sg in enumerate(segs):
        key = ef.make_key(cfg.dataset, clip_id, f"s{i:03d}")
        sl = slice(sg.start, sg.stop)
        # world = the segment's first camera frame
        T_w_c0 = invert_transform(T_c_w_all[sg.start])
        T_c_w = T_c_w_all[sl] @ T_w_c0
        kp = np.einsum("ij,tkj->tki", T_c_w_all[sg.start][:3, :3], kp_w_all[sl].reshape(len(sg), -1, 3)) + T_c_w_all[sg.start][:3, 3]
        kp = kp.reshape(len(sg), 2, 21, 3)
        hv = hv_all[sl]
        if hv.sum(axis=0).min() == 0:
            rep.drop("motion", clip_id, "a hand was never reconstructed", key, len(sg))
            continue
        if native is None:
            state = states_from_world_keypoints(kp)
        else:
            state = states_from_world_keypoints(kp)
        if not np.all(np.isfinite(state)) or not np.all(np.isfinite(T_c_w)):
            rep.drop("motion", clip_id, "non-finite reconstruction", key, len(sg))
            continue
        cands.append((sg, key, {"T_c_w": T_c_w, "state": state, "hand_valid": hv}))
    st["motion"].kept = len(cands)
    st["motion"].frames_out = sum(len(c[0]) for c in cands)

    # ---- language labelling
    t0 = time.perf_counter()
    native_instr = None
    if native is not None:
        from services.curation.egodex import egodex_instructions

        native_instr = egodex_instructions(native["attrs"])
    labels: list[LabelResult]
    client = comps.label_client or (LabelClient(cfg.label) if cfg.label else None)
    if client is not None and cands:
        import asyncio

        clips = [[scan.jpegs[sg.start + k] for k in pick_frames(len(sg), client.cfg.n_frames)] for sg, _, _ in cands]
        labels = asyncio.run(client.alabel_many(clips))
    else:
        labels = [fallback_label(native_instr, cfg.instructions) for _ in cands]
    st["label"].seconds = time.perf_counter() - t0
    st["label"].frames_in = st["motion"].frames_out
    kept2 = []
    for (sg, key, d), lab in zip(cands, labels):
        if not lab.ok:
            rep.drop("label", clip_id, f"labelling failed: {lab.error}", key, len(sg))
        elif not lab.valid:
            rep.drop("label", clip_id, "VLM verdict Invalid (no active manipulation)", key, len(sg))
        else:
            kept2.append((sg, key, d, lab))
    st["label"].kept = len(kept2)
    st["label"].frames_out = sum(len(c[0]) for c in kept2)

    # ---- per-clip post-filter
    t0 = time.perf_counter()
    st["postfilter"].frames_in = st["label"].frames_out
    episodes, cand_stats = [], []
    for sg, key, d, lab in kept2:
        reasons = frame_level_reasons(d["T_c_w"], d["state"], d["hand_valid"], cfg.postfilter)
        lo, hi, sample = canonical_windows(d["T_c_w"], d["state"], scan.fps, cfg.postfilter)
        reasons += chunk_limit_reasons(lo, hi, cfg.postfilter)
        if reasons:
            for r in reasons:
                rep.drop("postfilter", clip_id, r, key, len(sg))
            continue
        cstats = camera_stats(d["T_c_w"])
        quality = {"prefilter": {"camera_gate_pass": float(scan.cam_ok[sg.start:sg.stop].mean()),
                                 "hand_gate_pass": float(scan.hand_ok[sg.start:sg.stop].mean()),
                                 "max_translation_frac": float(np.nanmax(np.where(np.isfinite(scan.cam_frac[sg.start:sg.stop]), scan.cam_frac[sg.start:sg.stop], np.nan)))},
                   "motion": motion_stats, "camera": cstats,
                   "hand_observed_frac": d["hand_valid"].mean(axis=0).tolist()}
        language = None
        if lab.source == "vlm":
            language = {f"level{i + 1}": s for i, s in enumerate(lab.instructions)}
        ep = ef.Episode(
            key=key, K=K_rgb, T_c_w=d["T_c_w"], state=d["state"], action=actions_from_states(d["state"]),
            hand_valid=d["hand_valid"], timestamps_ns=np.round((np.arange(sg.start, sg.stop) - sg.start) * 1e9 / scan.fps).astype(np.int64),
            fps=scan.fps, instructions=lab.instructions, instruction_source=lab.source, language=language,
            source={"dataset": cfg.dataset, "path": os.path.abspath(path), "clip": clip_id,
                    "frames": [cfg.start_frame + sg.start, cfg.start_frame + sg.stop], "unit_frames": [sg.start, sg.stop],
                    "native_annotations": npath if native is not None else None},
            provenance={"pipeline": PIPELINE_VERSION, "detector": "native" if native is not None else getattr(comps.detector, "name", "?"),
                        "hands": "native" if native is not None else getattr(comps.hands, "name", "?"),
                        "trajectory": "native" if native is not None else "lk-vo",
                        "metric_depth": "native" if native is not None else "hand-anchor",
                        "label_attempts": lab.attempts, "input_sha256": None, "config": cfg.to_json()},
            quality=quality, image_size=scan.rgb_size,
        )
        episodes.append(ep)
        cand_stats.append({"key": key, "dataset": cfg.dataset, "camera_stats": cstats, "canon_min": lo.tolist(),
                           "canon_max": hi.tolist(), "canon_sample": sample.astype(np.float32).tolist()})
        clip_rec["segments"].append([sg.start, sg.stop])
    st["postfilter"].seconds = time.perf_counter() - t0
    st["postfilter"].kept = len(episodes)
    st["postfilter"].frames_out = sum(len(e) for e in episodes)

    # ---- RGB for storage
    t0 = time.perf_counter()
    sha = file_sha256(path) if episodes else None
    for ep in episodes:
        a, b = ep.source["unit_frames"]
        ep.provenance["input_sha256"] = sha
        if encode_rgb:
            ep.rgb_mp4 = ef.encode_mp4(_rgb_from_jpegs(scan.jpegs[a:b]), scan.fps)
    st["write"].seconds = time.perf_counter() - t0 + scan.timings.get("jpeg", 0.0)
    st["write"].frames_in = st["postfilter"].frames_out
    st["write"].kept = len(episodes)
    st["write"].frames_out = st["postfilter"].frames_out
    rep.seconds_out = st["postfilter"].frames_out / scan.fps
    if episodes:
        clip_rec["verdict"] = "kept"
    else:
        clip_rec["reason"] = rep.drops[-1]["reason"] if rep.drops else "no episode"
    rep.wall_s = time.perf_counter() - t_start
    return ClipResult(episodes, cand_stats, rep, scan)


# ----------------------------------------------------------------------------- many clips, staging, finalize
def write_unit(result: ClipResult, staging_dir: str, unit_id: str) -> str:
    """Stage one work unit: a shard of candidates plus a sidecar of their statistics, both atomic."""
    os.makedirs(staging_dir, exist_ok=True)
    shard = os.path.join(staging_dir, f"{unit_id}.tar")
    ef.write_shard(shard, result.episodes)
    side = os.path.join(staging_dir, f"{unit_id}.json")
    tmp = side + ".tmp"
    with open(tmp, "w") as f:
        json.dump({"unit": unit_id, "candidates": result.candidates, "report": result.report.as_dict()}, f)
    os.replace(tmp, side)
    return shard


def finalize(staging_dir: str, out_dir: str, cfg: PipelineConfig = PipelineConfig(), shard_size: int = 64,
             prefix: str | None = None) -> dict:
    """Dataset-wise post-filter over every staged unit, then the final shards and report.json."""
    t0 = time.perf_counter()
    units = sorted(f[:-5] for f in os.listdir(staging_dir) if f.endswith(".json") and os.path.isfile(os.path.join(staging_dir, f[:-5] + ".tar")))
    rep = Report()
    cands = []
    for u in units:
        with open(os.path.join(staging_dir, u + ".json")) as f:
            side = json.load(f)
        rep.merge(Report.from_dict(side["report"]))
        cands += side["candidates"]
    drops, notes = dataset_outliers(cands, cfg.postfilter)
    os.makedirs(out_dir, exist_ok=True)
    prefix = prefix or ef.make_key(cfg.dataset)
    kept_frames = 0
    n_shard, written, w = 0, 0, None
    seen: set[str] = set()
    for u in units:
        for key, members in ef.iter_samples(os.path.join(staging_dir, u + ".tar")):
            if key in seen:
                continue  # a unit retried under another id cannot duplicate an episode
            seen.add(key)
            if key in drops:
                meta = json.loads(members["meta.json"])
                for r in drops[key]:
                    rep.drop("postfilter", meta["source"].get("clip", "?"), r, key, meta["num_frames"])
                rep.stages["postfilter"].kept -= 1
                rep.stages["postfilter"].frames_out -= meta["num_frames"]
                rep.stages["write"].kept -= 1
                rep.stages["write"].frames_out -= meta["num_frames"]
                rep.seconds_out -= meta["num_frames"] / meta["fps"]
                continue
            if w is None:
                w = ef.ShardWriter(os.path.join(out_dir, f"{prefix}-{n_shard:06d}.tar"))
            w.write_sample(key, members)
            written += 1
            kept_frames += json.loads(members["meta.json"])["num_frames"]
            if len(w.keys) >= shard_size:
                w.close()
                w, n_shard = None, n_shard + 1
    if w is not None:
        w.close()
    for c in rep.clips:
        c["segments_dropped_dataset_wise"] = [k for k in drops if k.startswith(ef.make_key(cfg.dataset, c["clip"]))]
    out = rep.as_dict()
    out.update(episodes=written, frames_out=kept_frames, dataset_notes=notes, finalize_s=time.perf_counter() - t0,
               shards=sorted(f for f in os.listdir(out_dir) if f.endswith(".tar")))
    tmp = os.path.join(out_dir, "report.json.tmp")
    with open(tmp, "w") as f:
        json.dump(out, f, indent=1, default=str)
    os.replace(tmp, os.path.join(out_dir, "report.json"))
    return out


def run_local(sources: list[str], out_dir: str, cfg: PipelineConfig = PipelineConfig(), comps: Components | None = None,
              progress=None) -> dict:
    """The CLI's path: every clip in this process, staged under out_dir/.staging, then finalized."""
    comps = comps or Components()
    staging = os.path.join(out_dir, ".staging")
    for i, src in enumerate(sources):
        clip_id = ef.make_key(os.path.splitext(os.path.basename(src))[0])
        res = curate_clip(src, cfg, comps, clip_id)
        write_unit(res, staging, f"unit-{i:06d}-{clip_id}")
        if progress is not None:
            progress(src, res)
    return finalize(staging, out_dir, cfg)
