"""The policy server on a real Zenoh router (loopback): chunks over the bus, refusals, no blocking."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from policy_helpers import NEUTRAL_STATE, act_point_config, randomize_zero_init
from services.policy.client import PolicyClient, PolicyRefused, chunk_to_absolute, committed_prefix
from services.policy.model import build_model, default_transform, get_config, save_checkpoint
from shared.schemas import CameraFrameMeta

pytestmark = pytest.mark.bus

K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])


@pytest.fixture(scope="module")
def ckpt_dir(tmp_path_factory):
    cfg = get_config("egosteer-tiny")
    cfg.flow.train_max_delay = 5
    model = build_model(cfg, seed=0)
    randomize_zero_init(model)
    return save_checkpoint(tmp_path_factory.mktemp("srv") / "tiny", model, default_transform(cfg), include_world_model=False)


@contextlib.contextmanager
def _serve(bus_cfg, node, checkpoint):
    """PolicyService through the standard service runner, in a thread of this process."""
    from services.policy.server import PolicyService
    from shared.service import run_service

    stop = threading.Event()
    holder = {}

    def factory(n, **kw):
        holder["svc"] = PolicyService(n, **kw)
        return holder["svc"]

    factory.name = "policy"
    th = threading.Thread(
        target=run_service, args=(factory, bus_cfg), daemon=True,
        kwargs=dict(stop=stop, install_signals=False, checkpoint=str(checkpoint), device="cpu",
                    num_steps=3, max_frame_age_s=0.4),
    )
    th.start()
    assert node.wait_for(["policy"], timeout=60) == []
    try:
        yield holder["svc"]
    finally:
        stop.set()
        th.join(30)
    assert not th.is_alive()


@pytest.fixture()
def server(bus_cfg, node, ckpt_dir):
    with _serve(bus_cfg, node, ckpt_dir) as svc:
        yield svc


class Streamer:
    """Publishes head and chest RGB frames (and with ``depth_mm``, head depth frames of that many
    millimetres everywhere) at 20 Hz in a thread, like the simulator."""

    def __init__(self, node, cams=("head", "chest"), depth_mm: int | None = None) -> None:
        self.pubs = {c: node.frame_publisher(node.topics.camera_rgb(c)) for c in cams}
        self.depth_mm = depth_mm
        self.depth_pub = node.frame_publisher(node.topics.camera_depth("head")) if depth_mm is not None else None
        self.stop = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        rng = np.random.default_rng(0)
        seq = 0
        while not self.stop.wait(0.05):
            seq += 1
            for cam, pub in self.pubs.items():
                img = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
                pub.put(img, CameraFrameMeta(seq=seq, camera=cam, width=320, height=240, encoding="rgb8", K=K))
            if self.depth_pub is not None:
                self.depth_pub.put(np.full((240, 320), self.depth_mm, np.uint16),
                                   CameraFrameMeta(seq=seq, camera="head", width=320, height=240, encoding="depth16mm", K=K))

    def __enter__(self):
        self.th.start()
        time.sleep(0.4)
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.th.join(5)


def _wait(pred, timeout=10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return False


def test_chunks_over_the_bus_with_the_rtc_prefix(server, node):
    client = PolicyClient(node, timeout=5.0)
    with Streamer(node):
        client.set_instruction("pick up the cup")
        assert _wait(lambda: client.status()["details"]["instruction"] == "pick up the cup")
        client.request(step=0, state=NEUTRAL_STATE)
        first = client.wait_chunk(start_step=0, timeout=30)
        assert first is not None and first.delay == 0 and first.horizon == 32
        assert first.instruction == "pick up the cup" and first.model_id.startswith("tiny@")
        assert first.timing.backbone_ms > 0 and first.timing.denoise_ms > 0 and first.obs_stamp_ns > 0

        # the RTC schedule: at step 8 the robot is committed to the first chunk's steps 8..11
        prefix = committed_prefix(first, step=8, delay=4)
        client.request(step=8, state=chunk_to_absolute(first)[7], delay=4, prefix=prefix)
        second = client.wait_chunk(start_step=8, timeout=30)
        assert second is not None and second.delay == 4 and second.chunk_id > first.chunk_id
        np.testing.assert_allclose(chunk_to_absolute(second)[:4], prefix, atol=1e-5)
        np.testing.assert_array_equal(second.actions[:4], second.prefix)

    st = client.status()
    assert st["service"] == "policy" and st["state"] == "running"
    d = st["details"]
    assert d["published"] == 2 and d["max_delay"] == 5 and d["device"] == "cpu"
    assert set(d["last_timing_ms"]) == {"preprocess_ms", "backbone_ms", "denoise_ms", "total_ms"}


def test_a_depth_locator_checkpoint_reads_the_head_depth_frames_from_the_bus(bus_cfg, node, tmp_path):
    """act_point.locator_depth: the server subscribes to sim/camera/head/depth and the chunks read it."""
    cfg = act_point_config(teacher_p=0.0, reach=True)
    model = build_model(cfg, seed=0)
    randomize_zero_init(model)
    model.enable_locator(depth=True)
    ck = save_checkpoint(tmp_path / "depth", model, default_transform(model.config), include_world_model=False)
    with _serve(bus_cfg, node, ck) as svc, Streamer(node):
        client = PolicyClient(node, timeout=5.0)
        client.set_instruction("pick up the cup")
        assert _wait(lambda: client.status()["details"]["instruction"] == "pick up the cup")
        client.request(step=0, state=NEUTRAL_STATE)
        assert client.wait_chunk(start_step=0, timeout=30) is not None, "no depth yet: still served"
        assert svc.runtime.counts["depth_missing"] == 1
        with Streamer(node, cams=(), depth_mm=850):
            assert _wait(lambda: svc.runtime.counts["depth_frames"] > 0)
            client.request(step=8, state=NEUTRAL_STATE)
            assert client.wait_chunk(start_step=8, timeout=30) is not None
        assert svc.runtime.counts["depth_missing"] == 1, "the second chunk read the depth frames"
        assert abs(float(svc.runtime._depth[1].mean()) - 0.85) < 1e-6, "millimetres read as metres"
        pub = node.frame_publisher(node.topics.camera_depth("head"))
        meta = dict(camera="head", width=320, height=240, K=K)
        pub.put(np.full((240, 320, 3), 1, np.uint8), CameraFrameMeta(seq=2, encoding="rgb8", **meta))
        assert _wait(lambda: svc.runtime.rejects["bad_depth"] == 1), "an RGB frame on the depth topic is refused"


def test_refusals_are_answered_and_counted(server, node):
    client = PolicyClient(node, timeout=5.0)
    with pytest.raises(PolicyRefused) as e:
        client.request(step=0, state=NEUTRAL_STATE)
    assert e.value.cause == "no_instruction"
    client.set_instruction("pick up the cup")
    assert _wait(lambda: client.status()["details"]["instruction"] is not None)
    with pytest.raises(PolicyRefused) as e:
        client.request(step=0, state=NEUTRAL_STATE, delay=6, prefix=np.stack([NEUTRAL_STATE] * 6))
    assert e.value.cause == "delay_too_large"
    with pytest.raises(PolicyRefused) as e:
        client.request(step=0, state=np.full(48, np.nan))
    assert e.value.cause == "bad_request"  # refused client-side, never sent
    # a request naming another robot (sent raw, as a confused peer would)
    params = {"robot_id": "robot-b", "step": 0, "state": NEUTRAL_STATE.tolist()}
    reply = node.rpc(node.topics.rpc("policy"), "infer", params, timeout=5)
    assert reply.ok and reply.result["accepted"] is False and reply.result["cause"] == "unknown_robot"
    reply = node.rpc(node.topics.rpc("policy"), "infer", {"step": "x"}, timeout=5)
    assert reply.result["cause"] == "bad_request"
    # an over-budget instruction clears the task
    client.set_instruction("go " * 500)
    assert _wait(lambda: client.status()["details"]["instruction"] is None)
    # no frames at all: accepted (cheap checks pass) but no chunk is built; counted
    client.set_instruction("pick up the cup")
    assert _wait(lambda: client.status()["details"]["instruction"] is not None)
    client.request(step=0, state=NEUTRAL_STATE)
    assert client.wait_chunk(start_step=0, timeout=1.0) is None
    rejects = client.status()["rejects"]
    for cause in ("no_instruction", "delay_too_large", "unknown_robot", "bad_request", "bad_instruction", "missing_frames"):
        assert rejects.get(cause, 0) >= 1, (cause, rejects)


def test_stale_and_bad_frames(server, node):
    client = PolicyClient(node, timeout=5.0)
    client.set_instruction("pick up the cup")
    pub = node.frame_publisher(node.topics.camera_rgb("head"))
    pub.put(np.zeros((240, 320), np.uint8), CameraFrameMeta(camera="head", width=320, height=240, encoding="mono8", K=K))
    assert _wait(lambda: client.status()["rejects"].get("bad_frame", 0) >= 1)
    with Streamer(node):
        pass
    time.sleep(0.6)  # older than max_frame_age_s = 0.4
    client.request(step=0, state=NEUTRAL_STATE)
    assert client.wait_chunk(start_step=0, timeout=1.0) is None
    assert _wait(lambda: client.status()["rejects"].get("stale_frames", 0) >= 1)


def test_bus_callbacks_never_wait_for_inference(server, node):
    """With a 1 s inference, RPCs still answer at once and a newer request supersedes the queued one."""
    real = server.runtime.infer
    started = threading.Event()

    def slow(req):
        started.set()
        time.sleep(1.0)
        return real(req)

    server.runtime.infer = slow
    client = PolicyClient(node, timeout=5.0)
    with Streamer(node):
        client.set_instruction("pick up the cup")
        assert _wait(lambda: client.status()["details"]["instruction"] is not None)
        client.request(step=0, state=NEUTRAL_STATE)
        assert started.wait(5)
        t0 = time.monotonic()
        client.request(step=8, state=NEUTRAL_STATE)
        client.request(step=16, state=NEUTRAL_STATE)  # replaces step 8 in the mailbox
        st = client.status()
        elapsed = time.monotonic() - t0
        assert elapsed < 0.5, elapsed
        assert st["details"]["busy"] and st["details"]["pending"]
        assert client.wait_chunk(start_step=16, timeout=30) is not None
    assert client.wait_chunk(start_step=8, timeout=0.2) is None
    assert client.status()["rejects"].get("superseded", 0) == 1


def test_benchmark_times_chunks_under_load_and_serves_nothing(server, node):
    """``benchmark``: the latency a sim-clocked stack paces itself on; no chunk reaches the robot and
    the episode's state history, chunk ids and counters stay as they were."""
    client = PolicyClient(node, timeout=5.0)
    with pytest.raises(PolicyRefused) as e:  # no frames yet: the run fails with infer's cause
        client.benchmark(2, timeout=30)
    assert e.value.cause == "missing_frames"
    reply = node.rpc(node.topics.rpc("policy"), "benchmark", {"n": 0}, timeout=5)
    assert reply.ok and reply.result["accepted"] is False and reply.result["cause"] == "bad_request"
    with Streamer(node):
        client.set_instruction("pick up the cup")
        assert _wait(lambda: client.status()["details"]["instruction"] == "pick up the cup")
        client.request(step=0, state=NEUTRAL_STATE)
        first = client.wait_chunk(start_step=0, timeout=30)
        assert first is not None
        states_before = dict(server.runtime.states.states)
        received = client.received
        b = client.benchmark(3, timeout=60)
        assert b["state"] == "done" and b["n"] == 3 and len(b["total_ms"]) == 3
        assert 0 < b["median_ms"] <= b["p90_ms"] <= b["max_ms"] == max(b["total_ms"])
        time.sleep(0.3)
        assert client.received == received  # nothing was published
        assert server.runtime.states.states.keys() == states_before.keys()
        client.request(step=8, state=chunk_to_absolute(first)[7], delay=4, prefix=committed_prefix(first, 8, 4))
        second = client.wait_chunk(start_step=8, timeout=30)
        assert second is not None and second.chunk_id == first.chunk_id + 1
    d = client.status()["details"]
    assert d["published"] == 2 and d["chunks"] == 2 and d["benchmark"]["id"] >= 2
    assert d["recent_total_ms"]["n"] == 2 and d["recent_total_ms"]["p90_ms"] > 0


def test_server_process_refuses_a_bad_checkpoint_and_stops_on_sigterm(tmp_path, router, robot_id, ckpt_dir, node):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text("{}")
    r = subprocess.run([sys.executable, "-m", "services.policy.server", "--checkpoint", str(bad)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "missing model.safetensors, tokenizer.json, norm_stats.json" in r.stderr

    env_cmd = [sys.executable, "-m", "services.policy.server", "--checkpoint", str(ckpt_dir),
               "--connect", router, "--robot-id", robot_id, "--device", "cpu"]
    p = subprocess.Popen(env_cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert node.wait_for(["policy"], timeout=90) == [], p.stdout.read() if p.poll() is not None else ""
        p.terminate()
        assert p.wait(30) == 0
    finally:
        if p.poll() is None:
            p.kill()


def test_client_needs_neither_torch_nor_the_model():
    code = ("import sys, services.policy.client, services.policy.protocol; "
            "bad = [m for m in ('torch', 'transformers', 'services.policy.model') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
