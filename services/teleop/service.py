"""The glove bridge as a bus service: operator devices -> ``teleop/tracker``, ``teleop/glove``, ``teleop/pedal``.

Sources (``--set source=...``):

- ``udp``: real devices through the adapter wire format (:mod:`services.teleop.sources`) on
  ``127.0.0.1:port`` (``port``, default 9870); a vendor SDK bridge sends its readings there;
- ``replay``: an operator stream (``path=stream.npz``) or a curated human episode
  (``path=shard.tar``, ``key=...``), replayed on the wall clock (``loop=true`` to repeat);
- ``keyboard``: keys from this terminal (see :class:`~services.teleop.sources.KeyboardSource`);
- ``scripted``: the privileged scripted operator needs the simulator in the same process; use
  ``egosteer teleop collect --bus`` (it runs this bridge loop beside the simulator service).

Trackers are published every tick (100 Hz), gloves when the source sampled them (80 Hz), pedal
events as they happen. Output is validated as it is built: a pose the schema rejects (NaN, a
non-unit quaternion) is counted and not sent.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import Counter
from typing import Any

from services.teleop.scripted.operator import OperatorSignals
from shared import schemas
from shared.geometry import transform_to_pose
from shared.service import Service


def publish_signals(pubs: dict[str, Any], sig: OperatorSignals, seq: int, rejects: Counter[str]) -> int:
    """Operator signals -> validated messages on the teleop topics; returns the next sequence number."""
    for side, T in sig.tracker.items():
        try:
            p, q = transform_to_pose(T)
            pubs[f"tracker/{side}"].put(schemas.TrackerPose(seq=seq, side=side, position=p, quat_wxyz=q))
        except (ValueError, TypeError):
            rejects["tracker"] += 1
    for side, a in sig.glove.items():
        try:
            pubs[f"glove/{side}"].put(schemas.GloveState(seq=seq, side=side, angles=a))
        except (ValueError, TypeError):
            rejects["glove"] += 1
    for pressed in sig.pedal:
        pubs["pedal"].put(schemas.PedalEvent(seq=seq, pressed=bool(pressed)))
    return seq + 1


def teleop_publishers(node: Any) -> dict[str, Any]:
    t = node.topics
    pubs = {"pedal": node.publisher(t.pedal, schemas.PedalEvent)}
    for side in ("left", "right"):
        pubs[f"tracker/{side}"] = node.publisher(t.tracker(side), schemas.TrackerPose, express=True)
        pubs[f"glove/{side}"] = node.publisher(t.glove(side), schemas.GloveState, express=True)
    return pubs


class GloveBridgeService(Service):
    name = "teleop"

    def __init__(self, node: Any, *, source: str = "udp", port: int = 9870, path: str = "", key: str = "",
                 loop: bool = False, rate_hz: float = 100.0, **options: Any) -> None:
        super().__init__(node, **options)
        from services.teleop import sources as src

        self.kind = source
        self.period = 1.0 / float(rate_hz)
        self.rejects: Counter[str] = Counter()
        self.adapter = None
        if source == "udp":
            self.adapter = src.UdpAdapter(int(port))
            self.source: Any = src.AdapterSource(self.adapter)
        elif source == "replay":
            if path.endswith(".npz"):
                stream = src.OperatorStream.load(path)
            else:
                from services.curation.episode_format import read_shard

                eps = [e for e in read_shard(path) if not key or e.key == key]
                if not eps:
                    raise ValueError(f"no episode {key!r} in {path}")
                stream = src.OperatorStream.from_human_episode(eps[0])
            self.source = src.ReplaySource(stream, loop=bool(loop))
        elif source == "keyboard":
            self.source = src.KeyboardSource()
        elif source == "scripted":
            raise ValueError("the scripted operator needs the simulator in this process: use "
                             "`egosteer teleop collect --bus` (it runs the bridge beside the simulator)")
        else:
            raise ValueError(f"unknown source {source!r}; valid: udp, replay, keyboard (scripted: teleop collect --bus)")
        self.seq = 0
        self.ticks = 0

    def start(self) -> None:
        self.pubs = teleop_publishers(self.node)
        self.source.begin(driving=True)
        if self.kind == "keyboard" and sys.stdin.isatty():
            threading.Thread(target=self._read_keys, daemon=True).start()

    def _read_keys(self) -> None:
        import termios
        import tty

        fd = sys.stdin.fileno()
        old = termios.tcgetattr(fd)
        try:
            tty.setcbreak(fd)
            while True:
                self.source.feed(sys.stdin.read(1))
        finally:
            termios.tcsetattr(fd, termios.TCSADRAIN, old)

    def run(self, stop: threading.Event) -> None:
        t0 = time.monotonic()
        nxt = t0
        while not stop.is_set():
            now = time.monotonic()
            sig = self.source.step(now - t0, {}, {})
            self.seq = publish_signals(self.pubs, sig, self.seq, self.rejects)
            self.ticks += 1
            nxt += self.period
            stop.wait(max(0.0, nxt - time.monotonic()))

    def close(self) -> None:
        if self.adapter is not None:
            self.adapter.close()

    def status_details(self) -> dict[str, Any]:
        d: dict[str, Any] = {"source": self.kind, "ticks": self.ticks, "rejects": dict(self.rejects)}
        if self.adapter is not None:
            d["udp"] = {"port": self.adapter.port, "received": self.adapter.received, "rejects": dict(self.adapter.rejects)}
        return d
