"""The Zenoh bus: one session factory, the topic catalogue, and typed pub/sub/queryable helpers."""

from shared.bus.config import BusConfig
from shared.bus.node import Node
from shared.bus.session import open_session
from shared.bus.topics import Topics

__all__ = ["BusConfig", "Node", "Topics", "open_session"]
