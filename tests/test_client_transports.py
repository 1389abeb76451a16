"""The client's transports by name (client/transports.py): validation and registration.

The transports themselves run against real servers in test_server.py, test_rise_client.py
(including 'fleet' picked by name) and test_fleet*.py.
"""

from __future__ import annotations

import pytest

from rise_serve.client import transports
from rise_serve.client.config import ClientConfig
from rise_serve.client.transports import available_transports, make_transport


def test_the_shipped_transports_are_registered():
    assert {"zenoh", "http", "fleet"} <= set(available_transports())


def test_an_unknown_transport_lists_the_registered_names():
    with pytest.raises(ValueError) as caught:
        ClientConfig(transport="carrier-pigeon")
    message = str(caught.value)
    assert "carrier-pigeon" in message
    assert all(repr(name) in message for name in available_transports())


@pytest.mark.parametrize(
    ("transport", "endpoint", "hint"),
    [
        ("http", "tcp/127.0.0.1:7447", "http://host:8000"),
        ("zenoh", "http://127.0.0.1:8000", "e.g. tcp/0.0.0.0:7447"),
        ("fleet", "router-host", "e.g. tcp/HOST:PORT"),
    ],
)
def test_an_endpoint_of_the_wrong_kind_says_what_to_give(transport, endpoint, hint):
    with pytest.raises(ValueError, match=f"transport '{transport}'") as caught:
        ClientConfig(transport=transport, endpoint=endpoint)
    assert hint in str(caught.value) and repr(endpoint) in str(caught.value)


def test_a_registered_transport_is_picked_by_name(monkeypatch):
    monkeypatch.setattr(transports, "_REGISTRY", dict(transports._REGISTRY))  # undone after the test

    class Loopback:
        def __init__(self, config: ClientConfig):
            self.config = config

        def infer(self, payload: bytes, timeout: float, hints: object = None) -> bytes:
            return payload

        def metadata(self, timeout: float) -> bytes:
            return b""

        def close(self) -> None:
            pass

    transports.register("loopback", check=lambda c: None if c.endpoint.startswith("loop:") else "a loop: address")(
        Loopback
    )
    assert "loopback" in available_transports()
    with pytest.raises(ValueError, match="a loop: address"):
        ClientConfig(transport="loopback")
    config = ClientConfig(transport="loopback", endpoint="loop:7")
    made = make_transport(config)
    assert isinstance(made, Loopback) and made.config is config
