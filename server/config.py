"""rise-serve's configuration, validated once at start."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from ..export.bundle import MANIFEST, is_bundle
from ..export.runtime_options import RuntimeOptions
from ..export.settings import LEGACY_RANGES_HELP
from ..protocol.addresses import check_zenoh_endpoint, parse_host_port
from ..protocol.defaults import DEMO_MODEL_NAME, LOCAL_HTTP_ADDRESS, LOCAL_ZENOH_ENDPOINT, UNTRAINED_DEMO_NAME
from ..protocol.fields import MAX_IMAGE_SIDE
from ..protocol.keys import default_prefix
from ..protocol.options import option, section
from .priority import COMPUTE_PRIORITIES, NICE, check_compute_priority

TRANSPORTS = "transports"


def model_name_for(path: Path | None, untrained_demo: bool = False) -> str:
    if path is None:
        return UNTRAINED_DEMO_NAME if untrained_demo else DEMO_MODEL_NAME
    stem = path.name.removesuffix(".rise") if path.is_dir() else path.stem
    return re.sub(r"[^A-Za-z0-9_-]+", "-", stem).strip("-") or "rise"


@dataclass(frozen=True)
class EngineConfig:
    max_wait_ms: float = option(
        "latency budget of a request without deadline_ms: one the server predicts it cannot answer within "
        "this many ms of receipt is refused 'overloaded' at once, with a retry hint (the latency knob)",
        1000.0,
        metavar="MS",
    )
    max_batch: int = option("largest batch run at once", 8)
    max_delay_ms: float = option(
        "longest a ready batch waits for a request that is about to be ready to join it, ms "
        "(a request that arrives alone never waits)",
        5.0,
    )
    queue_size: int = option(
        "most requests admitted and not yet answered (a memory bound; latency is --max-wait-ms's job)",
        32,
        flag="--queue",
    )
    preprocess_threads: int = option("threads that decode images and preprocess frames to point clouds", 1)
    compute_priority: str = option(
        "how the threads that decode, preprocess and run the model yield a busy CPU to the threads that "
        "receive requests and answer refusals, health checks and metrics: 'nice' runs them --compute-nice "
        "levels lower; 'idle' (Linux SCHED_IDLE) runs them only when no other thread of the server's cgroup "
        "wants a core, and a waking I/O thread takes a core from them at once; use it where the server has "
        "its cgroup to itself (a container, a systemd service), since other busy processes in its cgroup "
        "would starve the model",
        NICE,
        choices=COMPUTE_PRIORITIES,
    )
    compute_nice: int = option(
        "with --compute-priority nice: nice value added to the compute threads (0-19); 0 = same priority",
        5,
        metavar="N",
    )

    def __post_init__(self) -> None:
        if self.max_batch < 1 or self.queue_size < 1 or self.preprocess_threads < 1:
            raise ValueError("max_batch, queue_size and preprocess_threads must be at least 1")
        check_compute_priority(self.compute_priority)
        if not 0 <= self.compute_nice <= 19:
            raise ValueError("compute_nice must be between 0 and 19")
        if not 0 <= self.max_delay_ms <= 10_000:
            raise ValueError("max_delay_ms must be between 0 and 10000")
        if not 0 < self.max_wait_ms <= 600_000:
            raise ValueError("max_wait_ms must be in (0, 600000]")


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
        "Zenoh endpoint to listen on, peer mode (repeatable; not listened on by default when --zenoh-connect or "
        "--zenoh-config is given)",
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
        "JSON5 Zenoh config to start from (TLS, access control); its mode and endpoints hold unless "
        "--zenoh-listen or --zenoh-connect is given",
        None,
        metavar="FILE",
        group=TRANSPORTS,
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
    max_megapixels: float = option(
        "largest accepted frame, millions of pixels (compressed images can declare far more than the body "
        "holds; a larger frame is refused before decoding)",
        16.8,
        metavar="MPIX",
        group="security",
    )
    body_timeout_s: float = option(
        "HTTP: longest pause while a request body arrives; a body that stops short of its Content-Length "
        "is answered 408 and its connection closed",
        5.0,
        metavar="S",
        group="security",
    )
    drain_grace_s: float = option(
        "after a stop signal, keep answering (new requests 'overloaded', /readyz 503) at least this long, so "
        "load balancers see the 503 before the listener closes (Kubernetes: a few seconds)",
        0.0,
        metavar="S",
    )
    legacy_ranges: bool = option(LEGACY_RANGES_HELP, False)
    debug_views: bool = option(
        "keep each robot's last frame (at most 16 in memory) so GET /debug/robots/<id>/view.png can draw it",
        False,
        group="security",
    )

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
        if not 0 < self.max_megapixels <= MAX_IMAGE_SIDE**2 / 1e6:
            raise ValueError(f"max_megapixels must be in (0, {MAX_IMAGE_SIDE**2 / 1e6:g}]")
        if not 0 < self.body_timeout_s <= 600:
            raise ValueError("body_timeout_s must be in (0, 600]")
        if not 0 <= self.drain_grace_s <= 600:
            raise ValueError("drain_grace_s must be in [0, 600]")
        if self.key_prefix is not None and (not self.key_prefix or any(c in self.key_prefix for c in "*$?#")):
            raise ValueError(f"key prefix {self.key_prefix!r} must be a plain key expression (no wildcards)")
        if self.token is not None and not self.token:
            raise ValueError("an empty token would accept everyone; omit it instead")

    def check_files(self) -> None:
        """The files it names exist here (apart from __post_init__: a container's config names its own paths)."""
        if self.ckpt is not None and not self.ckpt.exists():
            raise ValueError(f"--ckpt {self.ckpt}: no such checkpoint file or bundle directory")
        if self.ckpt is not None and self.ckpt.is_dir() and not is_bundle(self.ckpt):
            raise ValueError(
                f"--ckpt {self.ckpt} is a folder without a bundle's {MANIFEST}: give the checkpoint file "
                "(e.g. policy_last.ckpt) or a folder rise-export wrote"
            )
        if self.zenoh_config is not None and not self.zenoh_config.is_file():
            raise ValueError(f"--zenoh-config {self.zenoh_config}: no such file")

    @property
    def model_name(self) -> str:
        return model_name_for(self.ckpt, self.untrained_demo)

    @property
    def prefix(self) -> str:
        return self.key_prefix or default_prefix(self.model_name)

    @property
    def zenoh_mode(self) -> str | None:
        """Connecting to a router without listening is client mode, listening peer mode; with
        neither, a --zenoh-config file's own mode (None)."""
        if self.zenoh_connect and not self.zenoh_listen:
            return "client"
        return "peer" if self.zenoh_listen or self.zenoh_config is None else None

    @property
    def max_payload_bytes(self) -> int:
        return int(self.max_payload_mb * (1 << 20))

    @property
    def max_frame_pixels(self) -> int:
        return int(self.max_megapixels * 1e6)
