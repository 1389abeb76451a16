"""Address checks shared by every command: an HTTP HOST:PORT and a Zenoh endpoint.

Each check raises ValueError with one line that names the flag, shows what was given and what
is expected, so a mistake fails before anything slow starts and looks the same everywhere.
"""

from __future__ import annotations

import re

# Zenoh endpoints are PROTOCOL/ADDRESS[?METADATA][#CONFIG]; these protocols take HOST:PORT.
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")
ZENOH_PROTOCOLS = _IP_PROTOCOLS + _OTHER_PROTOCOLS
_HOSTNAME = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?$")
_IPV6 = re.compile(r"^[0-9A-Fa-f:.]+(%\w+)?$")


def parse_host_port(value: str, what: str = "address") -> tuple[str, int]:
    """`HOST:PORT` (`[::1]:8000` for IPv6) -> (host, port); ValueError saying what is expected."""
    example = "e.g. 127.0.0.1:8000 (this machine only) or 0.0.0.0:8000 (every interface)"
    if "://" in value:
        raise ValueError(f"{what} {value!r}: give HOST:PORT without a scheme, {example}")
    host, sep, port = value.rpartition(":")
    bracketed = host.startswith("[") and host.endswith("]")
    host = host[1:-1] if bracketed else host
    valid_host = bool(_IPV6.match(host)) if bracketed else bool(_HOSTNAME.match(host))
    if not sep or not valid_host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{what} {value!r}: expected HOST:PORT, {example}")
    return host, int(port)


def check_zenoh_endpoint(value: str, what: str = "Zenoh endpoint") -> str:
    """`value` when it is a Zenoh endpoint such as tcp/0.0.0.0:7447; ValueError saying what is expected."""
    if "://" in value:
        raise ValueError(f"{what} {value!r} is a URL: a Zenoh endpoint is PROTOCOL/ADDRESS, e.g. tcp/0.0.0.0:7447")
    protocol, slash, address = value.partition("/")
    if not slash:
        guess = f"tcp/{value}" if ":" in value else "tcp/HOST:PORT"
        raise ValueError(f"{what} {value!r} names no protocol: a Zenoh endpoint is PROTOCOL/ADDRESS, e.g. {guess}")
    if protocol not in ZENOH_PROTOCOLS:
        raise ValueError(f"{what} {value!r}: unknown Zenoh protocol {protocol!r}; one of {', '.join(ZENOH_PROTOCOLS)}")
    if protocol in _IP_PROTOCOLS:
        location = re.split(r"[?#]", address, maxsplit=1)[0]
        try:
            parse_host_port(location, what)
        except ValueError:
            raise ValueError(f"{what} {value!r}: expected {protocol}/HOST:PORT, e.g. {protocol}/0.0.0.0:7447") from None
    elif not address:
        raise ValueError(f"{what} {value!r}: the {protocol} endpoint needs an address after {protocol}/")
    return value
