"""Percentile normalisation statistics from a random subset of the training samples.

Paper appendix C ("Data Processing"): every action dimension except the wrist rotations is mapped
to [-1, 1] with its 1st and 99th percentiles, estimated from a randomly sampled subset. The subset
is drawn the way training draws: a dataset by the mixture probabilities, an episode uniformly, an
anchor frame t uniformly; the quantities are exactly those :class:`EgoSteerTransform` normalises
(the state history in the current camera frame; the relative action chunk, valid steps only). Only
the small ``.npy`` members are read, never the video, so this takes seconds, not an epoch.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from services.trainer.data import DatasetSpec, mixture_probabilities
from services.trainer.episodes import SampleError, WarnOnce, load_episode
from shared.layout import change_frame, to_relative


def sample_norm_arrays(specs: list[DatasetSpec], model_cfg: Any, n_samples: int, seed: int = 0,
                       warn: WarnOnce | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(states (N*k, 48) camera frame, relative actions (M, 48)) at ``n_samples`` random (episode, t)."""
    from services.policy.model.preprocess import history_indices

    warn = warn or WarnOnce()
    i = model_cfg.inputs
    rng = np.random.default_rng([seed, 0x4E53])
    probs = mixture_probabilities(specs)
    picks: dict[tuple[int, int, int], int] = {}
    for _ in range(n_samples):
        d = int(rng.choice(len(specs), p=probs))
        eps = [(s, e) for s, sh in enumerate(specs[d].shards) for e, ent in enumerate(sh.episodes) if ent.anchors > 0]
        s, e = eps[int(rng.integers(len(eps)))]
        picks[(d, s, e)] = picks.get((d, s, e), 0) + 1
    states, actions = [], []
    for (d, s, e), n in sorted(picks.items()):
        sh = specs[d].shards[s]
        try:
            le = load_episode(sh.path, sh.episodes[e], tuple(i.cameras), specs[d].segments, decode=False)
        except SampleError as err:
            warn(err.cause, str(err))
            continue
        ep, T = le.ep, len(le)
        for t in rng.choice(le.anchors, size=n, replace=True):
            t = int(t)
            Tc = ep.T_c_w[t]
            sh_c = change_frame(ep.state[history_indices(t, i.history_frames, i.history_fps, i.source_fps)], Tc)
            idx = np.arange(t, t + i.chunk_horizon)
            valid = idx < T
            fut = change_frame(ep.action[np.minimum(idx, T - 1)], Tc)
            rel = to_relative(sh_c[-1], fut)[valid]
            if np.all(np.isfinite(sh_c)) and np.all(np.isfinite(rel)):
                states.append(sh_c)
                actions.append(rel)
            else:
                warn("nan_sample", f"{sh.path}:{ep.key} t={t}: non-finite state or action")
    if not states:
        raise ValueError("no finite samples to compute normalisation statistics from")
    return np.concatenate(states), np.concatenate(actions)


def compute_from_datasets(specs: list[DatasetSpec], model_cfg: Any, n_samples: int, seed: int = 0,
                          warn: WarnOnce | None = None):
    """:class:`NormStats` (1st/99th percentiles) of a random subset of the mixture."""
    from services.policy.model import compute_norm_stats

    s, a = sample_norm_arrays(specs, model_cfg, n_samples, seed, warn)
    return compute_norm_stats([s], [a])


def save_norm_stats(stats: Any, path: str | Path, info: dict[str, Any] | None = None) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    d = stats.to_json()
    if info:
        d["info"] = info
    tmp = p.with_suffix(".tmp")
    tmp.write_text(json.dumps(d, indent=1))
    tmp.replace(p)
    return p


def load_norm_stats(path: str | Path):
    from services.policy.model import NormStats

    d = json.loads(Path(path).read_text())
    d.pop("info", None)
    return NormStats.from_json(d)
