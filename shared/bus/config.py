"""Bus configuration and its translation into a Zenoh config.

The rules of DESIGN.md section 2 are enforced here, once: multicast and gossip scouting are always
off; a session listens or connects only on endpoints it is given (default ``tcp/127.0.0.1:7447``);
the transport lease is short (1 s) so a hung peer is noticed in about a second.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, replace
from typing import Literal

Mode = Literal["peer", "client", "router"]

DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
DEFAULT_NAMESPACE = "sim0"

ENV_CONNECT = "EGOSTEER_ZENOH_CONNECT"
ENV_LISTEN = "EGOSTEER_ZENOH_LISTEN"
ENV_MODE = "EGOSTEER_ZENOH_MODE"
ENV_ROBOT = "EGOSTEER_ROBOT_ID"
ENV_SHM = "EGOSTEER_SHM"

_ALLOWED_SCHEMES = ("tcp/", "unixsock-stream/")


def _split(v: str | None) -> list[str]:
    return [x.strip() for x in (v or "").split(",") if x.strip()]


@dataclass(frozen=True)
class BusConfig:
    mode: Mode = "client"
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    listen: tuple[str, ...] = ()
    robot_id: str = DEFAULT_NAMESPACE
    lease_ms: int = 1000
    shm: bool = True
    shm_pool_bytes: int = 64 * 1024 * 1024
    extra: dict[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for ep in (*self.connect, *self.listen):
            if not ep.startswith(_ALLOWED_SCHEMES):
                raise ValueError(f"endpoint {ep!r}: only {_ALLOWED_SCHEMES} endpoints are allowed")
            if "[::]" in ep and not os.environ.get("EGOSTEER_ALLOW_ANY_ADDR"):
                raise ValueError(f"endpoint {ep!r} binds all interfaces; give an explicit address")
        if self.mode == "router" and not self.listen:
            raise ValueError("a router needs at least one listen endpoint")
        if self.mode == "client" and not self.connect:
            raise ValueError("a client needs at least one connect endpoint")
        if not self.robot_id or "/" in self.robot_id or "*" in self.robot_id:
            raise ValueError(f"invalid robot id {self.robot_id!r}")

    @classmethod
    def from_env(cls, **overrides: object) -> "BusConfig":
        """Defaults, overridden by ``EGOSTEER_*`` environment variables, then by ``overrides``."""
        kw: dict[str, object] = {}
        if os.environ.get(ENV_CONNECT):
            kw["connect"] = tuple(_split(os.environ[ENV_CONNECT]))
        if os.environ.get(ENV_LISTEN):
            kw["listen"] = tuple(_split(os.environ[ENV_LISTEN]))
        if os.environ.get(ENV_MODE):
            kw["mode"] = os.environ[ENV_MODE]
        if os.environ.get(ENV_ROBOT):
            kw["robot_id"] = os.environ[ENV_ROBOT]
        if os.environ.get(ENV_SHM):
            kw["shm"] = os.environ[ENV_SHM] not in ("0", "false", "no")
        kw.update({k: v for k, v in overrides.items() if v is not None})
        for k in ("connect", "listen"):
            if isinstance(kw.get(k), (list, str)):
                kw[k] = tuple(_split(kw[k]) if isinstance(kw[k], str) else kw[k])  # type: ignore[arg-type]
        return cls(**kw)  # type: ignore[arg-type]

    def with_(self, **kw: object) -> "BusConfig":
        return replace(self, **kw)  # type: ignore[arg-type]

    def zenoh_settings(self) -> dict[str, object]:
        """The exact key/value pairs inserted into the Zenoh config (tested: multicast stays off)."""
        settings: dict[str, object] = {
            "mode": self.mode,
            "connect/endpoints": list(self.connect) if self.mode != "router" or self.connect else [],
            "listen/endpoints": list(self.listen),
            "scouting/multicast/enabled": False,
            "scouting/gossip/enabled": False,
            "transport/link/tx/lease": int(self.lease_ms),
            "transport/link/tx/keep_alive": 4,
            "transport/shared_memory/enabled": bool(self.shm),
        }
        if self.mode == "client":
            # Retry the router forever at a short period so services survive router restarts.
            settings["connect/timeout_ms"] = -1
            settings["connect/exit_on_failure"] = False
        settings.update(self.extra)
        # Enforced last: nothing in ``extra`` may turn scouting back on.
        settings["scouting/multicast/enabled"] = False
        settings["scouting/gossip/enabled"] = False
        return settings

    def zenoh_config(self):  # -> zenoh.Config
        import zenoh

        cfg = zenoh.Config()
        for key, value in self.zenoh_settings().items():
            cfg.insert_json5(key, json.dumps(value))
        return cfg
