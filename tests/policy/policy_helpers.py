"""Helpers for the policy tests (a uniquely named module: ``conftest`` is ambiguous across test dirs)."""

from __future__ import annotations

import numpy as np
import torch

NEUTRAL_HAND = np.r_[0.0, 0.0, 0.5, 1, 0, 0, 0, 1, 0, np.linspace(0.02, 0.1, 15)]
NEUTRAL_STATE = np.tile(NEUTRAL_HAND, 2)


def raw_sample(
    cfg,
    rng: np.random.Generator,
    cameras=("head", "chest"),
    instruction: str = "pick up the cup",
    training: bool = True,
    raw_hw=(96, 128),
) -> dict:
    """One raw observation (and training targets) in the format EgoSteerTransform documents."""
    k, h = cfg.inputs.history_frames, cfg.inputs.chunk_horizon
    s = {
        "images": {c: rng.integers(0, 255, (k, *raw_hw, 3), dtype=np.uint8) for c in cameras},
        "intrinsics": {c: np.array([[100.0, 0, raw_hw[1] / 2], [0, 100.0, raw_hw[0] / 2], [0, 0, 1]]) for c in cameras},
        "state_history": NEUTRAL_STATE + 0.01 * rng.normal(size=(k, 48)) * ~np.tile(_rot(), 2),
        "T_cam_ref": np.eye(4),
        "instruction": instruction,
    }
    if training:
        drift = np.cumsum(0.002 * rng.normal(size=(h, 48)), axis=0) * ~np.tile(_rot(), 2)
        s["actions"] = s["state_history"][-1] + drift
        s["future_images"] = {c: rng.integers(0, 255, (*raw_hw, 3), dtype=np.uint8) for c in cameras}
        s["camera_motion"] = {c: np.eye(4) for c in cameras}
    return s


def _rot() -> np.ndarray:
    m = np.zeros(24, dtype=bool)
    m[3:9] = True
    return m


def randomize_zero_init(model, std: float = 0.05, seed: int = 0) -> None:
    """AdaLN-Zero and the output layer start at zero (experts are the identity); tests that need
    every path live give those weights small random values."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if any(s in name for s in ("adaLN_modulation", "final_modulation", "action_out")):
                p.copy_(torch.randn(p.shape, generator=g) * std)


def record_expert_conditioning(model) -> dict:
    """Wrap the action expert's forward so each call's ``point`` and ``reach`` (detached copies, or
    None) land in the returned dict: what the expert was actually conditioned on."""
    got: dict = {}
    orig = model.action_expert.forward

    def spy(x, eta, kv, point=None, reach=None, pos_scale=None):
        got["point"] = None if point is None else point.detach().clone()
        got["reach"] = None if reach is None else reach.detach().clone()
        return orig(x, eta, kv, point, reach, pos_scale)

    model.action_expert.forward = spy
    return got


def act_point_config(enabled: bool = True, teacher_p: float = 0.5, reach: bool = False):
    """egosteer-tiny with a 16-d pointer head and the act point (and optionally the reach), no world
    model, trained delays up to 5."""
    from services.policy.model import get_config

    cfg = get_config("egosteer-tiny")
    cfg.flow.train_max_delay = 5
    cfg.world_model.enabled = False
    cfg.backbone.point_head_dim = 16
    cfg.act_point.enabled = enabled
    cfg.act_point.reach = reach
    cfg.act_point.teacher_p = teacher_p
    return cfg.validate()
