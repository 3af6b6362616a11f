"""Small synthetic episode shards in the unified format, for tests, benchmarks and smoke runs.

The motion is smooth and physically plausible enough for the geometry to be exercised (wrists move
and turn, the head camera moves, fingertips open and close) and the images change with it, so the
H.264 stream and every transform path are real. Nothing here is meant to be learnt from.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.curation.episode_format import Episode, make_key, write_shard
from shared.geometry import axis_angle_to_matrix, make_transform, matrix_to_rot6d

_INSTRUCTIONS = ("pick up the cup", "place the cup on the plate", "open the box", "push the block to the left",
                 "stack the block on top of the block", "hand over the ball with both hands")


def synthetic_episode(key: str, frames: int = 40, size: tuple[int, int] = (64, 64), seed: int = 0,
                      fps: float = 30.0) -> Episode:
    """One episode: (w, h) = ``size`` RGB, 48-D world-frame states, moving head camera."""
    rng = np.random.default_rng(seed)
    w, h = size
    T = frames
    tt = np.arange(T) / fps
    state = np.zeros((T, 48))
    for hand, off in (("left", 0), ("right", 24)):
        base = np.array([-0.2 if hand == "left" else 0.2, 0.0, 0.5]) + rng.normal(0, 0.05, 3)
        amp, freq, ph = rng.uniform(0.02, 0.08, 3), rng.uniform(0.2, 0.8, 3), rng.uniform(0, 2 * np.pi, 3)
        axis = rng.normal(size=3)
        rate = rng.uniform(-0.8, 0.8)
        for t in range(T):
            p = base + amp * np.sin(2 * np.pi * freq * tt[t] + ph)
            R = axis_angle_to_matrix(axis, rate * tt[t] + 0.3)
            grip = 0.5 + 0.5 * np.sin(2 * np.pi * 0.5 * tt[t] + ph[0])
            tips = np.array([[0.03 * (1 - 0.5 * grip), 0.02 * i - 0.04, 0.08 + 0.04 * (1 - grip)] for i in range(5)])
            state[t, off : off + 24] = np.concatenate([p, matrix_to_rot6d(R), tips.reshape(15)])
    T_c_w = np.stack([
        make_transform(axis_angle_to_matrix(np.array([0.0, 1.0, 0.2]), 0.05 * np.sin(0.7 * s)),
                       np.array([0.02 * np.sin(s), 0.01 * np.cos(0.5 * s), 0.0]))
        for s in tt
    ])
    action = np.concatenate([state[1:], state[-1:]])
    yy, xx = np.mgrid[:h, :w]
    base_col = rng.integers(40, 200, 3)
    rgb = np.empty((T, h, w, 3), np.uint8)
    for t in range(T):
        img = np.empty((h, w, 3), np.float64)
        for c in range(3):
            img[..., c] = base_col[c] + 40 * np.sin(xx / w * 6.0 + t * 0.2 + c) * np.cos(yy / h * 4.0 - t * 0.1)
        for off in (0, 24):  # a blob per wrist, at the wrist's projected-ish position
            px = int((state[t, off] + 0.5) * w) % w
            py = int((state[t, off + 1] + 0.3) * h) % h
            img[max(0, py - 4) : py + 4, max(0, px - 4) : px + 4] = (230, 230, 230)
        rgb[t] = np.clip(img, 0, 255).astype(np.uint8)
    K = np.array([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1.0]])
    instr = [_INSTRUCTIONS[int(rng.integers(len(_INSTRUCTIONS)))]]
    if rng.random() < 0.5:
        instr.append(instr[0] + " carefully")
    return Episode(
        key=key, K=K, T_c_w=T_c_w, state=state.astype(np.float32), action=action.astype(np.float32),
        hand_valid=np.ones((T, 2), bool), timestamps_ns=(tt * 1e9).astype(np.int64), fps=fps,
        instructions=instr, instruction_source="native", source={"dataset": "synthetic", "seed": seed},
        rgb=rgb, image_size=(w, h),
    )


def write_synthetic_shards(directory: str | Path, *, shards: int = 2, episodes_per_shard: int = 2, frames: int = 40,
                           size: tuple[int, int] = (64, 64), seed: int = 0, prefix: str = "synthetic",
                           frames_jitter: int = 0) -> list[str]:
    """Write ``shards`` tar shards of synthetic episodes; returns their paths."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    paths = []
    for s in range(shards):
        eps = []
        for e in range(episodes_per_shard):
            n = frames + (int(rng.integers(0, frames_jitter + 1)) if frames_jitter else 0)
            eps.append(synthetic_episode(make_key(prefix, s, e), n, size, seed=seed * 100_003 + s * 1000 + e))
        p = d / f"{prefix}-{s:05d}.tar"
        write_shard(str(p), eps)
        paths.append(str(p))
    return paths
