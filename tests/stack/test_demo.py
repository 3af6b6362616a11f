"""The README's main command: the whole stack from compose.yaml, a trained policy driving an
instructed episode through it in real time, its outcome printed, a clean shutdown."""

import os
import re
import subprocess
import sys

import pytest

pytestmark = [pytest.mark.bus, pytest.mark.slow]


def test_demo_runs_an_instructed_episode_to_its_outcome(repo_root, tmp_path):
    if not (repo_root / "models" / "egosteer-tiny-sim" / "config.json").is_file():
        pytest.skip("models/egosteer-tiny-sim is not in this checkout (the demo would build it first: long)")
    env = dict(os.environ, PYTHONUNBUFFERED="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    rrd = tmp_path / "demo.rrd"
    p = subprocess.run([sys.executable, "-m", "services.cli", "demo", "--episodes", "press_button:10000",
                        "--max-episode-s", "6", "--duration", "1", "--rerun", str(rrd)],
                       cwd=repo_root, env=env, capture_output=True, text=True, timeout=400)
    out = p.stdout + p.stderr
    assert p.returncode == 0, out[-4000:]
    line = next((x for x in out.splitlines() if x.startswith("[demo] episode press_button seed 10000")), None)
    assert line is not None, out[-4000:]
    assert re.search(r"-> (success in [0-9.]+s|timeout|failure)", line), line
    chunks = int(re.search(r"(\d+) chunks", line).group(1))
    # The policy server kept answering the arbiter all episode long. The count depends on the machine's
    # load (2 chunks in 4 s were seen beside a training run), so the bound is low and the episode longer.
    assert chunks >= 3, line
    assert "Instructed episodes" in out and "| `press_button` |" in out
    assert re.search(r"policy/chunk\s", out), "the monitor saw the chunks"
    assert "[demo] OK" in out
    assert rrd.is_file() and rrd.stat().st_size > 10_000, "the Rerun recording holds cameras and chunks"
