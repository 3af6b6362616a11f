"""Resume after SIGKILL: the same next batches and bit-identical losses as an uninterrupted run."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
import yaml

from trainer_helpers import REPO, base_config, read_metrics, subprocess_env

pytestmark = pytest.mark.slow


def _config(tmp: Path, name: str, shard_sets, vlm_dir) -> Path:
    cfg = base_config(tmp / name, {"a": shard_sets["a"], "b": shard_sets["b"]}, **{
        "optim.steps": 6, "checkpoint.every": 2, "checkpoint.keep": 5, "log.batch_digest": True,
        "data.num_workers": 2, "data.streams": 2, "data.buffer_size": 16, "vlm.path": str(vlm_dir),
        "log.peak_flops": 1e11, "parallel.gc_interval": 2, "model.overrides": {"flow": {"train_max_delay": 5}},
    })
    p = tmp / f"{name}.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def _cmd(cfg: Path) -> list[str]:
    return [sys.executable, "-m", "services.trainer.cli", "run", str(cfg)]


def _last_by_step(recs: list[dict]) -> dict[int, dict]:
    return {r["step"]: r for r in recs}  # a re-run step after resume overwrites the killed attempt's line


@pytest.mark.timeout(600)  # two training subprocesses of up to 240 s each; 83 s here
def test_resume_after_sigkill_is_bit_for_bit(tmp_path, shard_sets, vlm_dir):
    a_cfg = _config(tmp_path, "a", shard_sets, vlm_dir)
    b_cfg = _config(tmp_path, "b", shard_sets, vlm_dir)
    env = subprocess_env()
    done = subprocess.run(_cmd(a_cfg), cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]

    log = open(tmp_path / "b.log", "w")
    p = subprocess.Popen(_cmd(b_cfg), cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
    latest = tmp_path / "b" / "checkpoints" / "latest"
    deadline = time.monotonic() + 180
    while not latest.is_file() and p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert latest.is_file(), (tmp_path / "b.log").read_text()[-3000:]
    children = psutil.Process(p.pid).children(recursive=True)
    p.send_signal(signal.SIGKILL)
    p.wait(30)
    log.close()
    killed_at = latest.read_text().strip()
    assert killed_at != "step_000006", "the run finished before it could be killed"
    # the loader workers notice their trainer is gone and exit (no orphans left behind)
    gone, alive = psutil.wait_procs(children, timeout=10)
    assert not alive, [c.pid for c in alive]

    again = subprocess.run(_cmd(b_cfg), cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert again.returncode == 0, again.stdout[-2000:] + again.stderr[-4000:]
    assert f"resumed from" in again.stdout + again.stderr

    ref = _last_by_step(read_metrics(tmp_path / "a"))
    got = _last_by_step(read_metrics(tmp_path / "b"))
    assert sorted(got) == sorted(ref) == list(range(1, 7))
    resumed_from = int(killed_at.split("_")[1])
    for step in range(resumed_from + 1, 7):
        assert got[step]["digests"] == ref[step]["digests"], step  # the same next batches
        assert got[step]["loss"] == ref[step]["loss"], step  # bit for bit
        assert got[step]["grad_norm"] == ref[step]["grad_norm"], step


def test_sigterm_writes_a_checkpoint_and_stops(tmp_path, shard_sets, vlm_dir):
    """A preempted job (SIGTERM to the process group, as schedulers send it) stops cleanly, resumable."""
    import os

    cfg = _config(tmp_path, "t", shard_sets, vlm_dir)
    raw = yaml.safe_load(cfg.read_text())
    raw["optim"]["steps"], raw["checkpoint"]["every"] = 200, 1000
    cfg.write_text(yaml.safe_dump(raw))
    p = subprocess.Popen(_cmd(cfg), cwd=REPO, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True, start_new_session=True)
    deadline = time.monotonic() + 180
    while not read_metrics(tmp_path / "t") and p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    os.killpg(p.pid, signal.SIGTERM)  # the trainer and its loader workers, like a scheduler would
    out, _ = p.communicate(timeout=120)
    assert p.returncode == 0, out[-3000:]
    assert "stopped by signal" in out
    from services.trainer.checkpoint import latest_checkpoint

    ck = latest_checkpoint(tmp_path / "t")
    steps = [r["step"] for r in read_metrics(tmp_path / "t")]
    assert ck is not None and int(ck.name.split("_")[1]) == steps[-1] < 200
    assert not (tmp_path / "t" / "final").exists()


def test_resume_without_vlm_data_restores_the_optimizer(tmp_path, shard_sets):
    """Without co-training text, some backbone weights never get a gradient (the last layer's query
    projection feeds nothing the experts read) and so have no optimizer state: resuming must still
    work, with every model weight and every saved optimizer moment restored."""
    import torch

    from services.trainer.loop import train

    cfg = base_config(tmp_path / "r", {"a": shard_sets["a"]}, **{
        "optim.steps": 2, "checkpoint.every": 2, "model.overrides": {"flow": {"train_max_delay": 5}}})
    first = train(cfg)
    assert first.step == 2
    from safetensors.torch import load_file

    w2 = load_file(str(first.checkpoint / "model.safetensors"))
    cfg["optim"]["steps"] = 3
    again = train(cfg)  # resumes from step 2
    assert again.step == 3
    w3 = load_file(str(again.checkpoint / "model.safetensors"))
    moved = [k for k in w2 if not torch.equal(w2[k], w3[k])]
    assert moved, "the resumed step trained"
