"""Reach a server before using it: check it answers, learn the model, make transports to it.

Used by the tools that talk to a server without the robot client (rise-load, rise-view
--server). HTTP gets one client (one keep-alive pool) per transport made, as separate robots
would have. Zenoh shares one session among the transports made (a session multiplexes
queries; one per robot would only add connections).

Without a key prefix, the Zenoh prefix is discovered by querying `rise/*/metadata`: every
rise-serve with the default prefix (rise/<model-name>) answers there, so one model is found
without knowing its name; several models on the same network must be told apart with
--key-prefix.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..defaults import LOCAL_ZENOH_ENDPOINT
from ..keys import DISCOVERY_KEY, metadata_key
from ..wire import ErrorCode, ModelMetadata, ProtocolError, decode_metadata
from .base import Transport, TransportError
from .discovery import discover
from .http_transport import HttpTransport
from .zenoh_transport import ZenohTransport

__all__ = ["ConnectError", "Server", "Target", "connect"]


class ConnectError(Exception):
    """The server cannot be used; the message says what to check."""


@dataclass(frozen=True)
class Target:
    """A reachable server: its model and a way to make one transport per robot."""

    metadata: ModelMetadata
    address: str
    prefix: str | None  # Zenoh only
    make_transport: Callable[[str], Transport]  # the robot's id: a fleet routes by it, one server ignores it
    close: Callable[[], None]

    def describe(self) -> dict[str, Any]:
        m = self.metadata
        return {
            "address": self.address,
            "key_prefix": self.prefix,
            "model_id": m.model_id,
            "model_name": m.model_name,
            "untrained": m.untrained,
        }


@dataclass(frozen=True)
class Server:
    """Where a server is and how to ask it. transport: "http" (server is a URL) or "zenoh" (an endpoint)."""

    transport: str
    server: str
    token: str | None = None
    key_prefix: str | None = None  # Zenoh; None: discovered
    timeout: float = 10.0  # seconds; metadata and discovery wait at most 10 s and 5 s of it


def connect(config: Server) -> Target:
    if config.transport == "http":
        return _connect_http(config)
    return _connect_zenoh(config)


def _connect_http(config: Server) -> Target:
    def make(robot_id: str) -> Transport:
        return HttpTransport(config.server, config.token)

    probe = make("probe")
    try:
        metadata = _metadata(probe, config, f"rise-serve at {config.server}")
    finally:
        probe.close()
    return Target(metadata, config.server, None, make, lambda: None)


def _connect_zenoh(config: Server) -> Target:
    import zenoh

    from ..zenoh_config import zenoh_config, zenoh_error_text

    try:
        session = zenoh.open(zenoh_config("client", connect=[config.server]))
    except zenoh.ZError as exc:
        raise ConnectError(
            f"cannot connect to the Zenoh endpoint {config.server} ({zenoh_error_text(exc)}): is rise-serve "
            f"(or a Zenoh router) listening there? rise-serve listens on {LOCAL_ZENOH_ENDPOINT} unless "
            "--zenoh-listen says otherwise"
        ) from exc
    try:
        prefix = config.key_prefix or _discover_prefix(session, config)

        def make(robot_id: str) -> Transport:
            return ZenohTransport(prefix, session=session, token=config.token)

        metadata = _metadata(make("probe"), config, f"rise-serve on {metadata_key(prefix)} via {config.server}")
    except BaseException:
        session.close()
        raise
    return Target(metadata, config.server, prefix, make, session.close)


def _metadata(transport: Transport, config: Server, where: str) -> ModelMetadata:
    try:
        return decode_metadata(transport.metadata(min(config.timeout, 10.0)))
    except TransportError as exc:
        raise ConnectError(f"{where} did not answer ({exc}): is it running and ready? check --server") from exc
    except ProtocolError as exc:
        if exc.code is ErrorCode.UNAUTHORIZED:
            raise ConnectError(f"{where} refused the token: {exc.message}; pass the server's --token") from exc
        raise ConnectError(f"{where} answered, but not as rise-serve: {exc.message}") from exc


def _discover_prefix(session: Any, config: Server) -> str:
    timeout = min(config.timeout, 5.0)
    found = discover(session, config.token.encode() if config.token else None, timeout)
    if len(found.prefixes) == 1:
        return found.prefixes[0]
    if found.prefixes:
        found_text = ", ".join(found.prefixes)
        raise ConnectError(f"several models answer on {DISCOVERY_KEY} ({found_text}): choose one with --key-prefix")
    hint = f" (the server said: {'; '.join(found.refusals)}; pass the server's --token)" if found.refusals else ""
    raise ConnectError(
        f"no rise-serve answered on {DISCOVERY_KEY} via {config.server} within {timeout:g} s{hint}; "
        "if the server uses a custom prefix, pass it with --key-prefix"
    )
