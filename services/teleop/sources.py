"""Operator sources for the glove bridge: replays, a keyboard, and real devices through an adapter.

Every source has the operator interface the stack and the bridge use (``begin``, ``step(t, robot
wrists, robot hand joints) -> OperatorSignals``, ``on_engage``, ``finished``); the scripted
operator (:mod:`services.teleop.scripted.operator`) is one more.

Device adapter interface (real gloves and trackers)
---------------------------------------------------
A :class:`DeviceAdapter` turns whatever a vendor SDK delivers into :class:`DeviceReading` objects;
:class:`AdapterSource` keeps the latest reading per device and hands them to the bridge. The
loopback UDP adapter (:class:`UdpAdapter`) is both a stand-in and the wire format to target: one
JSON object per datagram, UTF-8, at most 2 KiB, sent to ``127.0.0.1:<port>``::

    {"v": 1, "type": "tracker", "side": "left", "t_ns": 123, "p": [x, y, z], "q": [w, x, y, z]}
    {"v": 1, "type": "glove",   "side": "right", "t_ns": 123, "angles": [a0, ..., a5]}
    {"v": 1, "type": "pedal",   "t_ns": 123, "pressed": true}

Poses are metres and unit quaternions in the tracker's own world frame (the relative mapping makes
that frame irrelevant); glove angles are radians in the RY-H2 joint order of ``shared.robot``
(thumb rotation, thumb flexion, index, middle, ring, little). A malformed datagram is dropped and
counted; it never reaches the bridge's output. The adapter binds loopback only.
"""

from __future__ import annotations

import json
import queue
import socket
import threading
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from services.controller.hand import GloveCalibration, GloveMapper
from services.teleop.scripted.motion import slerp
from services.teleop.scripted.operator import OperatorSignals
from shared.geometry import invert_transform, make_transform, matrix_to_quat, pose_to_transform, quat_to_matrix

SIDES = ("left", "right")
MAX_DATAGRAM = 2048


# ============================================================================ replay
@dataclass
class OperatorStream:
    """A recorded operator stream: times (s) and per-side tracker poses and glove angles."""

    t: np.ndarray  # (N,)
    tracker: dict[str, np.ndarray]  # side -> (N, 4, 4)
    glove: dict[str, np.ndarray]  # side -> (N, 6)
    pedal_t: np.ndarray  # times of pedal presses

    def save(self, path: str) -> None:
        np.savez_compressed(path, t=self.t, pedal_t=self.pedal_t,
                            **{f"tracker_{s}": self.tracker[s] for s in SIDES}, **{f"glove_{s}": self.glove[s] for s in SIDES})

    @classmethod
    def load(cls, path: str) -> "OperatorStream":
        z = np.load(path, allow_pickle=False)
        return cls(z["t"], {s: z[f"tracker_{s}"] for s in SIDES}, {s: z[f"glove_{s}"] for s in SIDES}, z["pedal_t"])

    @classmethod
    def from_human_episode(cls, ep: Any, glove: GloveCalibration | None = None) -> "OperatorStream":
        """A curated human episode's wrist and finger motion as an operator stream.

        Wrists: the camera-frame wrist poses (``T_c_w[t]`` applied to the world-frame state), so the
        robot reproduces the person's motion relative to where it starts. Fingers: the fingertips are
        retargeted to the robot hand (the controller's solver) and expressed as glove readings.
        """
        from services.controller.hand import HandRetargeter
        from shared.layout import change_frame, hand_pose

        rt = HandRetargeter()
        gm = GloveMapper(glove)
        T = len(ep.state)
        t = np.asarray(ep.timestamps_ns, dtype=np.float64) * 1e-9
        t = t - t[0] if len(t) else np.arange(T) / ep.fps
        tracker = {s: np.zeros((T, 4, 4)) for s in SIDES}
        gl = {s: np.zeros((T, 6)) for s in SIDES}
        q_prev = {s: None for s in SIDES}
        for k in range(T):
            cam = change_frame(ep.state[k], ep.T_c_w[k])
            for s in SIDES:
                Tw, tips = hand_pose(cam, s)
                tracker[s][k] = Tw
                q = rt.solve(s, tips, q_prev[s])
                q_prev[s] = q
                gl[s][k] = gm.to_glove(q)
        return cls(t, tracker, gl, np.zeros(0))


class ReplaySource:
    """Replays an :class:`OperatorStream` on the bridge's clock (interpolated to every tick)."""

    def __init__(self, stream: OperatorStream, *, glove_hz: float = 80.0, loop: bool = False) -> None:
        self.s = stream
        self.glove_period = 1.0 / glove_hz
        self.loop = loop
        self._t0: float | None = None
        self._next_glove = 0.0
        self._pedals = list(stream.pedal_t)
        self._done = False

    def begin(self, driving: bool) -> None:
        self._t0 = None
        self._done = False
        self._pedals = list(self.s.pedal_t)

    def on_engage(self, T_R_cam: dict[str, np.ndarray], T_H: dict[str, np.ndarray]) -> None:
        pass

    @property
    def finished(self) -> bool:
        return self._done

    def _interp(self, tau: float) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        t = self.s.t
        k = int(np.clip(np.searchsorted(t, tau) - 1, 0, len(t) - 2)) if len(t) > 1 else 0
        u = 0.0 if len(t) < 2 else float(np.clip((tau - t[k]) / max(t[k + 1] - t[k], 1e-9), 0.0, 1.0))
        tr, gl = {}, {}
        for s in SIDES:
            A, B = self.s.tracker[s][k], self.s.tracker[s][min(k + 1, len(t) - 1)]
            q = slerp(matrix_to_quat(A[:3, :3]), matrix_to_quat(B[:3, :3]), u)
            tr[s] = make_transform(quat_to_matrix(q), (1 - u) * A[:3, 3] + u * B[:3, 3])
            gl[s] = (1 - u) * self.s.glove[s][k] + u * self.s.glove[s][min(k + 1, len(t) - 1)]
        return tr, gl

    def step(self, t: float, robot_wrist_cam: dict[str, np.ndarray] | None = None,
             robot_hand_q: dict[str, np.ndarray] | None = None) -> OperatorSignals:
        if self._t0 is None:
            self._t0 = t
            self._next_glove = t
        tau = t - self._t0
        if tau > self.s.t[-1]:
            if self.loop:
                self._t0 = t
                tau = 0.0
            else:
                self._done = True
                tau = float(self.s.t[-1])
        tr, gl = self._interp(tau)
        sig = OperatorSignals(t, tracker=tr)
        if t + 1e-9 >= self._next_glove:
            self._next_glove += self.glove_period
            sig.glove = gl
        while self._pedals and self._pedals[0] <= tau:
            self._pedals.pop(0)
            sig.pedal += [True, False]
        return sig


class StreamRecorder:
    """Records whatever an operator source emits, as an :class:`OperatorStream` (for replay)."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.tracker: dict[str, list[np.ndarray]] = {s: [] for s in SIDES}
        self.glove: dict[str, list[np.ndarray]] = {s: [] for s in SIDES}
        self.pedal_t: list[float] = []
        self._last_glove = {s: np.zeros(6) for s in SIDES}

    def add(self, sig: OperatorSignals) -> None:
        if set(sig.tracker) != set(SIDES):
            return
        self.t.append(sig.t)
        for s in SIDES:
            self.tracker[s].append(sig.tracker[s])
            if s in sig.glove:
                self._last_glove[s] = np.asarray(sig.glove[s], dtype=np.float64)
            self.glove[s].append(self._last_glove[s].copy())
        if any(sig.pedal):
            self.pedal_t.append(sig.t)

    def stream(self) -> OperatorStream:
        t = np.asarray(self.t)
        return OperatorStream(t - (t[0] if len(t) else 0.0), {s: np.stack(self.tracker[s]) for s in SIDES},
                              {s: np.stack(self.glove[s]) for s in SIDES},
                              np.asarray(self.pedal_t) - (t[0] if len(t) else 0.0))


# ============================================================================ keyboard
KEYMAP = {
    "w": (0, +1), "s": (0, -1), "a": (1, +1), "d": (1, -1), "r": (2, +1), "f": (2, -1),  # translate x, y, z
    "q": (5, +1), "e": (5, -1),  # yaw
}


class LiveSource:
    """A source driven by a person in real time: no episode script to restart, never finished, and
    nothing to learn at the pedal press (the arbiter anchors the relative mapping itself)."""

    def begin(self, driving: bool) -> None:
        pass

    def on_engage(self, T_R_cam: dict[str, np.ndarray], T_H: dict[str, np.ndarray]) -> None:
        pass

    @property
    def finished(self) -> bool:
        return False


class KeyboardSource(LiveSource):
    """A person at this machine: keys move the selected hand's tracker, toggle its grasp, press the pedal.

    ``w/s`` forward/back, ``a/d`` left/right, ``r/f`` up/down, ``q/e`` turn, ``g`` open/close the hand,
    ``tab`` switch hand, ``p`` the pedal. Keys arrive through :meth:`feed` (the CLI reads the
    terminal in raw mode and feeds them; tests feed them directly).
    """

    def __init__(self, step_m: float = 0.005, step_rad: float = 0.03, glove: GloveCalibration | None = None) -> None:
        self.keys: queue.Queue[str] = queue.Queue()
        self.step_m, self.step_rad = step_m, step_rad
        self.side = "right"
        self.pose = {s: make_transform(p=np.array([0.0, 0.3 if s == "left" else -0.3, 1.0])) for s in SIDES}
        gm = GloveMapper(glove)
        self.open, self.closed = gm.to_glove(np.array([1.55, 0, 0, 0, 0, 0])), gm.to_glove(
            np.array([1.55, 1.2, 1.45, 1.45, 1.45, 1.45]))
        self.grasp = {s: False for s in SIDES}

    def feed(self, chars: Iterable[str]) -> None:
        for c in chars:
            self.keys.put(c)

    def step(self, t: float, robot_wrist_cam: dict[str, np.ndarray] | None = None,
             robot_hand_q: dict[str, np.ndarray] | None = None) -> OperatorSignals:
        sig = OperatorSignals(t)
        while True:
            try:
                c = self.keys.get_nowait()
            except queue.Empty:
                break
            if c == "\t":
                self.side = "left" if self.side == "right" else "right"
            elif c == "g":
                self.grasp[self.side] = not self.grasp[self.side]
            elif c == "p":
                sig.pedal += [True, False]
            elif c in KEYMAP:
                axis, sgn = KEYMAP[c]
                P = self.pose[self.side]
                if axis < 3:
                    P[axis, 3] += sgn * self.step_m
                else:
                    c_, s_ = np.cos(sgn * self.step_rad), np.sin(sgn * self.step_rad)
                    P[:3, :3] = np.array([[c_, -s_, 0], [s_, c_, 0], [0, 0, 1.0]]) @ P[:3, :3]
        sig.tracker = {s: self.pose[s].copy() for s in SIDES}
        sig.glove = {s: (self.closed if self.grasp[s] else self.open).copy() for s in SIDES}
        return sig


# ============================================================================ device adapters
@dataclass
class DeviceReading:
    kind: str  # tracker | glove | pedal
    side: str | None
    t_ns: int
    pose: np.ndarray | None = None  # 4x4
    angles: np.ndarray | None = None  # (6,)
    pressed: bool | None = None


class DeviceAdapter(Protocol):
    """What a real glove/tracker/pedal driver implements for the bridge."""

    def poll(self) -> list[DeviceReading]: ...

    def close(self) -> None: ...


def parse_datagram(data: bytes) -> DeviceReading:
    """One datagram of the UDP wire format -> a reading; raises ValueError for anything malformed."""
    if len(data) > MAX_DATAGRAM:
        raise ValueError("oversize datagram")
    d = json.loads(data.decode("utf-8"))
    if not isinstance(d, dict) or d.get("v") != 1:
        raise ValueError("not a v1 message")
    kind = d.get("type")
    t_ns = int(d.get("t_ns", 0))
    if kind == "tracker":
        side = d.get("side")
        p = np.asarray(d["p"], dtype=np.float64)
        q = np.asarray(d["q"], dtype=np.float64)
        if side not in SIDES or p.shape != (3,) or q.shape != (4,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            raise ValueError("bad tracker reading")
        n = float(np.linalg.norm(q))
        if not 0.9 < n < 1.1:
            raise ValueError("quaternion is not unit")
        return DeviceReading("tracker", side, t_ns, pose=pose_to_transform(p, q / n))
    if kind == "glove":
        side = d.get("side")
        a = np.asarray(d["angles"], dtype=np.float64)
        if side not in SIDES or a.shape != (6,) or not np.all(np.isfinite(a)):
            raise ValueError("bad glove reading")
        return DeviceReading("glove", side, t_ns, angles=a)
    if kind == "pedal":
        return DeviceReading("pedal", None, t_ns, pressed=bool(d["pressed"]))
    raise ValueError(f"unknown type {kind!r}")


def encode_reading(r: DeviceReading) -> bytes:
    d: dict[str, Any] = {"v": 1, "type": r.kind, "t_ns": int(r.t_ns)}
    if r.kind == "tracker":
        assert r.pose is not None
        d.update(side=r.side, p=r.pose[:3, 3].tolist(), q=matrix_to_quat(r.pose[:3, :3]).tolist())
    elif r.kind == "glove":
        assert r.angles is not None
        d.update(side=r.side, angles=np.asarray(r.angles).tolist())
    else:
        d.update(pressed=bool(r.pressed))
    return json.dumps(d).encode()


class UdpAdapter:
    """Receives the UDP wire format on ``127.0.0.1:port`` (loopback only)."""

    def __init__(self, port: int = 0, host: str = "127.0.0.1") -> None:
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError("the UDP adapter listens on loopback only")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", int(port)))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.rejects: Counter[str] = Counter()
        self.received = 0

    def poll(self) -> list[DeviceReading]:
        out = []
        while True:
            try:
                data, _ = self.sock.recvfrom(MAX_DATAGRAM + 1)
            except BlockingIOError:
                break
            except OSError:
                break
            self.received += 1
            try:
                out.append(parse_datagram(data))
            except (ValueError, KeyError, TypeError, UnicodeDecodeError, json.JSONDecodeError):
                self.rejects["malformed"] += 1
        return out

    def close(self) -> None:
        self.sock.close()


class UdpStandIn:
    """Plays a device: sends an operator source's signals as UDP datagrams to an adapter (loopback)."""

    def __init__(self, port: int) -> None:
        self.addr = ("127.0.0.1", int(port))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def send(self, sig: OperatorSignals) -> None:
        t_ns = int(sig.t * 1e9)
        for s, T in sig.tracker.items():
            self.sock.sendto(encode_reading(DeviceReading("tracker", s, t_ns, pose=T)), self.addr)
        for s, a in sig.glove.items():
            self.sock.sendto(encode_reading(DeviceReading("glove", s, t_ns, angles=a)), self.addr)
        for p in sig.pedal:
            self.sock.sendto(encode_reading(DeviceReading("pedal", None, t_ns, pressed=p)), self.addr)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def close(self) -> None:
        self.sock.close()


class AdapterSource(LiveSource):
    """An operator source fed by a :class:`DeviceAdapter`: the newest reading of each device."""

    def __init__(self, adapter: DeviceAdapter) -> None:
        self.adapter = adapter
        self.tracker: dict[str, np.ndarray] = {}
        self.glove: dict[str, np.ndarray] = {}

    def step(self, t: float, robot_wrist_cam: dict[str, np.ndarray] | None = None,
             robot_hand_q: dict[str, np.ndarray] | None = None) -> OperatorSignals:
        sig = OperatorSignals(t)
        fresh_glove: dict[str, np.ndarray] = {}
        for r in self.adapter.poll():
            if r.kind == "tracker" and r.pose is not None and r.side:
                self.tracker[r.side] = r.pose
            elif r.kind == "glove" and r.angles is not None and r.side:
                self.glove[r.side] = r.angles
                fresh_glove[r.side] = r.angles
            elif r.kind == "pedal" and r.pressed is not None:
                sig.pedal.append(r.pressed)
        sig.tracker = dict(self.tracker)
        sig.glove = fresh_glove
        return sig


def relative_stream(stream: OperatorStream) -> OperatorStream:
    """The same stream re-expressed relative to its first pose (for display and tests)."""
    inv = {s: invert_transform(stream.tracker[s][0]) for s in SIDES}
    return OperatorStream(stream.t, {s: np.einsum("ij,njk->nik", inv[s], stream.tracker[s]) for s in SIDES},
                          stream.glove, stream.pedal_t)


class ThreadedAdapter:
    """Runs a blocking reader in a thread and exposes it as a polling adapter (for vendor SDKs)."""

    def __init__(self, read: Any) -> None:
        self._q: queue.Queue[DeviceReading] = queue.Queue()
        self._stop = threading.Event()
        self._read = read
        self._t = threading.Thread(target=self._loop, daemon=True)
        self._t.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            r = self._read()
            if r is not None:
                self._q.put(r)

    def poll(self) -> list[DeviceReading]:
        out = []
        while True:
            try:
                out.append(self._q.get_nowait())
            except queue.Empty:
                return out

    def close(self) -> None:
        self._stop.set()
