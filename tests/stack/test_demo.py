"""The README's main command: the whole stack from compose.yaml, a trained policy driving an
instructed episode through it with asynchronous inference, its outcome printed, a clean shutdown."""

import os
import re
import subprocess
import sys

import pytest

# the demo's own subprocess deadline (400 s) must fire before the suite's 300 s hang guard
pytestmark = [pytest.mark.bus, pytest.mark.slow, pytest.mark.timeout(480)]


def test_demo_runs_an_instructed_episode_to_its_outcome(repo_root, tmp_path):
    if not (repo_root / "models" / "egosteer-tiny-sim" / "config.json").is_file():
        pytest.skip("models/egosteer-tiny-sim is not in this checkout (the demo would build it first: long)")
    env = dict(os.environ, PYTHONUNBUFFERED="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    rrd = tmp_path / "demo.rrd"
    p = subprocess.run([sys.executable, "-m", "services.cli", "demo", "--episodes", "lift_box:10000",
                        "--max-episode-s", "8", "--duration", "1", "--rerun", str(rrd)],
                       cwd=repo_root, env=env, capture_output=True, text=True, timeout=400)
    out = p.stdout + p.stderr
    assert p.returncode == 0, out[-4000:]
    line = next((x for x in out.splitlines() if x.startswith("[demo] episode lift_box seed 10000")), None)
    assert line is not None, out[-4000:]
    m = re.search(r"-> (success in [0-9.]+s|(timeout|failure) \(progress (\d+)%\))", line)
    assert m, line
    chunks = int(re.search(r"(\d+) chunks", line).group(1))
    late = int(re.search(r"(\d+) late", line).group(1))
    assert chunks >= 8, line  # the policy server kept answering the arbiter all episode long
    from services.demo import default_rtf

    if default_rtf() < 1.0:
        # a small machine: the simulator below real time and the control loops on simulated time, so
        # the policy meets its 4-step deadline (at real time on 2 cores every chunk was late)
        assert "controller and arbiter on simulated time" in out
        # the pace comes from the policy's latency measured in this stack (benchmark, warm-up episode),
        # not from a fixed guess: a fixed 0.25x had 10 of 13 chunks late on a slower CI machine
        assert "[demo] policy benchmark under the stack's load" in out and "[demo] warm-up" in out
        assert late <= chunks // 10, line
    # the served policy lifts this box in process (benchmarks/README.md); through the stack it must
    # at least get well on the way
    assert m.group(1).startswith("success") or int(m.group(3)) >= 50, line
    assert "Instructed episodes" in out and "| `lift_box` |" in out
    assert re.search(r"policy/chunk\s", out), "the monitor saw the chunks"
    assert "[demo] OK" in out
    assert rrd.is_file() and rrd.stat().st_size > 10_000, "the Rerun recording holds cameras and chunks"
