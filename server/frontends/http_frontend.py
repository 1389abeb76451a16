"""The HTTP front-end: the FastAPI app (server/http_app.py) under uvicorn, on its own thread."""

from __future__ import annotations

import importlib.util
import logging
import threading

import uvicorn

from ..config import ServeConfig, parse_host_port
from ..http_app import create_app
from ..service import InferenceService
from .base import bound_socket

log = logging.getLogger("rise_serve.server")

# in-flight responses get this long after a stop; the engine has answered its admitted work by then
GRACEFUL_SHUTDOWN_S = 30


class HttpFrontEnd:
    name = "http"

    def __init__(self, service: InferenceService, host: str, port: int):
        self.host, self.port = host, port
        self._ready = threading.Event()
        app = create_app(service, self._ready.is_set, title=f"rise-serve: {service.metadata.model_name}")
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
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        sock = bound_socket(self.host, self.port, "http", "--http")
        # uvicorn installs no signal handlers off the main thread: the server's main loop owns them
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [sock]}, name="rise-http")
        self._thread.start()
        log.info("http on http://%s:%d (docs at /docs)", self.host, self.port)

    def set_ready(self, ready: bool) -> None:
        if ready:
            self._ready.set()
        else:
            self._ready.clear()

    def stop(self) -> None:
        self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(GRACEFUL_SHUTDOWN_S + 5)


def http_frontend(config: ServeConfig, service: InferenceService) -> HttpFrontEnd | None:
    if config.http is None:
        return None
    return HttpFrontEnd(service, *parse_host_port(config.http))


def _best(module: str, fallback: str) -> str:
    return module if importlib.util.find_spec(module) else fallback
