"""Metric sinks: a progress bar on stdout, a JSONL file, and TrainerMetrics over Zenoh (optional).

Only rank 0 writes. The bus is optional and never fatal: when the router is unreachable the run
logs one warning and goes on (a monitor that is down must not stop a training run).
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from pathlib import Path
from typing import Any

log = logging.getLogger("egosteer.trainer")


class MetricsSink:
    def __init__(self, run_dir: Path, *, total_steps: int, start_step: int, progress: bool, jsonl: bool,
                 bus_connect: str | None, bus_robot_id: str | None, enabled: bool = True) -> None:
        self.enabled = enabled
        self._file = None
        self._bar = None
        self._node = None
        self._pub = None
        self.published = 0
        if not enabled:
            return
        if jsonl:
            run_dir.mkdir(parents=True, exist_ok=True)
            self._file = open(run_dir / "metrics.jsonl", "a", buffering=1)
        if progress:
            from tqdm import tqdm

            self._bar = tqdm(total=total_steps, initial=start_step, file=sys.stdout, dynamic_ncols=True,
                             disable=not sys.stdout.isatty(), desc="train")
        self._plain = progress and not sys.stdout.isatty()
        if bus_connect:
            self._open_bus(bus_connect, bus_robot_id)

    def _open_bus(self, connect: str, robot_id: str | None) -> None:
        try:
            from shared.bus.config import BusConfig
            from shared.bus.node import Node
            from shared.schemas import TrainerMetrics

            # A client normally retries its router forever; a trainer must not hang at start on a
            # wrong endpoint, so this session gives up after a few seconds (and the run goes on).
            cfg = BusConfig.from_env(connect=connect, robot_id=robot_id, shm=False,
                                     extra={"connect/timeout_ms": 3000, "connect/exit_on_failure": True})
            self._node = Node("trainer", cfg)
            self._node.declare_alive()
            self._pub = self._node.publisher(self._node.topics.trainer_metrics, TrainerMetrics)
        except Exception as e:  # noqa: BLE001 - any bus failure: train on without it
            log.warning("metrics bus at %s unavailable (%s): metrics go to stdout and JSONL only", connect, e)
            self._node = self._pub = None

    def log(self, step: int, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        rec = {"step": step, "time": time.time(), **record}
        if self._file is not None:
            self._file.write(json.dumps(rec, default=_json_default) + "\n")
        short = {k: record[k] for k in ("loss", "act_point/acc", "loss/act_depth", "samples_per_s", "mfu") if k in record}
        if self._bar is not None and not self._plain:
            self._bar.set_postfix({k: f"{v:.4g}" for k, v in short.items()}, refresh=False)
        elif self._plain:
            print(f"step {step} " + " ".join(f"{k}={v:.4g}" for k, v in short.items()), flush=True)
        if self._pub is not None:
            self._publish(step, record)

    def _publish(self, step: int, r: dict[str, Any]) -> None:
        from shared.schemas import TrainerMetrics

        losses = {k.removeprefix("loss/"): float(v) for k, v in r.items()
                  if (k == "loss" or k.startswith("loss/")) and _finite(v)}
        lr = {k.removeprefix("lr/"): float(v) for k, v in r.items() if k.startswith("lr/") and _finite(v)}
        try:
            self._pub.put(TrainerMetrics(
                step=step, losses=losses, lr=lr, samples_per_s=max(0.0, float(r.get("samples_per_s", 0.0))),
                tokens_per_s=max(0.0, float(r.get("tokens_per_s", 0.0))), mfu=max(0.0, float(r.get("mfu", 0.0))),
                data_wait_s=max(0.0, float(r.get("data_wait_s", 0.0))),
            ))
            self.published += 1
        except Exception as e:  # noqa: BLE001
            log.warning("publishing metrics failed (%s); the bus is turned off for this run", e)
            self._pub = None

    def advance(self, n: int = 1) -> None:
        if self._bar is not None:
            self._bar.update(n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        if self._file is not None:
            self._file.close()
        if self._node is not None:
            try:
                self._node.close()
            except Exception:  # noqa: BLE001
                pass


def _finite(v: Any) -> bool:
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


def _json_default(o: Any) -> Any:
    try:
        return float(o)
    except (TypeError, ValueError):
        return str(o)
