"""The server's addresses, claimed before the model loads.

Loading (and on a first start exporting) takes from seconds to a minute; a busy port or an
address this machine does not have should not wait for it. `bind_tcp` binds a TCP
socket and `open_zenoh` opens the Zenoh session (which starts listening); both raise `ListenError`
with one line that says which address failed and what to do. Each front-end (server/frontends/)
claims its address with these in its `listen()`, which rise-serve calls before loading.
"""

from __future__ import annotations

import errno
import os
import socket
from collections.abc import Sequence
from typing import TYPE_CHECKING

from ..protocol.addresses import parse_host_port
from .config import ServeConfig

if TYPE_CHECKING:
    import zenoh


class ListenError(OSError):
    """An address the server was told to use cannot be used."""


_ADVICE = {
    errno.EADDRINUSE: "something else listens there (another rise-serve?): stop it or choose another port",
    errno.EACCES: "ports below 1024 need root: choose a port above 1023",
    errno.EADDRNOTAVAIL: "this machine has no such address: use 0.0.0.0 (every interface) or one of its own",
}


def bind_tcp(address: str, what: str, flag: str, listening: bool = True) -> socket.socket:
    """A TCP socket bound to `address` (HOST:PORT of `flag`); ListenError naming it if that fails.

    `listening`: connections that arrive while the model loads wait in the backlog. Otherwise
    the socket is bound only, and clients are refused until its front-end listens on it.
    """
    host, port = parse_host_port(address, flag)
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        if listening:
            return socket.create_server((host, port), family=family, backlog=2048)
        sock = socket.socket(family, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as create_server does
            sock.bind((host, port))
        except OSError:
            sock.close()
            raise
        return sock
    except OSError as exc:
        # a name lookup failure: socket.gaierror, or (from create_server) an OSError with its negative EAI code
        if isinstance(exc, socket.gaierror) or (exc.errno or 0) < 0:
            raise ListenError(
                f"cannot listen for {what} on {address}: the host name {host!r} does not resolve on this machine; "
                "use one of its addresses (127.0.0.1, 0.0.0.0 for every interface) or a name it resolves"
            ) from exc
        advice = _ADVICE.get(exc.errno or 0, f"check {flag}")
        reason = os.strerror(exc.errno) if exc.errno else str(exc)
        raise ListenError(f"cannot listen for {what} on {address}: {reason}; {advice}") from exc


def busy_zenoh_port(text: str, endpoints: Sequence[str]) -> str | None:
    """One line for a Zenoh error `text` that says a listen endpoint's port is taken; None for any other."""
    if "Address already in use" not in text:
        return None
    where = ", ".join(endpoints) or "its listen endpoints"
    return f"cannot listen for Zenoh on {where}: {os.strerror(errno.EADDRINUSE)}; {_ADVICE[errno.EADDRINUSE]}"


def open_zenoh(config: ServeConfig) -> zenoh.Session:
    import zenoh

    from ..protocol.zenoh_config import zenoh_config, zenoh_error_text

    c = config
    try:
        return zenoh.open(
            zenoh_config(
                c.zenoh_mode,
                c.zenoh_listen,
                c.zenoh_connect,
                config_file=str(c.zenoh_config) if c.zenoh_config else None,
            )
        )
    except zenoh.ZError as exc:
        text = zenoh_error_text(exc)
        busy = busy_zenoh_port(text, c.zenoh_listen)
        if busy is not None:
            raise ListenError(busy) from exc
        if c.zenoh_mode == "client":
            raise ListenError(
                f"cannot reach the Zenoh router at {', '.join(c.zenoh_connect)} ({text}): is rise-router "
                "(or zenohd) running there and reachable from this machine?"
            ) from exc
        raise ListenError(f"cannot start Zenoh ({text}): see --zenoh-listen, --zenoh-connect, --zenoh-config") from exc
