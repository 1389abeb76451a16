"""rise-load reaches its server with the kernel's `connect` (protocol/transport/connect.py)."""

from __future__ import annotations

from ...protocol.transport.connect import ConnectError, Server, Target
from ...protocol.transport.connect import connect as connect_server
from .config import LoadConfig

__all__ = ["ConnectError", "Target", "connect"]


def connect(config: LoadConfig) -> Target:
    return connect_server(Server(config.transport, config.server, config.token, config.key_prefix, config.timeout))
