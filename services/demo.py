"""The README's main command (``make demo`` -> ``egosteer demo``).

Brings up the local stack from compose.yaml on a free loopback port, waits until every service
has announced itself, lets it run, prints what the monitor saw (services alive, topic rates,
decode errors), and shuts everything down cleanly. Exit 0 only if every service came up and the
bus carried typed messages from each of them.
"""

from __future__ import annotations

import time

from services.launcher import ServiceDied, make_stack
from services.monitor.monitor import BusMonitor, render_text
from shared.bus.config import BusConfig
from shared.bus.node import Node


def run_demo(duration: float = 8.0, port: int | None = None, say=print) -> int:
    stack = make_stack(port=port)
    say(f"[demo] starting {', '.join(stack.services)} on {stack.endpoint}")
    t0 = time.monotonic()
    try:
        stack.start(say)
        node = Node("demo", BusConfig(connect=(stack.endpoint,), robot_id=stack.robot_id))
        try:
            mon = BusMonitor(node)
            say(f"[demo] stack ready in {time.monotonic() - t0:.1f}s; running for {duration:.0f}s")
            end = time.monotonic() + duration
            while time.monotonic() < end:
                stack.check()
                time.sleep(0.2)
            snap = mon.snapshot()
        finally:
            node.close()
        say(render_text(snap, stack_prefix(stack)))
        expected = {s.service_name for s in stack.services.values() if not s.oneshot}
        alive = {s["service"] for s in snap["services"] if s["alive"]}
        statuses = {t["topic"].split("/")[3] for t in snap["topics"] if "/status/" in t["topic"] and t["count"] > 0}
        missing = sorted(expected - alive)
        silent = sorted(expected - statuses)
        if missing or silent:
            say(f"[demo] FAILED: not alive: {missing or 'none'}; no status messages from: {silent or 'none'}")
            return 1
        say(f"[demo] OK: {len(alive)} services alive, {len(snap['topics'])} topics, decode errors: {snap['decode_errors'] or 'none'}")
        return 0
    except ServiceDied as e:
        say(f"[demo] ERROR: {e}")
        return 1
    except RuntimeError as e:
        say(f"[demo] ERROR: {e}")
        return 1
    finally:
        stack.stop(say=say)
        say(f"[demo] stopped; logs in {stack.log_dir}")


def stack_prefix(stack) -> str:
    return f"egosteer/{stack.robot_id}/"
