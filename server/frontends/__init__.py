"""The server's front-ends by name: each turns one way of reaching it into calls on the service.

A new front-end is one file here (a class with name, start, set_ready and stop, see base.py,
and a factory that builds it from ServeConfig, or returns None when the config leaves it off),
one entry in FRONTENDS and its option in ServeConfig. docs/architecture.md walks through it.
"""

from __future__ import annotations

from collections.abc import Callable

from ..config import ServeConfig
from ..service import InferenceService
from .base import FrontEnd, FrontEndError
from .http_frontend import http_frontend
from .websocket_frontend import websocket_frontend
from .zenoh_frontend import zenoh_frontend

FrontEndFactory = Callable[[ServeConfig, InferenceService], FrontEnd | None]

FRONTENDS: dict[str, FrontEndFactory] = {
    "http": http_frontend,
    "zenoh": zenoh_frontend,
    "websocket": websocket_frontend,  # openpi's policy server protocol
}


def build_frontends(config: ServeConfig, service: InferenceService) -> list[FrontEnd]:
    """The front-ends `config` turns on, in FRONTENDS order."""
    made = (factory(config, service) for factory in FRONTENDS.values())
    return [frontend for frontend in made if frontend is not None]


__all__ = ["FRONTENDS", "FrontEnd", "FrontEndError", "FrontEndFactory", "build_frontends"]
