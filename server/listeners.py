"""The server's addresses, claimed before the model loads.

Loading (and on a first start exporting) takes from seconds to a minute; a busy port or an
address this machine does not have should not wait for it. `open_listeners` binds the HTTP
socket and opens the Zenoh session (which starts listening) first, and raises `ListenError`
with one line that says which address failed and what to do.
"""

from __future__ import annotations

import errno
import os
import socket
from dataclasses import dataclass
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


@dataclass
class Listeners:
    http: socket.socket | None
    zenoh: zenoh.Session | None

    def close(self) -> None:
        if self.http is not None:
            self.http.close()
        if self.zenoh is not None:
            self.zenoh.close()


def open_listeners(config: ServeConfig) -> Listeners:
    """Bind HTTP and open Zenoh as configured; ListenError naming the address if either fails."""
    http = bind_http(config.http) if config.http is not None else None
    try:
        session = open_zenoh(config) if config.zenoh else None
    except BaseException:
        if http is not None:
            http.close()
        raise
    return Listeners(http, session)


def bind_http(address: str) -> socket.socket:
    host, port = parse_host_port(address, "--http")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        # listening at once: connections that arrive while the model loads wait in the backlog
        return socket.create_server((host, port), family=family, backlog=2048)
    except socket.gaierror as exc:
        raise ListenError(f"cannot listen for HTTP on {address}: unknown host {host!r} ({exc.strerror})") from exc
    except OSError as exc:
        advice = _ADVICE.get(exc.errno or 0, "check --http")
        reason = os.strerror(exc.errno) if exc.errno else str(exc)
        raise ListenError(f"cannot listen for HTTP on {address}: {reason}; {advice}") from exc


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
        if "Address already in use" in text:
            where = ", ".join(c.zenoh_listen)
            reason = os.strerror(errno.EADDRINUSE)
            raise ListenError(f"cannot listen for Zenoh on {where}: {reason}; {_ADVICE[errno.EADDRINUSE]}") from exc
        if c.zenoh_mode == "client":
            raise ListenError(
                f"cannot reach the Zenoh router at {', '.join(c.zenoh_connect)} ({text}): is rise-router "
                "(or zenohd) running there and reachable from this machine?"
            ) from exc
        raise ListenError(f"cannot start Zenoh ({text}): see --zenoh-listen, --zenoh-connect, --zenoh-config") from exc
