"""Every runnable service by name: ``egosteer run NAME`` and the stack launcher resolve here.

Entries are import paths so that starting one service never imports another's heavy deps.
"""

from __future__ import annotations

import importlib
from typing import Any

SERVICES: dict[str, str] = {
    "router": "services.router.router:RouterService",
    "monitor": "services.monitor.monitor:MonitorService",
    "policy": "services.policy.server:PolicyService",
    "simulator": "services.simulator.service:SimulatorService",
    "curation-api": "services.curation.service:CurationAPIService",
    "curation-worker": "services.curation.worker:CurationWorkerService",
    "controller": "services.controller.service:ControllerService",
    "teleop": "services.teleop.service:GloveBridgeService",
    "arbiter": "services.teleop.arbiter_service:ArbiterService",
    "recorder": "services.teleop.recorder_service:RecorderService",
}


def register(name: str, target: str) -> None:
    SERVICES[name] = target


def resolve(name: str) -> Any:
    """The service class for ``name``; a clear error lists the valid names."""
    try:
        target = SERVICES[name]
    except KeyError:
        raise KeyError(f"unknown service {name!r}; valid services: {', '.join(sorted(SERVICES))}") from None
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)
