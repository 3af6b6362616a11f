"""Fixtures for the policy tests: a tiny model, a transform and raw observations (all CPU, seeded)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policy_helpers import randomize_zero_init, raw_sample
from services.policy.model import build_model, default_transform, get_config

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny_cfg():
    return get_config("egosteer-tiny")


@pytest.fixture(scope="session")
def rtc_cfg():
    """Tiny config as post-trained: d ~ U{0..5}."""
    cfg = get_config("egosteer-tiny")
    cfg.flow.train_max_delay = 5
    return cfg


@pytest.fixture(scope="session")
def transform(tiny_cfg):
    return default_transform(tiny_cfg)


@pytest.fixture()
def tiny_model(rtc_cfg):
    m = build_model(rtc_cfg, seed=0)
    randomize_zero_init(m)
    return m.eval()


@pytest.fixture()
def rng():
    return np.random.default_rng(0)


@pytest.fixture()
def batch_two_cams(transform, tiny_cfg, rng):
    return transform.collate([transform(raw_sample(tiny_cfg, rng)) for _ in range(2)])


@pytest.fixture()
def batch_one_cam(transform, tiny_cfg, rng):
    return transform.collate([transform(raw_sample(tiny_cfg, rng, cameras=("head",))) for _ in range(2)])
