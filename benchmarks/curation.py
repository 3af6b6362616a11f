"""Curation throughput: frames/s per stage and end to end, as a ratio to plain decoding.

For every shared clip: (1) plain decoding + resizing to the work resolution on one thread (the
reference: nothing can go faster than reading the pixels), (2) the full EgoSmith pipeline from
the video alone (pre-filter, 4D motion, fallback labelling, post-filter, mp4 encoding of kept
episodes). Stage frames/s are frames the stage saw over the seconds it spent; end to end counts
decoded frames over the clip's wall time. Then the whole set with 1 and 2 worker processes.
The goal is >= 10 frames/s end to end per CPU worker (HaWoR's published pipeline: ~3.3 on an H100).

    python benchmarks/curation.py [--work-long-side 960] [--workers 1 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import glob
import json
import multiprocessing as mp
import os
import sys
import time

import cv2

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from services.curation.decode import work_size  # noqa: E402

CLIPS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "..", "shared", "data", "egocentric")


def plain_decode_fps(path: str, long_side: int) -> tuple[int, float]:
    cap = cv2.VideoCapture(path)
    w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    size = work_size(w, h, long_side)
    n, t0 = 0, time.perf_counter()
    while True:
        ok, f = cap.read()
        if not ok:
            break
        if size != (w, h):
            f = cv2.resize(f, size, interpolation=cv2.INTER_AREA)
        n += 1
    cap.release()
    return n, n / (time.perf_counter() - t0)


def _curate(args: tuple[str, int]) -> dict:
    path, long_side = args
    from services.curation.pipeline import Components, PipelineConfig, curate_clip

    cv2.setNumThreads(1)  # as a worker runs: one core each, scale out with processes
    comps = _curate.comps if hasattr(_curate, "comps") else Components()
    _curate.comps = comps
    t0 = time.perf_counter()
    res = curate_clip(path, PipelineConfig(work_long_side=long_side, use_native=False), comps)
    wall = time.perf_counter() - t0
    d = res.report.as_dict()
    return {"clip": os.path.basename(path), "frames": d["stages"]["decode"]["frames_in"], "wall_s": wall,
            "verdict": d["clips"][0]["verdict"], "stages": d["stages"], "timings": res.scan.timings if res.scan else {}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work-long-side", type=int, default=960)
    ap.add_argument("--workers", type=int, nargs="*", default=[1, 2])
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    clips = sorted(glob.glob(os.path.join(CLIPS, "*.mp4")))
    if not clips:
        print(f"no clips under {CLIPS}; nothing to measure")
        return
    # warm-up: model load and first-call costs are not throughput
    _curate((clips[0], a.work_long_side))
    rows = []
    print(f"{'clip':44s} {'frames':>6s} {'decode':>7s} {'e2e':>6s} {'ratio':>6s}  stage fps (gate+detect / motion / write)  verdict")
    for c in clips:
        n, dec = plain_decode_fps(c, a.work_long_side)
        r = _curate((c, a.work_long_side))
        e2e = r["frames"] / r["wall_s"]
        tm = r["timings"]
        st = {k: (r["frames"] / v if v > 0 else None) for k, v in tm.items()}
        rows.append({**r, "plain_decode_fps": dec, "e2e_fps": e2e, "ratio_to_decode": e2e / dec, "stage_fps": st})
        fmt = lambda k: f"{st[k]:.0f}" if st.get(k) else "-"  # noqa: E731
        print(f"{os.path.basename(c):44s} {n:6d} {dec:7.1f} {e2e:6.1f} {e2e / dec:6.2f}  "
              f"camgate {fmt('camera_gate')} detect {fmt('detect')} vo {fmt('vo')} jpeg {fmt('jpeg')} wait {fmt('decode_wait')}  {r['verdict']}")
    tot_f = sum(r["frames"] for r in rows)
    tot_w = sum(r["wall_s"] for r in rows)
    tot_d = sum(r["frames"] / r["plain_decode_fps"] for r in rows)
    print(f"{'all clips, 1 process':44s} {tot_f:6d} {tot_f / tot_d:7.1f} {tot_f / tot_w:6.1f} {tot_d / tot_w:6.2f}")
    scaling = {}
    for w in a.workers:
        ctx = mp.get_context("spawn")
        with ctx.Pool(w) as pool:
            pool.map(_curate, [(clips[0], a.work_long_side)] * w)  # warm each worker
            t0 = time.perf_counter()
            out = pool.map(_curate, [(c, a.work_long_side) for c in clips])
            wall = time.perf_counter() - t0
        scaling[w] = sum(o["frames"] for o in out) / wall
        print(f"throughput with {w} worker process(es): {scaling[w]:.1f} frames/s ({os.cpu_count()} cores, shared)")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"rows": rows, "workers_fps": scaling, "work_long_side": a.work_long_side}, f, indent=1, default=str)


if __name__ == "__main__":
    main()
