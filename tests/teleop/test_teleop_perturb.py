"""DART demonstrations: the executed wrists are disturbed, the recorded command is the clean one."""

import numpy as np
import pytest

from services.teleop.perturb import PerturbConfig, WristPerturbation
from services.teleop.recorder import EpisodeRecorder
from services.teleop.stack import RobotStack
from shared.layout import LEFT, RIGHT


def test_offsets_are_smooth_seeded_and_start_at_zero():
    cfg = PerturbConfig(sigma_m=0.02)
    a, b = WristPerturbation(cfg, 3, "pick_up_object"), WristPerturbation(cfg, 3, "pick_up_object")
    c = WristPerturbation(cfg, 3, "open_drawer")
    ts = np.arange(0.0, 10.0, 0.01)
    oa = np.array([a.offset("left", t) for t in ts])
    ob = np.array([b.offset("left", t) for t in ts])
    oc = np.array([c.offset("left", t) for t in ts])
    assert np.array_equal(oa, ob), "a seed and task fix the disturbance"
    assert not np.allclose(oa, oc)
    assert np.abs(oa[ts < cfg.ramp_s]).max() == 0.0, "the mapping engages on the clean pose"
    assert 0.01 < oa[ts > 1.0].std(axis=0).mean() < 0.04
    step = np.linalg.norm(np.diff(oa, axis=0), axis=1)
    assert step.max() < 0.004, "at most 0.4 m/s of added motion at 100 Hz: no jumps"


def test_bad_configs_are_refused():
    for kw in ({"sigma_m": -0.01}, {"sigma_m": float("nan")}, {"hold_s": (0.0, 1.0)}, {"hold_s": (1.0, 0.5)},
               {"ramp_s": -1.0}):
        with pytest.raises(ValueError):
            PerturbConfig(**kw)


def _wrists(x: np.ndarray) -> np.ndarray:
    return np.concatenate([x[:, LEFT.wrist_pos], x[:, RIGHT.wrist_pos]], axis=1)


def test_disturbed_demonstration_records_the_clean_command():
    """Same seed with and without noise: the recorded commands agree before contact while the measured
    wrists differ by the disturbance, so the labels point back to the clean path."""
    st = RobotStack(image_size=(32, 24))
    eps = {}
    for sigma in (0.0, 0.02):
        rec = EpisodeRecorder()
        r = st.run_episode("pick_up_object", 5, recorder=rec, perturb=PerturbConfig(sigma_m=sigma))
        assert r.success, f"sigma {sigma}: {r.reason}"
        eps[sigma] = r
    clean, noisy = eps[0.0].episode, eps[0.02].episode
    assert noisy.robot["perturbation_sigma_m"] == 0.02
    assert eps[0.02].status["perturbation_max_m"] > 0.01
    n = 36  # the first 1.2 s: the reach, before the hand touches anything
    cmd_gap = np.abs(_wrists(noisy.episode.action[:n]) - _wrists(clean.episode.action[:n])).max()
    state_gap = np.abs(_wrists(noisy.episode.state[:n]) - _wrists(clean.episode.state[:n])).max()
    assert state_gap > 0.01, f"the robot was disturbed ({state_gap:.4f} m)"
    assert cmd_gap < 0.002, f"the command stays clean ({cmd_gap:.4f} vs {state_gap:.4f} m)"
