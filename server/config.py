"""rise-serve's configuration, validated once at start."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from ..client.options import option
from ..export.runtime import RuntimeOptions
from .engine import EngineConfig


def parse_host_port(value: str) -> tuple[str, int]:
    host, sep, port = value.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"expected HOST:PORT, got {value!r}")
    return host.strip("[]"), int(port)


def model_name_for(path: Path | None, untrained_demo: bool = False) -> str:
    if path is None:
        return "rise-demo-untrained" if untrained_demo else "rise-demo"
    stem = path.name.removesuffix(".rise") if path.is_dir() else path.stem
    return re.sub(r"[^A-Za-z0-9_-]+", "-", stem).strip("-") or "rise"


@dataclass(frozen=True)
class ServeConfig:
    ckpt: Path | None = option("checkpoint or bundle; None serves the built-in demo model", None)
    untrained_demo: bool = option("without ckpt: the untrained official-size model instead (load tests)", False)
    http: str | None = option("HOST:PORT for HTTP, None disables it", "127.0.0.1:8000")
    zenoh: bool = option("serve over Zenoh", True)
    zenoh_listen: tuple[str, ...] = option("Zenoh endpoints to listen on (peer mode)", ("tcp/127.0.0.1:7447",))
    zenoh_connect: tuple[str, ...] = option("Zenoh endpoints to connect to (a router: client mode)", ())
    zenoh_config: Path | None = option("JSON5 Zenoh config to start from (TLS, access control)", None)
    key_prefix: str | None = option("Zenoh key prefix; default rise/<model-name>", None)
    engine: EngineConfig = field(default_factory=EngineConfig)
    runtime: RuntimeOptions = field(default_factory=RuntimeOptions)
    token: str | None = option("access token required from clients (constant-time compared)", None)
    max_payload_mb: float = option("largest accepted request body, MiB", 16.0)
    legacy_ranges: bool = option("normalisation of checkpoints trained before Feb 2025", False)

    def __post_init__(self) -> None:
        if self.ckpt is not None and self.untrained_demo:
            raise ValueError("--untrained-demo replaces --ckpt: pass one of them")
        if self.http is not None:
            parse_host_port(self.http)
        if not self.zenoh and self.http is None:
            raise ValueError("nothing to serve on: enable HTTP or Zenoh")
        if self.zenoh and not (self.zenoh_listen or self.zenoh_connect or self.zenoh_config):
            raise ValueError("Zenoh needs a listen or connect endpoint (or a config file)")
        if not 0 < self.max_payload_mb <= 1024:
            raise ValueError("max_payload_mb must be in (0, 1024]")
        if self.key_prefix is not None and (not self.key_prefix or any(c in self.key_prefix for c in "*$?#")):
            raise ValueError(f"key prefix {self.key_prefix!r} must be a plain key expression (no wildcards)")
        if self.token is not None and not self.token:
            raise ValueError("an empty token would accept everyone; omit it instead")

    @property
    def model_name(self) -> str:
        return model_name_for(self.ckpt, self.untrained_demo)

    @property
    def prefix(self) -> str:
        return self.key_prefix or f"rise/{self.model_name}"

    @property
    def zenoh_mode(self) -> str:
        """Connecting to a router without listening is client mode; otherwise peer."""
        return "client" if self.zenoh_connect and not self.zenoh_listen else "peer"

    @property
    def max_payload_bytes(self) -> int:
        return int(self.max_payload_mb * (1 << 20))
