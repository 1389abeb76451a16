"""The server's front-ends by name: each turns one way of reaching it into calls on the service.

A new front-end is one file here (a class with name, listen, start, set_ready, unready_reason and stop, see
base.py, and a factory that builds it from ServeConfig, or returns None when the config leaves
it off), one entry in FRONTENDS and its option in ServeConfig. docs/architecture.md walks
through it.
"""

from __future__ import annotations

from collections.abc import Callable

from ..config import ServeConfig
from .base import FrontEnd
from .http_frontend import HttpFrontEnd, http_frontend
from .websocket_frontend import websocket_frontend
from .zenoh_frontend import zenoh_frontend

FrontEndFactory = Callable[[ServeConfig], FrontEnd | None]

FRONTENDS: dict[str, FrontEndFactory] = {
    "http": http_frontend,
    "zenoh": zenoh_frontend,
    "websocket": websocket_frontend,  # openpi's policy server protocol
}


def open_frontends(config: ServeConfig) -> list[FrontEnd]:
    """The front-ends `config` turns on, in FRONTENDS order, each with its address claimed.

    ListenError (server/listeners.py) if one cannot listen; those already listening are closed.
    """
    opened: list[FrontEnd] = []
    try:
        for factory in FRONTENDS.values():
            frontend = factory(config)
            if frontend is not None:
                frontend.listen()
                opened.append(frontend)
    except BaseException:
        close_frontends(opened)
        raise
    for frontend in opened:
        if isinstance(frontend, HttpFrontEnd):
            frontend.watch(opened)
    return opened


def close_frontends(frontends: list[FrontEnd]) -> None:
    """Stop them in reverse order of opening."""
    for frontend in reversed(frontends):
        frontend.stop()


__all__ = ["FRONTENDS", "FrontEnd", "FrontEndFactory", "close_frontends", "open_frontends"]
