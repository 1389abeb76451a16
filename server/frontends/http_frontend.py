"""The HTTP front-end: the FastAPI app (server/http_app.py) under uvicorn, on its own thread.

It serves from start(), before the model is loaded ("starting"), and keeps accepting while the
server drains ("draining": /readyz 503, requests 'overloaded') until stop().
"""

from __future__ import annotations

import importlib.util
import logging
import socket
import threading
from typing import TYPE_CHECKING

from ..config import ServeConfig
from ..listeners import bind_tcp

if TYPE_CHECKING:
    from collections.abc import Sequence

    import uvicorn

    from ..service import InferenceService
    from .base import FrontEnd

log = logging.getLogger("rise_serve.server")

# in-flight responses get this long after a stop; the engine has answered its admitted work by then
GRACEFUL_SHUTDOWN_S = 30


class HttpFrontEnd:
    name = "http"

    def __init__(self, address: str, title: str, body_pause_s: float):
        self.address, self.title, self.body_pause_s = address, title, body_pause_s
        self._state = "starting"  # then ready; draining once readiness is withdrawn
        self._watched: list[FrontEnd] = []  # the other front-ends, whose links /readyz reports
        self._sock: socket.socket | None = None
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None

    def listen(self) -> None:
        # listening at once: requests that arrive while the model loads wait in the backlog
        self._sock = bind_tcp(self.address, "HTTP", "--http")

    def start(self, service: InferenceService) -> None:
        import uvicorn

        from ..debug import debug_router
        from ..http_app import create_app

        assert self._sock is not None, "listen() first"
        routers = [debug_router(service, service.robots)] if service.robots is not None else []
        app = create_app(
            service,
            lambda: self._state,
            title=self.title,
            body_pause_s=self.body_pause_s,
            routers=routers,
            unreachable=self._unreachable,
        )
        self._server = uvicorn.Server(
            uvicorn.Config(
                app,
                log_level="warning",
                loop=_best("uvloop", "auto"),
                http=_best("httptools", "auto"),
                ws="none",  # no WebSocket routes here; openpi's WebSocket is its own front-end
                timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S,
            )
        )
        # uvicorn installs no signal handlers off the main thread: the server's main loop owns them
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [self._sock]}, name="rise-http")
        self._thread.start()
        host, port = self._sock.getsockname()[:2]
        address = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
        log.info("http on http://%s%s", address, "" if service.protected else " (docs at /docs)")

    def set_ready(self, ready: bool) -> None:
        self._state = "ready" if ready else "draining"  # readiness is only withdrawn to drain

    def unready_reason(self) -> str | None:
        return None  # answering /readyz is being reachable

    def watch(self, frontends: Sequence[FrontEnd]) -> None:
        """/readyz says 503 while one of these cannot be reached (FrontEnd.unready_reason)."""
        self._watched = [f for f in frontends if f is not self]

    def _unreachable(self) -> str | None:
        return next((r for f in self._watched if (r := f.unready_reason()) is not None), None)

    def stop(self) -> None:
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(GRACEFUL_SHUTDOWN_S + 5)
        if self._sock is not None:
            self._sock.close()


def http_frontend(config: ServeConfig) -> HttpFrontEnd | None:
    if config.http is None:
        return None
    return HttpFrontEnd(config.http, f"rise-serve: {config.model_name}", config.body_timeout_s)


def _best(module: str, fallback: str) -> str:
    return module if importlib.util.find_spec(module) else fallback
