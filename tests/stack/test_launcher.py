"""`egosteer up`: start, announce, monitor, clean shutdown, and a clear failure when a service dies."""

import os
import signal
import subprocess
import sys
import time

import pytest
import yaml

from services.launcher import ServiceDied, free_port, load_stack, make_stack, select

pytestmark = pytest.mark.bus


def test_only_pulls_in_dependencies(repo_root):
    services = load_stack(repo_root / "compose.yaml")
    chosen = select(services, ["monitor"], None)
    assert list(chosen) == ["router", "monitor"]
    with pytest.raises(ValueError, match="unknown service"):
        select(services, ["nope"], None)


def test_clock_variables_slow_the_simulator_and_put_control_on_simulated_time(monkeypatch):
    """compose.yaml's ${EGOSTEER_SIM_RTF} / ${EGOSTEER_CLOCK}: real time by default; what the demo
    sets on a small machine reaches the simulator, the controller and the arbiter."""
    from services.demo import clock_env, default_rtf

    monkeypatch.delenv("EGOSTEER_SIM_RTF", raising=False)
    monkeypatch.delenv("EGOSTEER_CLOCK", raising=False)

    def opts(services):
        return {n: [c for c in services[n].command if c.startswith(("rtf=", "clock="))]
                for n in ("simulator", "controller", "arbiter")}

    assert opts(load_stack()) == {"simulator": ["rtf=1.0"], "controller": ["clock=wall"], "arbiter": ["clock=wall"]}
    assert opts(load_stack(env=clock_env(0.25))) == {"simulator": ["rtf=0.25"], "controller": ["clock=sim"],
                                                     "arbiter": ["clock=sim"]}
    assert clock_env(1.0)["EGOSTEER_CLOCK"] == "wall"
    assert default_rtf(2) < 1.0 and default_rtf(16) == 1.0
    with pytest.raises(ValueError, match="rtf must be in"):
        clock_env(0.0)


def test_paced_rtf_gives_a_chunk_half_its_deadline_in_simulated_time():
    """The demo's pace: a chunk taking L ms of wall time at pace r takes L*r ms of simulated time; it
    must fit in half of the 4-step deadline (133 ms), never faster than the cap, never below 0.1x."""
    from services.demo import MIN_PACED_RTF, paced_rtf

    assert paced_rtf(100.0, cap=0.25) == 0.25  # fast enough already: the cap holds
    r = paced_rtf(500.0, cap=0.25)
    assert r == 0.13 and 500.0 * r <= 0.5 * 4 / 30 * 1e3  # 65 ms of simulated time <= 66.7
    assert paced_rtf(333.0, cap=0.25) == 0.2
    assert paced_rtf(5000.0, cap=0.25) == MIN_PACED_RTF == 0.1
    assert paced_rtf(0.0, cap=0.25) == 0.25  # no measurement: unchanged
    assert paced_rtf(50.0, cap=1.0) == 1.0


def test_up_monitor_once_and_sigterm(repo_root, tmp_path):
    port = free_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--only", "router,monitor", "--port", str(port),
                          "--logs", str(tmp_path)], cwd=repo_root, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    try:
        for line in p.stdout:
            lines.append(line)
            if "stack running" in line:
                break
        assert any("monitor is alive" in line for line in lines), "".join(lines)
        out = subprocess.run([sys.executable, "-m", "services.cli", "monitor", "--once", "--window", "2.5"],
                             cwd=repo_root, env=dict(env, EGOSTEER_ZENOH_CONNECT=f"tcp/127.0.0.1:{port}"),
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        services = out.stdout.split("TOPICS")[0]
        assert "router" in services and "monitor" in services and "alive" in services
        assert "status/monitor/" in out.stdout
    finally:
        p.send_signal(signal.SIGTERM)
        rest = p.communicate(timeout=30)[0]
    assert p.returncode == 0, rest
    assert (tmp_path / "router.log").exists() and (tmp_path / "monitor.log").exists()
    assert "monitor stopped" in (tmp_path / "monitor.log").read_text(), rest  # rest: did `up` have to kill it?


def test_dead_service_stops_the_stack_with_a_clear_message(repo_root, tmp_path):
    compose = {
        "services": {
            "router": {"command": ["egosteer", "router"], "environment": {"EGOSTEER_ZENOH_MODE": "router"}},
            "crasher": {"command": ["egosteer", "run", "no-such-service"], "depends_on": ["router"],
                        "environment": {"EGOSTEER_ZENOH_CONNECT": "tcp/router:7447"}, "x-egosteer": {"ready": "none"}},
        }
    }
    path = tmp_path / "compose.yaml"
    path.write_text(yaml.safe_dump(compose))
    stack = make_stack(compose=path, port=free_port(), log_dir=tmp_path / "logs")
    messages = []
    stack.start(messages.append)
    try:
        deadline = time.monotonic() + 30
        with pytest.raises(ServiceDied) as e:
            while time.monotonic() < deadline:
                stack.check()
                time.sleep(0.1)
        assert e.value.name == "crasher" and e.value.rc == 2
        assert "unknown service 'no-such-service'" in str(e.value)
    finally:
        stack.stop()
    assert all(p.popen.poll() is not None for p in stack.procs)


def test_scale_runs_replicas(repo_root, tmp_path):
    from shared.bus.config import BusConfig
    from shared.bus.node import Node

    stack = make_stack(only=["curation-worker"], scale={"curation-worker": 2}, port=free_port(), log_dir=tmp_path,
                       extra_env={"EGOSTEER_CURATION_TOKENS": "t0ken"})
    assert list(stack.services) == ["router", "curation-api", "curation-worker"]
    stack.start(lambda *_: None)
    try:
        with Node("t", BusConfig(connect=(stack.endpoint,), robot_id=stack.robot_id)) as node:
            workers = [i for s, i in node.alive_services() if s == "curation-worker"]
            assert len(workers) == 2
    finally:
        stack.stop()
    assert (tmp_path / "curation-worker.1.log").exists()
