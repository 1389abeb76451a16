"""The Zenoh key schema: every key expression rise-serve declares or queries, in one place.

    <prefix>/infer, <prefix>/metadata          shared queryables: one replica answers each query
    <prefix>/replica/<zid>/infer, .../metadata one replica's own queryables (fleet routing)
    <prefix>/alive/<zid>                        liveliness token while that replica is ready
    rise/<model-name>                           the default prefix of a served model

A fleet client follows `<prefix>/alive/*` to learn the live replicas, and rise-load finds a
server with the default prefix by querying `rise/*/metadata` (docs/protocol.md).
"""

from __future__ import annotations

ROOT = "rise"
INFER = "infer"
METADATA = "metadata"
ALIVE = "alive"
REPLICA = "replica"


def default_prefix(model_name: str) -> str:
    """The prefix a server uses unless told otherwise: rise/<model-name>."""
    return f"{ROOT}/{model_name}"


def infer_key(prefix: str) -> str:
    return f"{prefix}/{INFER}"


def metadata_key(prefix: str) -> str:
    return f"{prefix}/{METADATA}"


def replica_prefix(prefix: str, replica_id: str) -> str:
    """The prefix under which one replica answers alone (its infer and metadata keys)."""
    return f"{prefix}/{REPLICA}/{replica_id}"


def alive_key(prefix: str, replica_id: str) -> str:
    return f"{prefix}/{ALIVE}/{replica_id}"


def alive_pattern(prefix: str) -> str:
    """Every replica's liveliness token under `prefix`."""
    return alive_key(prefix, "*")


def replica_of_alive_key(prefix: str, key: str) -> str | None:
    """The replica id in `<prefix>/alive/<zid>`; None for any other key."""
    start = alive_key(prefix, "")
    replica = key[len(start) :] if key.startswith(start) else ""
    return replica if replica and "/" not in replica else None


# Every server with a default prefix answers here, so a client can find one without its name.
DISCOVERY_KEY = metadata_key(default_prefix("*"))


def prefix_of_metadata_key(key: str) -> str:
    """`<prefix>/metadata` -> `<prefix>` (the key a discovery reply comes from)."""
    return key.removesuffix(f"/{METADATA}")
