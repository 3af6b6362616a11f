"""Each service starts alone as a real process, announces itself, answers status, stops on SIGTERM."""

import pytest

pytestmark = [pytest.mark.bus, pytest.mark.slow]


@pytest.mark.parametrize("name,opts", [("controller", {}), ("arbiter", {"policy": "false"}),
                                       ("recorder", {"out_dir": "OUT"}), ("teleop", {"source": "udp", "port": "0"})])
def test_service_process_lifecycle(spawn, node, tmp_path, name, opts):
    opts = {k: (str(tmp_path) if v == "OUT" else v) for k, v in opts.items()}
    with spawn(name, opts) as (proc, log):
        st = node.rpc(node.topics.rpc(name), "status", timeout=10).result
        assert st["service"] == name and st["state"] == "running"
    assert proc.returncode == 0, log.read_text()[-2000:]
