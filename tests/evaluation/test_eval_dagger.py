"""A DAgger round records only the intervention segments."""

import numpy as np
import pytest

from services.evaluation.dagger import crop, dagger_round, segments


def test_segments_and_crop():
    flags = np.array([0, 1, 1, 1, 0, 0, 1, 1, 1, 1, 1, 0, 1], bool)
    assert segments(flags, min_len=3) == [(1, 4), (6, 11)]
    assert segments(flags, min_len=1) == [(1, 4), (6, 11), (12, 13)]
    from shared.episode import Episode

    T = 13
    ep = Episode(key="ep", K=np.eye(3), T_c_w=np.tile(np.eye(4), (T, 1, 1)), state=np.arange(T * 48, dtype=np.float32).reshape(T, 48),
                 action=np.zeros((T, 48), np.float32), hand_valid=np.ones((T, 2), bool),
                 timestamps_ns=np.arange(T, dtype=np.int64) * 33_333_333, fps=30.0)
    seg = crop(ep, 6, 11, "i1")
    seg.validate()
    assert len(seg) == 5 and np.array_equal(seg.state, ep.state[6:11]) and seg.timestamps_ns[0] == 0
    assert "." not in seg.key and seg.source["dagger_segment"] == [6, 11]


@pytest.mark.slow
def test_round_writes_only_intervention_frames(tmp_path):
    from services.policy.model import build_model, default_transform, get_config, save_checkpoint
    from services.teleop.scripted.operator import InterventionPlan
    from shared.episode import read_shard

    cfg = get_config("egosteer-tiny")
    cfg.flow.train_max_delay = 5
    ck = save_checkpoint(tmp_path / "ck", build_model(cfg, seed=0), default_transform(cfg))
    attempts = []
    with pytest.raises(ValueError, match="unknown approach"):
        dagger_round(ck, ["pick_up_object"], 1, tmp_path / "never", approach="dive")
    s = dagger_round(ck, ["pick_up_object"], 1, tmp_path / "dagger", seed0=20_000, approach="sweep",
                     plan=InterventionPlan(on_stall=True, stall_s=1.5, max_interventions=1), on_attempt=attempts.append)
    assert s.attempts == 1 and s.interventions >= 1, "an untrained policy stalls, so the operator takes over"
    eps = list(read_shard(s.shards[0]))
    assert len(eps) == s.segments >= 1
    assert sum(len(e) for e in eps) == s.segment_frames
    assert s.policy_frames > 0, "the policy-driven frames exist but were not written"
    start, end = eps[0].source["dagger_segment"]
    assert end - start == len(eps[0])
    from services.teleop.recorder import read_robot_shard

    robot = read_robot_shard(s.shards[0], decode_rgb=True)
    assert robot[0].intervention.all(), "only operator-driven frames"
    assert robot[0].robot["status"]["approach"] == "sweep", "the correcting operator's manner is recorded"
    assert robot[0].chest_rgb is not None and len(robot[0].chest_rgb) == len(eps[0]), \
        "the policy sees the chest camera, so its refinement data must carry it"
    assert robot[0].act_point is not None and len(robot[0].act_point) == len(eps[0]), \
        "the act-point label is cut with the segment (the trainer's loader rejects a longer one)"


@pytest.mark.slow
def test_a_correction_that_fails_is_not_written_unless_asked(tmp_path):
    """The operator takes over half a second before the time limit, so its correction cannot finish:
    a failed correction is a wrong label, dropped and counted, and kept only on request. On
    `close_laptop`, whose only end before the limit is success: on `press_button` an untrained policy
    can press a wrong button first, and whether it does depends on the CPU type (session 28)."""
    from services.policy.model import build_model, default_transform, get_config, save_checkpoint
    from services.teleop.scripted.operator import InterventionPlan

    cfg = get_config("egosteer-tiny")
    cfg.flow.train_max_delay = 5
    ck = save_checkpoint(tmp_path / "ck", build_model(cfg, seed=0), default_transform(cfg))
    late = InterventionPlan(at=(24.5,), on_stall=False, max_interventions=1)
    s = dagger_round(ck, ["close_laptop"], 1, tmp_path / "drop", seed0=20_000, plan=late, image_size=(64, 48))
    assert s.attempts == 1 and s.interventions == 1 and s.successes == 0
    assert s.failed_segments == 1 and s.segments == 0 and s.segment_frames == 0 and not s.shards
    assert s.per_task["close_laptop"]["failed_segments"] == 1
    k = dagger_round(ck, ["close_laptop"], 1, tmp_path / "keep", seed0=20_000, plan=late,
                     keep_failed=True, image_size=(64, 48))
    assert k.failed_segments == 0 and k.segments == 1 and 12 <= k.segment_frames <= 16, "0.5 s at 30 Hz"


@pytest.mark.slow
def test_a_round_in_two_workers_writes_the_same_segments(tmp_path):
    """`egosteer dagger-round --workers 2`: each worker takes a range of the seeds and writes its own
    shards; the round's attempts, interventions and segments are those of one process."""
    from services.evaluation.dagger import dagger_round
    from services.policy.model import build_model, default_transform, get_config, save_checkpoint
    from services.teleop.scripted.operator import InterventionPlan
    from shared.episode import read_shard

    cfg = get_config("egosteer-tiny")
    cfg.flow.train_max_delay = 5
    ck = save_checkpoint(tmp_path / "ck", build_model(cfg, seed=0), default_transform(cfg))
    plan = InterventionPlan(on_stall=True, stall_s=1.0, handback_after=1.0, max_interventions=1)
    kw = dict(seed0=20_000, plan=plan, image_size=(64, 48))
    one = dagger_round(ck, ["press_button"], 2, tmp_path / "one", **kw)
    notes = []
    two = dagger_round(ck, ["press_button"], 2, tmp_path / "two", workers=2, on_attempt=notes.append, **kw)
    assert sorted((n.task, n.seed) for n in notes) == [("press_button", 20_000), ("press_button", 20_001)]
    for f in ("attempts", "successes", "interventions", "segments", "segment_frames", "failed_segments", "policy_frames"):
        assert getattr(two, f) == getattr(one, f), f
    assert two.per_task == one.per_task
    assert [p.split("/")[-1].rsplit("-", 1)[0] for p in two.shards] == ["dagger-w0", "dagger-w1"][:len(two.shards)]

    def segs(shards):
        return sorted((e.key, len(e)) for s in shards for e in read_shard(s))

    assert segs(two.shards) == segs(one.shards) and one.segments >= 1
