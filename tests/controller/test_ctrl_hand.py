"""Hand solvers: glove joint mapping and fingertip retargeting reproduce known hand poses."""

import numpy as np
import pytest

from services.controller.hand import GloveCalibration, GloveMapper, hand_limits
from services.simulator import robot_mjcf as rm


def test_glove_mapping_reproduces_known_poses():
    gm = GloveMapper()
    cal = GloveCalibration()
    lo, hi = hand_limits()
    assert np.allclose(gm.to_joints(np.array(cal.open)), lo)  # open hand
    assert np.allclose(gm.to_joints(np.array(cal.closed)), hi)  # full fist
    half = 0.5 * (np.array(cal.open) + np.array(cal.closed))
    assert np.allclose(gm.to_joints(half), 0.5 * (lo + hi))
    for q in (np.array(rm.HAND_PREGRASP), np.array(rm.HAND_CLOSED), np.zeros(6)):
        assert np.allclose(gm.to_joints(gm.to_glove(q)), q, atol=1e-9)
    assert np.allclose(gm.to_joints(np.array(cal.closed) + 0.2), hi)  # beyond the calibration: clipped


def test_glove_range_check():
    cal = GloveCalibration()
    assert cal.valid(np.array(cal.open)) and cal.valid(np.array(cal.closed))
    assert not cal.valid(np.array(cal.closed) + 1.0)
    assert not cal.valid(np.full(6, np.nan))
    assert not cal.valid(np.zeros(5))


@pytest.mark.parametrize("side", ["left", "right"])
def test_retargeting_reproduces_known_hand_poses(retargeter, side):
    rng = np.random.default_rng(1)
    lo, hi = hand_limits()
    poses = [np.zeros(6), np.array(rm.HAND_PREGRASP), np.array(rm.HAND_CLOSED)] + [rng.uniform(lo, hi) for _ in range(20)]
    for q in poses:
        tips = retargeter.fk.tips(side, q)
        qs = retargeter.solve(side, tips)
        assert retargeter.residual(side, qs, tips).max() < 1e-3, "fingertips within 1 mm"
        assert np.abs(qs - q).max() < 0.02, f"joints within 0.02 rad: {q} -> {qs}"


def test_retargeting_unreachable_fingertips_stays_in_limits(retargeter):
    lo, hi = hand_limits()
    tips = retargeter.fk.tips("left", np.zeros(6)) * 1.4  # a much longer (human) hand
    q = retargeter.solve("left", tips)
    assert np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9)
    assert np.all(np.isfinite(q))


def test_retargeting_is_fast(retargeter):
    import time

    tips = retargeter.fk.tips("right", np.array(rm.HAND_CLOSED))
    t0 = time.perf_counter()
    for _ in range(20):
        retargeter.solve("right", tips)
    assert (time.perf_counter() - t0) / 20 < 0.005  # far inside the 12.5 ms of the 80 Hz loop
