"""The thin service wrapper every process uses: lifecycle, liveliness, status and RPC.

A service subclasses :class:`Service` (its library core lives elsewhere and runs without a bus)
and is started by :func:`run_service`, which gives it a :class:`~shared.bus.Node`, announces it
with a liveliness token, publishes :class:`~shared.schemas.ServiceStatus` at 1 Hz, serves
``rpc/<name>`` (``status`` plus the service's own methods) and shuts it down cleanly on SIGTERM
or Ctrl-C.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Callable
from typing import Any, ClassVar

from shared import __version__
from shared.bus.config import BusConfig
from shared.bus.node import Node
from shared.schemas import RpcReply, RpcRequest, ServiceStatus

RpcMethod = Callable[[dict[str, Any]], dict[str, Any]]


class Service:
    """Base class of a bus service. Override :meth:`start`, :meth:`run`, :meth:`status_details`."""

    name: ClassVar[str] = "service"

    def __init__(self, node: Node, **options: Any):
        self.node = node
        self.options = options
        self.log = logging.getLogger(f"egosteer.{self.name}")
        self.state = "starting"

    def start(self) -> None:
        """Declare publishers and subscribers. Must not block."""

    def run(self, stop: threading.Event) -> None:
        """The service's main loop; return when ``stop`` is set. Default: just wait."""
        stop.wait()

    def status_details(self) -> dict[str, Any]:
        return {}

    def rpc_methods(self) -> dict[str, RpcMethod]:
        return {}

    def close(self) -> None:
        """Release resources; the node is closed after this."""


def _status(svc: Service, started_ns: int) -> ServiceStatus:
    rejects = svc.node.rejects.by_cause()
    if svc.node.handler_errors:
        rejects["handler_error"] = sum(svc.node.handler_errors.values())
    try:
        details = svc.status_details()
    except Exception as e:  # noqa: BLE001
        details = {"status_error": str(e)}
    return ServiceStatus(
        service=svc.name, instance=svc.node.instance, state=svc.state, pid=os.getpid(), host=socket.gethostname(),
        version=__version__, started_ns=started_ns, rejects=rejects, details=details,
    )


def setup_logging(level: str | None = None) -> None:
    logging.basicConfig(
        level=getattr(logging, (level or os.environ.get("EGOSTEER_LOG", "INFO")).upper(), logging.INFO),
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
    )


def run_service(
    factory: Callable[..., Service],
    cfg: BusConfig | None = None,
    stop: threading.Event | None = None,
    install_signals: bool = True,
    status_period_s: float = 1.0,
    **options: Any,
) -> int:
    """Run a service until SIGTERM/SIGINT (or ``stop``); returns a process exit code."""
    cfg = cfg or BusConfig.from_env()
    stop = stop or threading.Event()
    if install_signals and threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
    name = getattr(factory, "name", "service")
    log = logging.getLogger(f"egosteer.{name}")
    node = Node(name, cfg)
    try:
        svc = factory(node, **options)
    except Exception as e:  # noqa: BLE001 - a bad option or checkpoint: one clear line, exit 2
        log.error("%s could not start: %s: %s", name, type(e).__name__, e)
        node.close()
        return 2
    started = time.time_ns()
    code = 0
    status_pub = node.publisher(node.topics.status(svc.name, node.instance), ServiceStatus)

    def handle(req: RpcRequest) -> RpcReply:
        if req.method == "status":
            return RpcReply(ok=True, result=_status(svc, started).model_dump(mode="json"))
        methods = svc.rpc_methods()
        if req.method not in methods:
            return RpcReply(ok=False, error=f"unknown method {req.method!r}; valid: {sorted(['status', *methods])}")
        return RpcReply(ok=True, result=methods[req.method](req.params))

    def status_loop() -> None:
        while not stop.wait(status_period_s):
            try:
                status_pub.put(_status(svc, started))
            except Exception:  # noqa: BLE001 - session closing
                if not stop.is_set():
                    log.exception("status publish failed")

    try:
        svc.start()
        node.queryable(node.topics.rpc(svc.name), handle)
        node.declare_alive()
        svc.state = "running"
        log.info("%s running (instance %s, robot %s, bus %s %s)", svc.name, node.instance, cfg.robot_id, cfg.mode,
                 ",".join(cfg.listen or cfg.connect))
        threading.Thread(target=status_loop, name=f"{svc.name}-status", daemon=True).start()
        svc.run(stop)
    except Exception:
        log.exception("%s failed", svc.name)
        code = 1
    finally:
        svc.state = "stopping"
        stop.set()
        try:
            svc.close()
        finally:
            node.close()
        log.info("%s stopped", svc.name)
    return code
