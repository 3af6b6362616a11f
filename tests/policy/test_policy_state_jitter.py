"""State jitter (``inputs.state_jitter_m``): the wrists seen off their path, the targets kept."""

from __future__ import annotations

import numpy as np
import pytest

from policy_helpers import act_point_config, raw_sample
from services.policy.model.preprocess import default_transform
from shared.layout import HAND_SLICES, WRIST_POS_DIMS


def test_jitter_moves_the_state_and_the_chunk_still_decodes_to_the_demonstrated_targets():
    cfg = act_point_config(reach=True)
    cfg.inputs.state_jitter_m, cfg.inputs.state_jitter_p = 0.02, 1.0
    cfg.validate()
    tf = default_transform(cfg)
    s = raw_sample(cfg, np.random.default_rng(0))
    plain = tf(s, train=True, rng=np.random.default_rng(1))
    cfg0 = act_point_config(reach=True)
    ref = default_transform(cfg0, tf.norm_stats)(s, train=True, rng=np.random.default_rng(1))
    moved = plain["state_t"] - ref["state_t"]
    others = np.ones(48, bool)
    others[WRIST_POS_DIMS] = False
    assert np.abs(moved[WRIST_POS_DIMS]).max() > 1e-3, "the wrists moved"
    assert np.all(moved[others] == 0), "rotations and fingertips untouched"
    assert not np.allclose(moved[WRIST_POS_DIMS[:3]], moved[WRIST_POS_DIMS[3:]]), "one offset per hand"
    # the targets are the same absolute commands: decoding from the moved state gives them back
    got = tf.decode_actions(plain["actions"], plain["state_t"])
    want = tf.decode_actions(ref["actions"], ref["state_t"])
    for hs in HAND_SLICES.values():
        np.testing.assert_allclose(got[:, hs.wrist_pos], want[:, hs.wrist_pos], atol=2e-3)
    np.testing.assert_allclose(plain["point_xyz"], ref["point_xyz"], atol=1e-6), "the act point stays where it is"
    served = tf(raw_sample(cfg, np.random.default_rng(0), training=False))
    served_ref = default_transform(cfg0, tf.norm_stats)(raw_sample(cfg0, np.random.default_rng(0), training=False))
    np.testing.assert_allclose(served["state_t"], served_ref["state_t"]), "never at serving time"


def test_jitter_settings_are_checked():
    cfg = act_point_config(reach=True)
    cfg.inputs.state_jitter_p = 1.5
    with pytest.raises(ValueError, match="state_jitter"):
        cfg.validate()
