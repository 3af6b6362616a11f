"""Two processes under torchrun (gloo, 2-D HSDP mesh on CPU) against one process on the same data.

Rank r of a world of 2 with one data stream sees the same micro-batches as accumulation step r of
one process with two streams, and the model's noise is keyed by the global micro-batch index, so
the losses must agree to float rounding. The run also crosses the backbone-freeze boundary.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from trainer_helpers import REPO, base_config, free_port, read_metrics, subprocess_env

pytestmark = pytest.mark.slow

STEPS = 4


def _write(tmp: Path, name: str, shard_sets, vlm_dir, **over) -> Path:
    cfg = base_config(tmp / name, {"a": shard_sets["a"], "b": shard_sets["b"]}, **{
        "recipe": "pretrain", "optim.steps": STEPS, "optim.batch_size": 4, "optim.freeze_backbone_steps": 2,
        "optim.warmup_steps": 2, "checkpoint.every": STEPS, "log.batch_digest": True, "vlm.path": str(vlm_dir),
        "log.peak_flops": 1e11, **over,
    })
    p = tmp / f"{name}.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def _run(args: list[str], timeout: float = 300) -> None:
    r = subprocess.run(args, cwd=REPO, env=subprocess_env(), capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-5000:]


@pytest.fixture(scope="module")
def single(tmp_path_factory, shard_sets, vlm_dir):
    tmp = tmp_path_factory.mktemp("single")
    cfg = _write(tmp, "one", shard_sets, vlm_dir, **{"data.streams": 2, "data.buffer_size": 16, "optim.grad_accum": 2})
    _run([sys.executable, "-m", "services.trainer.cli", "run", str(cfg)])
    return read_metrics(tmp / "one")


@pytest.mark.parametrize("shard_size", [2, 1], ids=["mesh1x2", "mesh2x1"])
def test_two_processes_match_one(tmp_path, shard_sets, vlm_dir, single, shard_size):
    cfg = _write(tmp_path, "two", shard_sets, vlm_dir,
                 **{"data.streams": 1, "data.buffer_size": 8, "optim.grad_accum": 1, "parallel.shard_size": shard_size})
    _run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_addr=127.0.0.1",
          f"--master_port={free_port()}", "-m", "services.trainer.cli", "run", str(cfg)])
    two = read_metrics(tmp_path / "two")
    assert [r["step"] for r in two] == list(range(1, STEPS + 1))
    for a, b in zip(single, two):
        assert b["digests"] == a["digests"][:1]  # rank 0's micro-batch is the single run's first
        assert b["loss"] == pytest.approx(a["loss"], rel=1e-5, abs=1e-6), a["step"]
        assert b["grad_norm"] == pytest.approx(a["grad_norm"], rel=1e-4), a["step"]
        assert b["backbone_frozen"] == a["backbone_frozen"]
    assert [r["backbone_frozen"] for r in two] == [True, True, False, False]
    # the sharded run's export is a normal, loadable policy checkpoint
    from services.policy.model import load_checkpoint

    load_checkpoint(tmp_path / "two" / "checkpoints" / f"step_{STEPS:06d}" / "policy")
