"""compose.yaml is valid Compose and every service runs a real entry point."""

import json
import shlex

import jsonschema
import pytest
import yaml

from services.launcher import load_stack


@pytest.fixture(scope="module")
def compose(repo_root):
    return yaml.safe_load((repo_root / "compose.yaml").read_text())


def test_validates_against_compose_spec(shared_dir, compose):
    schema = json.loads((shared_dir / "schemas" / "compose-spec.json").read_text())
    jsonschema.Draft7Validator(schema).validate(compose)


def test_every_command_resolves(compose):
    from services.cli import _mount_subapps, app
    from services.registry import resolve

    _mount_subapps()
    commands = {c.name or c.callback.__name__ for c in app.registered_commands}
    groups = {g.name for g in app.registered_groups}
    for name, svc in compose["services"].items():
        cmd = svc["command"] if isinstance(svc["command"], list) else shlex.split(svc["command"])
        assert cmd[0] == "egosteer", f"{name}: commands go through the egosteer entry point"
        assert cmd[1] in commands | groups, f"{name}: unknown subcommand {cmd[1]!r}"
        if cmd[1] == "run":
            resolve(cmd[2])  # raises if the service class does not exist
        test = (svc.get("healthcheck") or {}).get("test")
        if test and test[1] == "egosteer":
            assert test[2] in commands


def test_stack_shape(compose):
    services = compose["services"]
    assert services["router"]["environment"]["EGOSTEER_ZENOH_MODE"] == "router"
    for name, svc in services.items():
        if (svc.get("x-egosteer") or {}).get("oneshot"):
            assert svc["restart"] == "no"
            continue
        assert "healthcheck" in svc, f"{name} has no health check"
        if name != "router":
            assert "router" in svc.get("depends_on", {}), f"{name} must start after the router"
            assert svc["environment"]["EGOSTEER_ZENOH_CONNECT"] == "tcp/router:7447"
    for gpu in ("policy", "trainer"):
        if gpu in services:
            devices = services[gpu]["deploy"]["resources"]["reservations"]["devices"]
            assert devices[0]["capabilities"] == ["gpu"]
    if "curation-worker" in services:
        assert "container_name" not in services["curation-worker"], "a fixed name prevents --scale"


def test_launcher_reads_the_same_list(repo_root, compose):
    stack = load_stack(repo_root / "compose.yaml")
    assert set(stack) == set(compose["services"])
    assert next(iter(stack)) == "router"  # dependency order
