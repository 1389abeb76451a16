"""What every front-end offers the server: a name, start, readiness, stop.

A front-end turns one way of reaching the server (HTTP, Zenoh, openpi's WebSocket) into calls
on the shared `InferenceService`; admission, auth, validation, metrics and logs stay there.
The server drives each one the same way:

    start()            listen (a port taken or a session refused fails here, before warm-up)
    set_ready(True)    the model is warm: announce it (readiness, liveliness, accepting)
    set_ready(False)   draining: withdraw the announcement; admitted work still finishes
    stop()             after the engine has answered its admitted work: close and release
"""

from __future__ import annotations

import socket
from typing import Protocol


class FrontEndError(RuntimeError):
    """A front-end could not start (e.g. its port is taken); the message names the flag to change."""


class FrontEnd(Protocol):
    @property
    def name(self) -> str: ...

    def start(self) -> None: ...

    def set_ready(self, ready: bool) -> None: ...

    def stop(self) -> None: ...


def bound_socket(host: str, port: int, what: str, flag: str) -> socket.socket:
    """A TCP socket bound to host:port, not yet listening: a taken port fails at start, not later.

    Until the front-end listens on it, connections are refused (a client that retries on
    'connection refused', as openpi's does, waits for the server that way).
    """
    try:
        family, kind, proto, _, address = socket.getaddrinfo(
            host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )[0]
        sock = socket.socket(family, kind, proto)
    except OSError as exc:
        raise FrontEndError(f"{what}: cannot resolve {host}:{port} ({exc}); check {flag}") from exc
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # restart while old connections linger
        sock.bind(address)
    except OSError as exc:
        sock.close()
        raise FrontEndError(
            f"{what}: cannot listen on {host}:{port} ({exc.strerror}); use another HOST:PORT with {flag}"
        ) from exc
    sock.setblocking(False)
    return sock
