"""Bus benchmark: one-way latency and throughput between two processes through the router.

    .venv/bin/python benchmarks/bus.py            # ~30 s

Measures, over TCP and over shared memory:
- 64 B messages at 200 Hz: p50/p99 one-way latency (target p50 < 300 us);
- 640x480x3 frames at 30 Hz through the project's frame path (payload + msgpack attachment,
  decoded into a numpy array on arrival): p50/p99 (target p99 < 2 ms over shared memory);
- frame throughput flat out, as a ratio to an in-process copy of the same bytes.
Both processes share CLOCK_MONOTONIC, so one-way latency is receive time minus the send stamp.
"""

from __future__ import annotations

import argparse
import json
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from shared.bus.config import BusConfig  # noqa: E402
from shared.bus.node import Node  # noqa: E402
from shared.schemas import CameraFrameMeta  # noqa: E402

H, W = 480, 640
SMALL_KEY = "bench/small"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cfg(endpoint: str, shm: bool) -> BusConfig:
    return BusConfig(connect=(endpoint,), robot_id="bench", shm=shm, shm_pool_bytes=256 * 1024 * 1024)


def publisher(endpoint: str, shm: bool, kind: str, rate: float, n: int) -> None:
    node = Node("bench-pub", cfg(endpoint, shm))
    time.sleep(1.0)  # let the subscriber's declaration propagate
    period = 1.0 / rate if rate > 0 else 0.0
    if kind == "small":
        key = f"{node.topics.prefix}/{SMALL_KEY}"
        pub = node.session.declare_publisher(key)
        pad = b"\x00" * 56
        t_next = time.monotonic()
        for i in range(n):
            pub.put(struct.pack("<q", time.monotonic_ns()) + pad)
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))
    else:
        fp = node.frame_publisher(node.topics.camera_rgb("head"))
        img = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
        K = np.array([[380.0, 0, 320], [0, 380, 240], [0, 0, 1]])
        t_next = time.monotonic()
        for i in range(n):
            meta = CameraFrameMeta(seq=i, camera="head", width=W, height=H, encoding="rgb8", K=K, stamp_ns=time.monotonic_ns())
            fp.put(img, meta)
            if period:
                t_next += period
                time.sleep(max(0.0, t_next - time.monotonic()))
    time.sleep(0.5)
    node.close()


def measure(endpoint: str, shm: bool, kind: str, rate: float, n: int) -> dict:
    node = Node("bench-sub", cfg(endpoint, shm))
    lat: list[int] = []
    nbytes = [0]
    first_last = [0, 0]
    done = threading.Event()

    def arrived() -> None:
        now = time.monotonic_ns()
        if not first_last[0]:
            first_last[0] = now
        first_last[1] = now
        if len(lat) >= n:
            done.set()

    if kind == "small":
        def on_small(sample) -> None:
            now = time.monotonic_ns()
            b = sample.payload.to_bytes()
            lat.append(now - struct.unpack("<q", b[:8])[0])
            nbytes[0] += len(b)
            arrived()

        node.session.declare_subscriber(f"{node.topics.prefix}/{SMALL_KEY}", on_small)
    else:
        def on_frame(arr, meta, key) -> None:
            _ = arr[-1, -1, -1]  # touch the pixels: the frame is usable on arrival
            lat.append(time.monotonic_ns() - meta.stamp_ns)
            nbytes[0] += arr.nbytes
            arrived()

        node.subscribe_frames(node.topics.camera_rgb("head"), on_frame)
    p = subprocess.Popen([sys.executable, __file__, "--role", "pub", "--endpoint", endpoint, "--shm", str(int(shm)),
                          "--kind", kind, "--rate", str(rate), "--n", str(n)])
    p.wait(120)  # flat-out frames may be dropped (congestion control DROP): don't wait for all
    done.wait(timeout=1.0)
    node.close()
    a = np.array(lat[5:], dtype=np.float64) / 1e3  # us, drop warm-up
    span = max(first_last[1] - first_last[0], 1) / 1e9
    return {
        "received": len(lat), "sent": n,
        "p50_us": float(np.percentile(a, 50)) if a.size else None,
        "p99_us": float(np.percentile(a, 99)) if a.size else None,
        "MB_per_s": nbytes[0] / span / 1e6,
    }


def memcpy_MB_per_s() -> float:
    src = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    dst = np.empty_like(src)
    reps = 300
    t0 = time.perf_counter()
    for _ in range(reps):
        np.copyto(dst, src)
    return src.nbytes * reps / (time.perf_counter() - t0) / 1e6


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--role", default="main")
    ap.add_argument("--endpoint")
    ap.add_argument("--shm", type=int, default=0)
    ap.add_argument("--kind", default="small")
    ap.add_argument("--rate", type=float, default=30)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args()
    if args.role == "pub":
        publisher(args.endpoint, bool(args.shm), args.kind, args.rate, args.n)
        return
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", endpoint], cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.5)
        results = {}
        for transport, shm in (("tcp", False), ("shm", True)):
            results[f"small_64B_200Hz_{transport}"] = measure(endpoint, shm, "small", 200, 600)
            results[f"frame_640x480x3_30Hz_{transport}"] = measure(endpoint, shm, "frame", 30, 150)
            results[f"frame_throughput_{transport}"] = measure(endpoint, shm, "frame", 0, 300)
        copy = memcpy_MB_per_s()
    finally:
        router.terminate()
        router.wait(10)
    print(f"{'case':<30} {'recv':>9} {'p50 us':>9} {'p99 us':>9} {'MB/s':>9} {'/memcpy':>8}")
    for name, r in results.items():
        ratio = r["MB_per_s"] / copy if "throughput" in name else None
        r["ratio_to_memcpy"] = ratio
        print(f"{name:<30} {r['received']:>4}/{r['sent']:<4} {r['p50_us'] or 0:>9.0f} {r['p99_us'] or 0:>9.0f} "
              f"{r['MB_per_s']:>9.1f} {'' if ratio is None else f'{ratio:8.3f}'}")
    print(f"{'in-process copy (np.copyto)':<30} {'':>9} {'':>9} {'':>9} {copy:>9.1f} {1.0:>8.3f}")
    small, frame = results["small_64B_200Hz_tcp"], results["frame_640x480x3_30Hz_shm"]
    print(f"targets: 64 B p50 < 300 us: {small['p50_us']:.0f} us -> {'PASS' if small['p50_us'] < 300 else 'FAIL'}; "
          f"frame p99 over shm < 2 ms: {frame['p99_us'] / 1e3:.2f} ms -> {'PASS' if frame['p99_us'] < 2000 else 'FAIL'}")
    if args.json:
        args.json.write_text(json.dumps({"results": results, "memcpy_MB_per_s": copy}, indent=1))


if __name__ == "__main__":
    main()
