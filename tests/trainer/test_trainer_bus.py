"""Trainer metrics over Zenoh (a real router on loopback); a missing router never stops a run."""

from __future__ import annotations

import threading
import time

import pytest

from services.trainer import train
from trainer_helpers import base_config, free_port, read_metrics


@pytest.mark.bus
def test_metrics_published_as_trainer_metrics(router, robot_id, node, shard_sets, tmp_path):
    from shared.schemas import TrainerMetrics

    got: list[TrainerMetrics] = []
    lock = threading.Lock()

    def on(msg: TrainerMetrics) -> None:
        with lock:
            got.append(msg)

    node.subscribe(node.topics.trainer_metrics, TrainerMetrics, on)
    time.sleep(0.3)
    cfg = base_config(tmp_path / "r", {"a": shard_sets["a"]},
                      **{"log.bus_connect": router, "log.bus_robot_id": robot_id, "log.peak_flops": 1e11})
    train(cfg)
    deadline = time.monotonic() + 5
    while len(got) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert [m.step for m in got] == [1, 2]
    m = got[-1]
    assert {"loss", "cfm", "wm"} <= set(m.losses) and m.samples_per_s > 0 and m.mfu > 0
    assert set(m.lr) == {"backbone", "action_expert", "world_model"}


def test_unreachable_bus_does_not_stop_training(shard_sets, tmp_path):
    cfg = base_config(tmp_path / "r", {"a": shard_sets["a"]},
                      **{"log.bus_connect": f"tcp/127.0.0.1:{free_port()}", "log.peak_flops": 1e11})
    t0 = time.monotonic()
    out = train(cfg)
    assert out.step == 2 and len(read_metrics(tmp_path / "r")) == 2
    assert time.monotonic() - t0 < 60
