"""rise-serve's configuration, validated once at start."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from ..export.runtime_options import RuntimeOptions
from ..export.settings import LEGACY_RANGES_HELP
from ..protocol.addresses import check_zenoh_endpoint, parse_host_port
from ..protocol.defaults import DEMO_MODEL_NAME, LOCAL_HTTP_ADDRESS, LOCAL_ZENOH_ENDPOINT, UNTRAINED_DEMO_NAME
from ..protocol.keys import default_prefix
from ..protocol.options import option, section

TRANSPORTS = "transports"


def model_name_for(path: Path | None, untrained_demo: bool = False) -> str:
    if path is None:
        return UNTRAINED_DEMO_NAME if untrained_demo else DEMO_MODEL_NAME
    stem = path.name.removesuffix(".rise") if path.is_dir() else path.stem
    return re.sub(r"[^A-Za-z0-9_-]+", "-", stem).strip("-") or "rise"


@dataclass(frozen=True)
class EngineConfig:
    max_batch: int = option("largest batch run at once", 8)
    max_delay_ms: float = option("how long the first request of a batch waits for company, ms", 5.0)
    queue_size: int = option("requests admitted but not finished; beyond it: 'overloaded'", 32, flag="--queue")
    preprocess_threads: int = option("threads for RGB-D -> point cloud preprocessing", 1)

    def __post_init__(self) -> None:
        if self.max_batch < 1 or self.queue_size < 1 or self.preprocess_threads < 1:
            raise ValueError("max_batch, queue_size and preprocess_threads must be at least 1")
        if not 0 <= self.max_delay_ms <= 10_000:
            raise ValueError("max_delay_ms must be between 0 and 10000")


@dataclass(frozen=True)
class ServeConfig:
    ckpt: Path | None = option(
        "checkpoint or bundle directory; none: the built-in demo model (trained on rise-sim demonstrations)", None
    )
    untrained_demo: bool = option("without --ckpt: the official-size model with untrained weights (load tests)", False)
    http: str | None = option(
        "HTTP address", LOCAL_HTTP_ADDRESS, metavar="HOST:PORT", off="do not serve HTTP", group=TRANSPORTS
    )
    zenoh: bool = option("serve over Zenoh", True, off="do not serve Zenoh", group=TRANSPORTS)
    websocket: str | None = option(
        "serve openpi's WebSocket policy protocol here too (openpi_client.WebsocketClientPolicy connects "
        "unmodified; docs/protocol.md)",
        None,
        metavar="HOST:PORT",
        group=TRANSPORTS,
    )
    zenoh_listen: tuple[str, ...] = option(
        "Zenoh endpoint to listen on, peer mode (repeatable; not listened on by default when --zenoh-connect is given)",
        (LOCAL_ZENOH_ENDPOINT,),
        metavar="ENDPOINT",
        repeatable=True,
        group=TRANSPORTS,
    )
    zenoh_connect: tuple[str, ...] = option(
        "Zenoh router to connect to (client mode unless --zenoh-listen is also given; repeatable)",
        (),
        metavar="ENDPOINT",
        repeatable=True,
        group=TRANSPORTS,
    )
    zenoh_config: Path | None = option(
        "JSON5 Zenoh config to start from (TLS, access control)", None, metavar="FILE", group=TRANSPORTS
    )
    key_prefix: str | None = option(
        f"Zenoh key prefix (none: {default_prefix('<model-name>')})", None, metavar="PREFIX", group=TRANSPORTS
    )
    engine: EngineConfig = section("batching and admission", EngineConfig, group="engine")
    runtime: RuntimeOptions = section("how the pipeline uses the hardware", RuntimeOptions, group="engine")
    token: str | None = option(
        "access token clients must present (constant-time compared; none: open)",
        None,
        env="RISE_SERVE_TOKEN",
        group="security",
    )
    max_payload_mb: float = option("largest accepted request body, MiB", 16.0, metavar="MIB", group="security")
    legacy_ranges: bool = option(LEGACY_RANGES_HELP, False)

    def __post_init__(self) -> None:
        if self.ckpt is not None and self.untrained_demo:
            raise ValueError("--untrained-demo replaces --ckpt: pass one of them")
        addresses = {
            flag: parse_host_port(a, flag) for flag, a in (("--http", self.http), ("--websocket", self.websocket)) if a
        }
        if len(addresses) == 2 and addresses["--http"][1] == addresses["--websocket"][1] != 0:
            raise ValueError("--http and --websocket need a port each (openpi's clients connect to their own)")
        for endpoint in self.zenoh_listen:
            check_zenoh_endpoint(endpoint, "--zenoh-listen")
        for endpoint in self.zenoh_connect:
            check_zenoh_endpoint(endpoint, "--zenoh-connect")
        if not self.zenoh and not addresses:
            raise ValueError("nothing to serve on: enable HTTP, Zenoh or the WebSocket")
        if self.zenoh and not (self.zenoh_listen or self.zenoh_connect or self.zenoh_config):
            raise ValueError("Zenoh needs a listen or connect endpoint (or a config file)")
        if not 0 < self.max_payload_mb <= 1024:
            raise ValueError("max_payload_mb must be in (0, 1024]")
        if self.key_prefix is not None and (not self.key_prefix or any(c in self.key_prefix for c in "*$?#")):
            raise ValueError(f"key prefix {self.key_prefix!r} must be a plain key expression (no wildcards)")
        if self.token is not None and not self.token:
            raise ValueError("an empty token would accept everyone; omit it instead")

    def check_files(self) -> None:
        """The files it names exist here (apart from __post_init__: a container's config names its own paths)."""
        if self.ckpt is not None and not self.ckpt.exists():
            raise ValueError(f"--ckpt {self.ckpt}: no such checkpoint file or bundle directory")
        if self.zenoh_config is not None and not self.zenoh_config.is_file():
            raise ValueError(f"--zenoh-config {self.zenoh_config}: no such file")

    @property
    def model_name(self) -> str:
        return model_name_for(self.ckpt, self.untrained_demo)

    @property
    def prefix(self) -> str:
        return self.key_prefix or default_prefix(self.model_name)

    @property
    def zenoh_mode(self) -> str:
        """Connecting to a router without listening is client mode; otherwise peer."""
        return "client" if self.zenoh_connect and not self.zenoh_listen else "peer"

    @property
    def max_payload_bytes(self) -> int:
        return int(self.max_payload_mb * (1 << 20))
