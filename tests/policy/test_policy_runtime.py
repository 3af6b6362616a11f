"""The policy's library core, in process (no bus): chunks, the RTC prefix, and every bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from policy_helpers import NEUTRAL_STATE, randomize_zero_init
from services.policy.model import build_model, default_transform, get_config, save_checkpoint
from services.policy.protocol import InferenceRequest, RequestError
from services.policy.runtime import FrameHistory, PolicyRuntime, StateHistory, _Frame
from shared.layout import ROTATION_MASK, to_absolute, to_relative

K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture(scope="module")
def ckpt_dir(tmp_path_factory):
    cfg = get_config("egosteer-tiny")
    cfg.flow.train_max_delay = 5
    model = build_model(cfg, seed=0)
    randomize_zero_init(model)
    d = tmp_path_factory.mktemp("policy") / "tiny"
    return save_checkpoint(d, model, default_transform(cfg), include_world_model=False)


@pytest.fixture()
def rt(ckpt_dir):
    clock = FakeClock()
    r = PolicyRuntime(ckpt_dir, robot_id="sim0", device="cpu", clock=clock, num_steps=3)
    r.fake_clock = clock
    return r


def feed(rt, cams=("head", "chest"), seconds=5.0, fps=10.0, shape=(240, 320, 3)):
    rng = np.random.default_rng(0)
    n = int(seconds * fps)
    for i in range(n):
        rt.fake_clock.t += 1.0 / fps
        for c in cams:
            rt.observe_frame(c, rng.integers(0, 255, shape, dtype=np.uint8), K, stamp_ns=i + 1)


def request(step=0, delay=0, state=NEUTRAL_STATE, robot="sim0", **kw):
    # drift positions and fingertips only: a 6D rotation must stay orthonormal to round-trip exactly
    drift = 0.001 * np.arange(delay)[:, None] * ~ROTATION_MASK
    prefix = np.stack([state] * delay) + drift if delay else np.zeros((0, 48))
    return InferenceRequest(robot_id=robot, step=step, state=state, delay=delay, prefix=prefix, **kw)


def test_chunk_fields_and_committed_prefix(rt):
    feed(rt)
    rt.set_instruction("pick up the cup")
    req = request(step=120, delay=4)
    chunk = rt.infer(req)
    assert (chunk.start_step, chunk.delay, chunk.horizon) == (120, 4, 32)
    assert chunk.actions.shape == (32, 48) and chunk.prefix.shape == (4, 48)
    assert chunk.instruction == "pick up the cup" and chunk.model_id.startswith("tiny@")
    np.testing.assert_array_equal(chunk.actions[:4], chunk.prefix)
    # the prefix is the request's committed absolute actions, made relative to the reference state
    np.testing.assert_allclose(to_absolute(chunk.reference_state.astype(float), chunk.prefix.astype(float)),
                               req.prefix, atol=1e-5)
    np.testing.assert_allclose(chunk.reference_state, NEUTRAL_STATE, atol=1e-6)
    t = chunk.timing
    assert t.preprocess_ms > 0 and t.backbone_ms > 0 and t.denoise_ms > 0
    assert t.total_ms >= t.backbone_ms + t.denoise_ms
    assert chunk.obs_stamp_ns == 50  # the newest head frame
    again = rt.infer(request(step=128, delay=0))
    assert again.chunk_id == chunk.chunk_id + 1 and again.prefix.shape == (0, 48)
    st = rt.status()
    assert st["chunks"] == 2 and st["max_delay"] == 5 and st["mean_timing_ms"]["total_ms"] > 0


def test_refusals_are_counted_by_cause(rt):
    with pytest.raises(RequestError, match="unknown_robot"):
        rt.infer(request(robot="other"))
    with pytest.raises(RequestError, match="delay_too_large"):
        rt.infer(request(delay=6))
    with pytest.raises(RequestError, match="no_instruction"):
        rt.infer(request())
    rt.set_instruction("pick up the cup")
    with pytest.raises(RequestError, match="missing_frames"):
        rt.infer(request())
    feed(rt, cams=("head",), seconds=1)
    rt.fake_clock.t += 0.6
    with pytest.raises(RequestError, match="stale_frames"):
        rt.infer(request())
    assert rt.rejects == {"unknown_robot": 1, "delay_too_large": 1, "no_instruction": 1,
                          "missing_frames": 1, "stale_frames": 1}


def test_bad_instructions_clear_the_task(rt):
    feed(rt)
    rt.set_instruction("pick up the cup")
    for bad in ("", "   ", "word " * 200):
        with pytest.raises(RequestError, match="bad_instruction"):
            rt.set_instruction(bad)
        assert rt.instruction is None
        with pytest.raises(RequestError, match="no_instruction"):
            rt.infer(request())
        rt.set_instruction("pick up the cup")
    assert rt.rejects["bad_instruction"] == 3
    # a per-request instruction overrides the topic
    assert rt.infer(request(instruction="open the drawer")).instruction == "open the drawer"


def test_bad_requests_and_frames():
    for kw, cause in (
        (dict(state=np.full(48, np.nan)), "bad_request"),
        (dict(state=np.zeros(47)), "bad_request"),
        (dict(step=-1), "bad_request"),
        (dict(delay=40), "delay_too_large"),
        (dict(robot=""), "bad_request"),
    ):
        with pytest.raises(RequestError) as e:
            request(**kw)
        assert e.value.cause == cause
    with pytest.raises(RequestError, match="bad_request"):
        InferenceRequest(robot_id="sim0", step=0, state=NEUTRAL_STATE, delay=2, prefix=np.zeros((1, 48)))
    with pytest.raises(RequestError, match="unknown fields"):
        InferenceRequest.from_params({"robot_id": "sim0", "step": 0, "state": [0.0] * 48, "evil": 1})
    r = request(step=3, delay=2, instruction="x")
    assert InferenceRequest.from_params(r.to_params()).to_params() == r.to_params()


def test_bad_frames_are_dropped_and_counted(rt):
    assert not rt.observe_frame("head", np.zeros((10, 10), np.uint8), K)
    assert not rt.observe_frame("head", np.zeros((10, 10, 3), np.float32), K)
    assert not rt.observe_frame("head", np.zeros((10, 10, 3), np.uint8), np.full((3, 3), np.nan))
    assert not rt.observe_frame("head", np.zeros((10, 10, 3), np.uint8), K, encoding="mono8")
    assert not rt.observe_frame("wrist", np.zeros((10, 10, 3), np.uint8), K)
    assert rt.rejects["bad_frame"] == 4 and rt.counts["frames_ignored"] == 1
    assert rt.frames["head"].latest is None


def test_stale_chest_camera_is_left_out(rt):
    rt.set_instruction("pick up the cup")
    feed(rt, cams=("head", "chest"), seconds=1)
    both = rt.transform(rt._observation(request())[0])
    for _ in range(10):  # chest goes silent for 1 s while the head keeps streaming
        rt.fake_clock.t += 0.1
        rt.observe_frame("head", np.zeros((240, 320, 3), np.uint8), K)
    sample, _, _ = rt._observation(request())
    assert set(sample["images"]) == {"head"}
    assert rt.counts["camera_skipped_stale/chest"] == 1
    assert len(rt.transform(sample)["input_ids"]) < len(both["input_ids"])
    rt.infer(request())


def test_history_sampling():
    fh = FrameHistory(keep_s=3.0, period_s=0.1)
    for i in range(101):  # 10 s at 10 Hz
        fh.add(_Frame(t=i * 0.1, image=np.zeros((1, 1, 3), np.uint8), K=K, stamp_ns=i))
    picked = fh.sample([3.0, 2.0, 1.0, 0.0])
    assert [f.stamp_ns for f in picked] == [70, 80, 90, 100]
    assert len(fh.history) <= 33  # bounded memory
    fresh = FrameHistory(keep_s=3.0, period_s=0.1)
    fresh.add(_Frame(t=0.0, image=np.zeros((1, 1, 3), np.uint8), K=K, stamp_ns=1))
    assert [f.stamp_ns for f in fresh.sample([3.0, 0.0])] == [1, 1]  # clamped at the start

    # A simulator at a quarter of real time: frames 0.4 s apart on the wall clock, 0.1 s in the scene.
    # The history is spaced on the scene's clock (1 s back = 10 frames back, as in training), and a
    # reset (scene time going back) drops the old scene's frames.
    slow = FrameHistory(keep_s=1.0, period_s=0.5)
    for i in range(31):
        slow.add(_Frame(t=i * 0.4, image=np.zeros((1, 1, 3), np.uint8), K=K, stamp_ns=i, scene_t=i * 0.1))
    assert [f.stamp_ns for f in slow.sample([1.0, 0.0])] == [20, 30]
    slow.add(_Frame(t=12.4, image=np.zeros((1, 1, 3), np.uint8), K=K, stamp_ns=99, scene_t=0.0))
    assert [f.stamp_ns for f in slow.sample([1.0, 0.0])] == [99, 99]

    sh = StateHistory(keep_steps=200)
    for s in range(0, 200, 8):
        sh.add(s, np.full(48, float(s)))
    states, valid = sh.sample(192, 30, 4, 4)
    assert valid.all() and states[:, 0].tolist() == [104.0, 128.0, 160.0, 192.0]  # 132 is 4 from both 128 and 136
    sh.add(5, np.full(48, 5.0))  # the step went backwards: a new episode
    states, valid = sh.sample(5, 30, 4, 4)
    assert valid.tolist() == [False, False, False, True] and list(sh.states) == [5]


def test_missing_proprio_history_uses_the_mask_token(rt):
    """Requests started mid-episode have no older states: those frames are marked invalid."""
    feed(rt)
    rt.set_instruction("pick up the cup")
    sample, valid, _ = rt._observation(request(step=300))
    assert valid.tolist() == [False, False, False, True]
    rt.infer(request(step=308))
    _, valid, _ = rt._observation(request(step=330))
    assert valid.tolist() == [False, False, True, True]


def test_relative_prefix_matches_layout(rt):
    feed(rt)
    rt.set_instruction("pick up the cup")
    rng = np.random.default_rng(5)
    state = NEUTRAL_STATE.copy()
    prefix = np.stack([NEUTRAL_STATE] * 3)
    prefix[:, :3] += rng.normal(size=(3, 3)) * 0.01
    chunk = rt.infer(InferenceRequest(robot_id="sim0", step=10, state=state, delay=3, prefix=prefix))
    np.testing.assert_allclose(chunk.prefix, to_relative(state, prefix), atol=1e-6)


def test_noise_scale_zero_gives_deterministic_chunks_and_bad_scales_are_refused(ckpt_dir):
    """noise_scale=0 integrates from eps = 0: the same request gives the same chunk every time,
    while the default scale (1) draws fresh noise per request."""
    def runtime(**kw):
        clock = FakeClock()
        r = PolicyRuntime(ckpt_dir, robot_id="sim0", device="cpu", clock=clock, num_steps=3, **kw)
        r.fake_clock = clock
        feed(r)
        r.set_instruction("pick up the cup")
        return r

    det = runtime(noise_scale=0.0)
    a, b = det.infer(request(step=120, delay=4)), det.infer(request(step=120, delay=4))
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.actions[:4], a.prefix)  # the committed prefix still holds
    assert det.status()["noise_scale"] == 0.0
    rnd = runtime()
    c, d = rnd.infer(request(step=120, delay=4)), rnd.infer(request(step=120, delay=4))
    assert np.abs(c.actions[4:] - d.actions[4:]).max() > 1e-4
    assert rnd.status()["noise_scale"] == 1.0
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="noise_scale"):
            PolicyRuntime(ckpt_dir, device="cpu", noise_scale=bad)


def test_condition_steps_conditions_on_the_first_committed_steps_and_pastes_the_rest(ckpt_dir):
    """condition_steps=k: the chunk is the one a request committing only its first k steps gets, with
    the whole committed prefix pasted over its first steps; k=0 is the naive mode; k < 0 is refused."""
    def runtime(**kw):
        clock = FakeClock()
        r = PolicyRuntime(ckpt_dir, robot_id="sim0", device="cpu", clock=clock, num_steps=3, noise_scale=0.0, **kw)
        r.fake_clock = clock
        feed(r)
        r.set_instruction("pick up the cup")
        return r

    full, two, zero, naive = runtime(), runtime(condition_steps=2), runtime(condition_steps=0), runtime(prefix_mode="naive")
    req = request(step=120, delay=4)
    short = dataclasses.replace(req, delay=2, prefix=req.prefix[:2])
    a = two.infer(req)
    ref = full.infer(short)
    np.testing.assert_array_equal(a.actions[:4], a.prefix)  # all four committed steps still hold
    np.testing.assert_allclose(a.actions[4:], ref.actions[4:], atol=1e-6)
    assert np.abs(a.actions[4:] - full.infer(req).actions[4:]).max() > 1e-4  # conditioning on 4 differs
    np.testing.assert_allclose(zero.infer(req).actions, naive.infer(req).actions, atol=1e-6)
    assert two.status()["condition_steps"] == 2 and full.status()["condition_steps"] is None
    with pytest.raises(ValueError, match="condition_steps"):
        PolicyRuntime(ckpt_dir, device="cpu", condition_steps=-1)


def test_guided_mode_follows_the_previous_plan_after_the_committed_prefix(ckpt_dir):
    """prefix_mode="guided" (inference-time RTC): with no earlier plan the chunk is the naive one; the
    next chunk starts with the committed prefix exactly and stays nearer the earlier plan over the
    overlap than the naive chunk does; a prefix that left that plan, or a reset, drops it."""
    def runtime(mode):
        clock = FakeClock()
        r = PolicyRuntime(ckpt_dir, robot_id="sim0", device="cpu", clock=clock, num_steps=3, noise_scale=0.0,
                          prefix_mode=mode)
        r.fake_clock = clock
        feed(r)
        r.set_instruction("pick up the cup")
        return r

    guided, naive = runtime("guided"), runtime("naive")
    first = guided.infer(request(step=120))
    np.testing.assert_allclose(first.actions, naive.infer(request(step=120)).actions, atol=1e-6)
    plan = to_absolute(first.reference_state.astype(np.float64), first.actions.astype(np.float64))
    req = dataclasses.replace(request(step=128, delay=4), prefix=plan[8:12])
    g, n = guided.infer(req), naive.infer(req)
    np.testing.assert_allclose(g.actions[:4], g.prefix, atol=1e-6)  # the committed steps, pasted
    ref = to_relative(g.reference_state.astype(np.float64), plan[12:20])  # the old plan at steps 4..11
    err_g, err_n = np.abs(g.actions[4:12] - ref).mean(), np.abs(n.actions[4:12] - ref).mean()
    assert err_g < 0.7 * err_n, (err_g, err_n)
    assert guided.status()["prefix_mode"] == "guided"

    moved = dataclasses.replace(req, step=136, prefix=plan[16:20] + 0.05 * ~ROTATION_MASK)  # 5 cm off the plan
    fresh = runtime("guided")
    np.testing.assert_allclose(guided.infer(moved).actions, fresh.infer(moved).actions, atol=1e-5)
    guided.reset()
    feed(guided)
    guided.set_instruction("pick up the cup")
    np.testing.assert_allclose(guided.infer(request(step=200)).actions, naive.infer(request(step=200)).actions,
                               atol=1e-6)


def test_benchmark_leaves_the_episode_exactly_as_it_was(ckpt_dir):
    """A benchmark between two requests changes nothing the robot gets: the second chunk (noise
    drawn from the seeded stream, proprio history from the states) is bit-identical to a run
    without it, and so are its id and the counters; only the timing comes back."""
    runs = []
    for with_benchmark in (False, True):
        clock = FakeClock()
        r = PolicyRuntime(ckpt_dir, robot_id="sim0", device="cpu", clock=clock, num_steps=3, noise_scale=1.0, seed=7)
        r.fake_clock = clock
        feed(r)
        r.set_instruction("pick up the cup")
        a = r.infer(request(step=0))
        if with_benchmark:
            b = r.benchmark(3)
            assert b["n"] == 3 and 0 < b["median_ms"] <= b["p90_ms"] <= b["max_ms"]
            with pytest.raises(RequestError, match="benchmark n"):
                r.benchmark(0)
        c = r.infer(request(step=8, delay=4, state=to_absolute(a.reference_state, a.actions)[7]))
        runs.append((a, c, dict(r.counts), r.recent_latency()["n"]))
    (a0, c0, counts0, n0), (a1, c1, counts1, n1) = runs
    np.testing.assert_array_equal(c0.actions, c1.actions)
    assert c0.chunk_id == c1.chunk_id == 1 and counts0 == counts1 and n0 == n1 == 2


def test_benchmark_needs_what_infer_needs(rt):
    with pytest.raises(RequestError) as e:
        rt.benchmark(1)
    assert e.value.cause == "missing_frames"
    feed(rt)
    b = rt.benchmark(1)  # no instruction yet, no state yet: a neutral pose and a stand-in text
    assert b["n"] == 1 and b["total_ms"][0] > 0 and rt.counts["chunks"] == 0
