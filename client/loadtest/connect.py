"""rise-load reaches its server with the kernel's `connect` (protocol/transport/connect.py), and a
fleet through FleetZenohTransport: each simulated robot on the replica its id ranks first."""

from __future__ import annotations

from ...protocol.transport import Transport
from ...protocol.transport.connect import ConnectError, Server, Target
from ...protocol.transport.connect import connect as connect_server
from .config import LoadConfig

__all__ = ["ConnectError", "Target", "connect"]


def connect(config: LoadConfig) -> Target:
    if config.transport == "fleet":
        return _connect_fleet(config)
    return connect_server(Server(config.transport, config.server, config.token, config.key_prefix, config.timeout))


def _connect_fleet(config: LoadConfig) -> Target:
    import zenoh

    from ...protocol.zenoh_config import zenoh_config, zenoh_error_text
    from ..fleet import FleetZenohTransport
    from ..replica_tracker import ReplicaTracker

    # the model and its prefix through the shared keys, as for one server
    found = connect_server(Server("zenoh", config.server, config.token, config.key_prefix, config.timeout))
    found.close()
    assert found.prefix is not None  # a Zenoh target always has one
    prefix = found.prefix
    failed = f"cannot follow the replicas under {prefix} via {config.server}"
    try:
        session = zenoh.open(zenoh_config("client", connect=[config.server]))
    except zenoh.ZError as exc:
        raise ConnectError(f"{failed}: {zenoh_error_text(exc)}") from exc
    try:
        tracker = ReplicaTracker(session, prefix)
    except zenoh.ZError as exc:
        session.close()
        raise ConnectError(f"{failed}: {zenoh_error_text(exc)}") from exc
    if not tracker.live():
        tracker.close()
        session.close()
        raise ConnectError(f"no replica under {prefix} announces itself via {config.server}: are they ready?")

    def make(robot_id: str) -> Transport:
        return FleetZenohTransport(prefix, robot_id, token=config.token, session=session, tracker=tracker)

    def close() -> None:
        tracker.close()
        session.close()

    return Target(found.metadata, config.server, prefix, make, close)
