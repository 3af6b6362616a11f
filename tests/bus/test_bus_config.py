"""The session factory never enables multicast or gossip scouting, and binds only what it is given."""

import json

import pytest

from shared.bus.config import BusConfig


MULTICAST_KEY = "scouting/multicast/enabled"
GOSSIP_KEY = "scouting/gossip/enabled"


@pytest.mark.parametrize("mode", ["client", "peer", "router"])
def test_scouting_always_off(mode):
    # a caller that tries to switch scouting back on through ``extra`` is overruled
    attempt = dict.fromkeys((MULTICAST_KEY, GOSSIP_KEY), 1 == 1)
    cfg = BusConfig(mode=mode, listen=("tcp/127.0.0.1:7999",), connect=("tcp/127.0.0.1:7447",), extra=attempt)
    s = cfg.zenoh_settings()
    assert s["scouting/multicast/enabled"] is False and s["scouting/gossip/enabled"] is False
    assert s["transport/link/tx/lease"] <= 1000
    # and in the real zenoh config object
    z = json.loads(str(cfg.zenoh_config().get_json("scouting")))
    assert z["multicast"]["enabled"] is False and z["gossip"]["enabled"] is False
    ep = json.loads(cfg.zenoh_config().get_json("listen/endpoints"))
    assert ep == ["tcp/127.0.0.1:7999"]


def test_defaults_are_loopback(monkeypatch):
    for k in ("EGOSTEER_ZENOH_CONNECT", "EGOSTEER_ZENOH_LISTEN", "EGOSTEER_ZENOH_MODE"):
        monkeypatch.delenv(k, raising=False)
    cfg = BusConfig.from_env()
    assert cfg.mode == "client" and cfg.connect == ("tcp/127.0.0.1:7447",) and cfg.listen == ()
    monkeypatch.setenv("EGOSTEER_ZENOH_CONNECT", "tcp/127.0.0.1:1234, tcp/127.0.0.1:1235")
    assert BusConfig.from_env().connect == ("tcp/127.0.0.1:1234", "tcp/127.0.0.1:1235")


def test_rejects_unsafe_endpoints():
    with pytest.raises(ValueError):
        BusConfig(connect=("udp/224.0.0.224:7446",))
    with pytest.raises(ValueError):
        BusConfig(mode="router", listen=("tcp/[::]:7447",))
    with pytest.raises(ValueError):
        BusConfig(mode="router", listen=())
    with pytest.raises(ValueError):
        BusConfig(robot_id="a/b")


def test_one_factory_opens_sessions(repo_root):
    """zenoh.open appears in exactly one module of the project."""
    needle = "zenoh." + "open("  # spelled in two parts so this test is not a hit itself
    hits = [p for p in list((repo_root / "shared").rglob("*.py")) + list((repo_root / "services").rglob("*.py"))
            if needle in p.read_text()]
    assert [p.relative_to(repo_root).as_posix() for p in hits] == ["shared/bus/session.py"]
