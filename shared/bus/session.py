"""The one place in the project that opens a Zenoh session."""

from __future__ import annotations

import logging

from shared.bus.config import BusConfig

log = logging.getLogger("egosteer.bus")


def open_session(cfg: BusConfig):  # -> zenoh.Session
    """Open a Zenoh session with the project's safety rules applied (see :class:`BusConfig`)."""
    import zenoh

    settings = cfg.zenoh_settings()
    assert settings["scouting/multicast/enabled"] is False and settings["scouting/gossip/enabled"] is False
    log.debug("opening zenoh session mode=%s connect=%s listen=%s", cfg.mode, cfg.connect, cfg.listen)
    return zenoh.open(cfg.zenoh_config())
