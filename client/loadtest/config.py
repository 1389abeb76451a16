"""What one rise-load invocation does, validated once."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ...protocol.addresses import check_zenoh_endpoint
from ...protocol.defaults import LOCAL_HTTP_URL, LOCAL_ZENOH_ENDPOINT
from ...protocol.images import COLOR_ENCODINGS, DEPTH_ENCODINGS
from ...protocol.keys import DISCOVERY_KEY
from ...protocol.options import option

TRANSPORTS = ("zenoh", "http", "fleet")
DEFAULT_SERVER = {"http": LOCAL_HTTP_URL, "zenoh": LOCAL_ZENOH_ENDPOINT, "fleet": LOCAL_ZENOH_ENDPOINT}
MAX_ROBOTS = 256
LOAD = "load"
SLO = "service-level objectives (exit status 1 when violated, for deployment gates)"


@dataclass(frozen=True)
class LoadConfig:
    frames: Path = option(
        "recorded-frame folder whose frames every robot cycles through (rise-record makes one)", metavar="DIR"
    )
    transport: str = option(
        "how robots reach the server; fleet: every live replica behind a router, each robot on its own "
        "replica as FleetZenohTransport routes it (zenoh through a router loads one replica only)",
        choices=TRANSPORTS,
    )
    server: str = option(  # None: the transport's default, filled in by __post_init__
        f"http: a URL (none: {DEFAULT_SERVER['http']}); zenoh: an endpoint (none: {DEFAULT_SERVER['zenoh']}); "
        "fleet: the router's endpoint",
        None,
        metavar="ADDRESS",
    )
    robots: tuple[int, ...] = option(
        "robot counts; several run one after the other (a sweep)", (1,), metavar="N", group=LOAD
    )
    hz: float = option("requests per second per robot, on a fixed schedule", 10.0, metavar="F", group=LOAD)
    duration: float = option("measured seconds per robot count (after the warm-up)", 10.0, metavar="S", group=LOAD)
    warmup: float = option("seconds of load before measuring, excluded from the results", 1.0, metavar="S", group=LOAD)
    token: str | None = option("access token, if the server requires one", None, metavar="T", env="RISE_SERVE_TOKEN")
    timeout: float = option(
        "seconds before an unanswered request counts as a 'timeout' error", 10.0, metavar="S", group=LOAD
    )
    key_prefix: str | None = option(
        f"Zenoh key prefix of the model (none: discovered by querying {DISCOVERY_KEY}, which finds a server "
        "started with the default prefix rise/<model-name>)",
        None,
        metavar="PREFIX",
    )
    color_encoding: str = option("colour payload encoding", "raw", choices=COLOR_ENCODINGS, group=LOAD)
    depth_encoding: str = option("depth payload encoding", "raw", choices=DEPTH_ENCODINGS, group=LOAD)
    deadline_ms: float | None = option(
        "an ok reply later than this after its intended send is a deadline miss (none: one period)",
        None,
        metavar="MS",
        group=LOAD,
    )
    send_deadline: bool = option(
        "put the deadline in the requests too, so the server answers 'deadline_exceeded' instead of "
        "computing work it starts too late",
        False,
        group=LOAD,
    )
    max_frames: int | None = option(
        "use only the first N recorded frames (less memory); none: all", None, metavar="N", group=LOAD
    )
    seed: int = option("seed of the robots' random schedule phases", 0, metavar="N", group=LOAD)
    capacity: float | None = option(
        "the server's measured capacity, frames/s, drawn as a line in the plot (none: estimated from the "
        "stage times the server reports)",
        None,
        metavar="HZ",
        group=LOAD,
    )

    def __post_init__(self) -> None:
        if self.transport not in TRANSPORTS:
            raise ValueError(f"transport must be one of {TRANSPORTS}, got {self.transport!r}")
        if self.server is None:  # frozen: the transport's default is filled in once, here
            object.__setattr__(self, "server", DEFAULT_SERVER[self.transport])
        if self.transport == "http" and not self.server.startswith(("http://", "https://")):
            raise ValueError(f"for --transport http, --server is a URL like {LOCAL_HTTP_URL}, got {self.server!r}")
        if self.transport in ("zenoh", "fleet"):
            check_zenoh_endpoint(self.server, f"--server (--transport {self.transport})")
        if not self.robots or any(not 1 <= n <= MAX_ROBOTS for n in self.robots):
            raise ValueError(f"robot counts must be between 1 and {MAX_ROBOTS}, got {list(self.robots)}")
        for name in ("hz", "duration", "warmup", "timeout"):  # nan passes every comparison below as false
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"--{name} must be a finite number, got {getattr(self, name)}")
        if self.deadline_ms is not None and not math.isfinite(self.deadline_ms):
            raise ValueError(f"--deadline-ms must be a finite number, got {self.deadline_ms}")
        if not 0 < self.hz <= 1000:
            raise ValueError(f"--hz must be in (0, 1000], got {self.hz}")
        if self.duration <= 0 or self.warmup < 0:
            raise ValueError("--duration must be positive and --warmup non-negative")
        if self.duration * self.hz < 1:
            raise ValueError(f"--duration {self.duration} s at {self.hz} Hz sends no request: lengthen it")
        if self.timeout <= 0:
            raise ValueError("--timeout must be positive")
        if self.color_encoding not in COLOR_ENCODINGS or self.depth_encoding not in DEPTH_ENCODINGS:
            raise ValueError(f"colour encodings: {COLOR_ENCODINGS}; depth encodings: {DEPTH_ENCODINGS}")
        if self.deadline_ms is not None and self.deadline_ms <= 0:
            raise ValueError("--deadline-ms must be positive")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError("--max-frames must be at least 1")
        if self.key_prefix is not None and (not self.key_prefix or any(c in self.key_prefix for c in "*$?# ")):
            raise ValueError(f"--key-prefix {self.key_prefix!r} must be a plain Zenoh key (no wildcards)")
        if self.token is not None and not self.token:
            raise ValueError("--token is empty; omit it for a server without a token")
        if self.capacity is not None and not self.capacity > 0:
            raise ValueError("--capacity must be positive")

    @property
    def period_s(self) -> float:
        return 1.0 / self.hz

    @property
    def late_after_ms(self) -> float:
        """Replies later than this after their intended send count as deadline misses."""
        return self.deadline_ms if self.deadline_ms is not None else 1e3 / self.hz

    def as_dict(self) -> dict[str, Any]:
        """For the report: plain JSON values, never the token."""
        return {
            "frames": str(self.frames),
            "transport": self.transport,
            "server": self.server,
            "robots": list(self.robots),
            "hz": self.hz,
            "duration_s": self.duration,
            "warmup_s": self.warmup,
            "timeout_s": self.timeout,
            "key_prefix": self.key_prefix,
            "color_encoding": self.color_encoding,
            "depth_encoding": self.depth_encoding,
            "deadline_ms": self.late_after_ms,
            "send_deadline": self.send_deadline,
            "max_frames": self.max_frames,
            "seed": self.seed,
            "capacity_hz": self.capacity,
            "token": "set" if self.token else None,
        }


@dataclass(frozen=True)
class Objectives:
    """Service-level objectives a sweep must meet (rise-load exits 1 otherwise)."""

    slo_p99_ms: float | None = option(
        "every robot count's p99 latency must be at most this", None, metavar="MS", group=SLO
    )
    slo_error_rate: float | None = option(
        "every robot count's error fraction must be at most this", None, metavar="FRACTION", group=SLO
    )

    def __post_init__(self) -> None:
        if self.slo_p99_ms is not None and self.slo_p99_ms <= 0:
            raise ValueError("--slo-p99-ms must be positive")
        if self.slo_error_rate is not None and not 0 <= self.slo_error_rate <= 1:
            raise ValueError("--slo-error-rate is a fraction in [0, 1]")
