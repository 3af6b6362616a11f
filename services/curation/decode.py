"""Video decoding with a background thread, so decoding overlaps with the gates and estimators.

OpenCV's decoder releases the GIL while it decodes, so one reader thread plus a bounded queue lets
the consumer (MediaPipe, LK, PnP, also GIL-releasing native code) run while the next frames decode.
Frames are downscaled once to a *work resolution* (longer side ``work_long_side``); every stage
after this sees only work-resolution pixels, and intrinsics are scaled to match.
"""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np


class VideoError(RuntimeError):
    """A clip that cannot be decoded at all (missing, unreadable, zero frames)."""


@dataclass(frozen=True)
class VideoInfo:
    path: str
    width: int  # native resolution
    height: int
    fps: float
    n_frames_header: int  # what the container claims; truncated files decode fewer
    work_width: int
    work_height: int

    @property
    def scale(self) -> float:
        """work pixels per native pixel."""
        return self.work_width / self.width


@dataclass
class Frame:
    index: int
    t_ns: int
    bgr: np.ndarray  # (H, W, 3) uint8 at work resolution


def work_size(width: int, height: int, long_side: int | None) -> tuple[int, int]:
    """Work resolution: never upscale; keep the aspect ratio; even sizes for video encoders."""
    if not long_side or max(width, height) <= long_side:
        return width, height
    s = long_side / max(width, height)
    return max(2, int(round(width * s / 2)) * 2), max(2, int(round(height * s / 2)) * 2)


class FrameSource(Protocol):
    """Anything that yields work-resolution frames in order (a file, a camera, a test array)."""

    info: VideoInfo

    def __iter__(self) -> Iterator[Frame]: ...


def probe(path: str, work_long_side: int | None = 960) -> VideoInfo:
    if not os.path.isfile(path):
        raise VideoError(f"no such file: {path}")
    cap = cv2.VideoCapture(path)
    try:
        if not cap.isOpened():
            raise VideoError(f"unreadable video (container not recognised): {path}")
        w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = float(cap.get(cv2.CAP_PROP_FPS)) or 30.0
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        if w <= 0 or h <= 0:
            raise VideoError(f"video has no picture size: {path}")
    finally:
        cap.release()
    if not np.isfinite(fps) or fps <= 0 or fps > 1000:
        fps = 30.0
    ww, wh = work_size(w, h, work_long_side)
    return VideoInfo(path, w, h, fps, max(n, 0), ww, wh)


_END = object()


class VideoReader:
    """Iterate work-resolution frames of a file; decoding runs ahead in a thread (``prefetch`` frames).

    Truncated files end early without raising (``decoded`` tells how many came out); a file that
    yields no frame at all raises :class:`VideoError` on iteration.
    """

    def __init__(self, path: str, work_long_side: int | None = 960, prefetch: int = 16,
                 max_frames: int | None = None, start_frame: int = 0) -> None:
        self.info = probe(path, work_long_side)
        self.prefetch = prefetch
        self.max_frames = max_frames
        self.start_frame = max(0, int(start_frame))
        self.decoded = 0
        self.error: str | None = None

    def _run(self, q: queue.Queue, stop: threading.Event) -> None:
        cap = cv2.VideoCapture(self.info.path)
        size = (self.info.work_width, self.info.work_height)
        resize = size != (self.info.width, self.info.height)
        i = 0
        if self.start_frame:
            # a work unit in the middle of a long video; frame indices stay relative to the unit,
            # timestamps count from the start of the video
            cap.set(cv2.CAP_PROP_POS_FRAMES, self.start_frame)
        try:
            while not stop.is_set():
                if self.max_frames is not None and i >= self.max_frames:
                    break
                ok, img = cap.read()
                if not ok or img is None:
                    break
                if resize:
                    img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
                t_ns = int(round((self.start_frame + i) * 1e9 / self.info.fps))
                while not stop.is_set():
                    try:
                        q.put(Frame(i, t_ns, img), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                i += 1
        except Exception as e:  # decoder errors end the clip; the reason is kept
            self.error = f"decode error after {i} frames: {e}"
        finally:
            cap.release()
            while True:
                try:
                    q.put(_END, timeout=0.1)
                    break
                except queue.Full:
                    if stop.is_set():
                        break

    def __iter__(self) -> Iterator[Frame]:
        q: queue.Queue = queue.Queue(maxsize=self.prefetch)
        stop = threading.Event()
        th = threading.Thread(target=self._run, args=(q, stop), daemon=True, name="decode")
        th.start()
        try:
            while True:
                item = q.get()
                if item is _END:
                    break
                self.decoded += 1
                yield item
        finally:
            stop.set()
            th.join(timeout=5)
        if self.decoded == 0:
            raise VideoError(self.error or f"no decodable frames: {self.info.path}")


class ArraySource:
    """Frames from memory (tests, the EgoDex importer's re-use of decoded frames)."""

    def __init__(self, frames: list[np.ndarray], fps: float = 30.0, path: str = "<memory>") -> None:
        if not frames:
            raise VideoError("zero-length clip")
        h, w = frames[0].shape[:2]
        self.info = VideoInfo(path, w, h, fps, len(frames), w, h)
        self._frames = frames
        self.decoded = 0
        self.error = None

    def __iter__(self) -> Iterator[Frame]:
        for i, f in enumerate(self._frames):
            self.decoded += 1
            yield Frame(i, int(round(i * 1e9 / self.info.fps)), f)


def decode_all(path: str, work_long_side: int | None = 960, max_frames: int | None = None) -> list[np.ndarray]:
    """Plain decode + resize (the benchmark's reference and small tools)."""
    return [f.bgr for f in VideoReader(path, work_long_side, max_frames=max_frames)]
