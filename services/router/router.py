"""The Zenoh router as a Python process (no zenohd needed): ``egosteer router``.

It is an ordinary service whose session runs in router mode, so it announces itself and
answers ``rpc/router status`` like every other process.
"""

from __future__ import annotations

import threading
from typing import Any

from shared.service import Service


class RouterService(Service):
    name = "router"

    def status_details(self) -> dict[str, Any]:
        info = self.node.session.info
        return {
            "listen": list(self.node.cfg.listen),
            "peers": len(list(info.peers_zid())),
            "routers": len(list(info.routers_zid())),
        }

    def run(self, stop: threading.Event) -> None:
        stop.wait()
