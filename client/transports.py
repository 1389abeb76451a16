"""The transports a RiseClient can use, by name: `ClientConfig.transport` picks one.

| name    | endpoint            | what it reaches                                                        |
|---------|---------------------|------------------------------------------------------------------------|
| `zenoh` | `tcp/host:7447`     | one server, or any one replica, on `<key_prefix>/infer`                 |
| `http`  | `http://host:8000`  | one server's `POST /v1/infer`                                          |
| `fleet` | `tcp/router:7447`   | every live replica under `key_prefix`: this robot's rendezvous choice,  |
|         |                     | the next one when it fails or is full (options: `ClientConfig.fleet`)  |

Another transport is one factory from ClientConfig to a byte transport (infer, metadata, close):

    @register("my-link", check=lambda c: None if c.endpoint.startswith("mylink:") else "a mylink: address")
    def _my_link(config: ClientConfig) -> Transport: ...
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from ..protocol.addresses import check_zenoh_endpoint
from ..protocol.transport import HttpTransport, Transport, ZenohTransport

if TYPE_CHECKING:
    from .config import ClientConfig

TransportFactory = Callable[["ClientConfig"], Transport]
# what a config needs for the transport: None when it has it, else what to give
EndpointCheck = Callable[["ClientConfig"], "str | None"]


@dataclass(frozen=True)
class _Entry:
    build: TransportFactory
    check: EndpointCheck


_REGISTRY: dict[str, _Entry] = {}


def _zenoh_endpoint(config: ClientConfig) -> str | None:
    try:
        check_zenoh_endpoint(config.endpoint, "ClientConfig.endpoint")
    except ValueError as exc:
        return str(exc)
    return None


def _http_url(config: ClientConfig) -> str | None:
    if not config.endpoint.startswith(("http://", "https://")):
        return f"the endpoint must be a URL like http://host:8000, got {config.endpoint!r}"
    return None


def register(name: str, check: EndpointCheck = lambda config: None) -> Callable[[TransportFactory], TransportFactory]:
    """Register `factory` under `name`; `check` says what is wrong with a config's endpoint, if anything."""

    def wrap(factory: TransportFactory) -> TransportFactory:
        _REGISTRY[name] = _Entry(factory, check)
        return factory

    return wrap


def available_transports() -> list[str]:
    return sorted(_REGISTRY)


def check_transport(config: ClientConfig) -> None:
    """ValueError unless `config.transport` is registered and its endpoint suits it."""
    entry = _REGISTRY.get(config.transport)
    if entry is None:
        raise ValueError(f"unknown transport {config.transport!r}; choose one of {available_transports()}")
    problem = entry.check(config)
    if problem is not None:
        raise ValueError(f"transport {config.transport!r}: {problem}")


def make_transport(config: ClientConfig) -> Transport:
    """A new byte transport for `config` (the default `transport_factory` of RiseClient)."""
    check_transport(config)
    return _REGISTRY[config.transport].build(config)


@register("zenoh", check=_zenoh_endpoint)
def _zenoh(config: ClientConfig) -> Transport:
    return ZenohTransport(config.key_prefix, (config.endpoint,), config.token, config_file=config.zenoh_config)


@register("http", check=_http_url)
def _http(config: ClientConfig) -> Transport:
    return HttpTransport(config.endpoint, config.token)


@register("fleet", check=_zenoh_endpoint)
def _fleet(config: ClientConfig) -> Transport:
    from .fleet import FleetZenohTransport  # zenoh's liveliness machinery, only for fleets

    return FleetZenohTransport(
        config.key_prefix,
        config.robot_id,
        connect=(config.endpoint,),
        token=config.token,
        config=config.fleet,
        config_file=config.zenoh_config,
    )
