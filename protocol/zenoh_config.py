"""Zenoh session configuration shared by the server, the client and the router."""

from __future__ import annotations

import json
import re
from collections.abc import Sequence

import zenoh

MODES = ("peer", "client", "router")


def zenoh_config(
    mode: str | None = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    multicast_scouting: bool = False,
    config_file: str | None = None,
) -> zenoh.Config:
    """A zenoh 1.x config with explicit endpoints.

    Multicast scouting is off by default: a robot cell should connect where it is told to,
    not to whatever answers on the LAN. `config_file` (JSON5) is the starting point when given,
    e.g. for TLS or access control (see deploy/zenoh/); mode None keeps the file's mode (peer
    without a file).
    """
    if mode is not None and mode not in MODES:
        raise ValueError(f"zenoh mode must be one of {MODES}, got {mode!r}")
    config = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    if mode is not None or not config_file:
        config.insert_json5("mode", json.dumps(mode or "peer"))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if not config_file:  # a config file's scouting settings are the user's to keep
        config.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
        config.insert_json5("scouting/gossip/enabled", json.dumps(multicast_scouting))
    return config


# zenoh's errors end each cause with the Rust source location it was raised at
# (" at /root/.cargo/git/checkouts/.../endpoint.rs:615."): build paths, not advice.
_SOURCE_LOCATION = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")
_JSON5_MESSAGE = re.compile(r'Json5Err\(Message \{ msg: "(.*?)", location: .*', re.S)


def zenoh_error_text(exc: BaseException) -> str:
    """A zenoh error as one readable line: no Rust source paths, no config-parser wrapping."""
    text = _SOURCE_LOCATION.sub("", str(exc))
    text = _JSON5_MESSAGE.sub(r"\1", text)
    return " ".join(text.split()).rstrip(".!")
