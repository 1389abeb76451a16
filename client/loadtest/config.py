"""What one rise-load invocation does, validated once."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ...protocol.images import COLOR_ENCODINGS, DEPTH_ENCODINGS
from ...protocol.options import option

TRANSPORTS = ("zenoh", "http")
DEFAULT_SERVER = {"http": "http://127.0.0.1:8000", "zenoh": "tcp/127.0.0.1:7447"}
_ZENOH_ENDPOINT = re.compile(r"^[a-z0-9]+/\S+$")  # e.g. tcp/127.0.0.1:7447, tls/host:7447, udp/[::1]:7447
MAX_ROBOTS = 256


def _required(text: str) -> Any:
    return field(metadata={"help": text})


@dataclass(frozen=True)
class LoadConfig:
    frames: Path = _required("recorded-frame folder whose frames every robot cycles through")
    transport: str = _required("zenoh or http")
    server: str = _required("http(s):// URL for http, a Zenoh endpoint (tcp/HOST:PORT) for zenoh")
    robots: tuple[int, ...] = option("robot counts; several run one after the other (a sweep)", (1,))
    hz: float = option("requests per second per robot, on a fixed schedule", 10.0)
    duration: float = option("measured seconds per robot count (after the warm-up)", 10.0)
    warmup: float = option("seconds of load before measuring, excluded from the results", 1.0)
    token: str | None = option("access token, if the server requires one", None)
    timeout: float = option("seconds before an unanswered request counts as a 'timeout' error", 10.0)
    key_prefix: str | None = option("Zenoh key prefix; None: discovered by querying rise/*/metadata", None)
    color_encoding: str = option(f"colour payload encoding: {', '.join(COLOR_ENCODINGS)}", "raw")
    depth_encoding: str = option(f"depth payload encoding: {', '.join(DEPTH_ENCODINGS)}", "raw")
    deadline_ms: float | None = option("a reply later than this after its send time is a miss; None: 1 period", None)
    send_deadline: bool = option("also send deadline_ms, so the server drops work it would start too late", False)
    max_frames: int | None = option("use only the first N recorded frames (less memory); None: all", None)
    seed: int = option("seed of the robots' random schedule phases", 0)

    def __post_init__(self) -> None:
        if self.transport not in TRANSPORTS:
            raise ValueError(f"transport must be one of {TRANSPORTS}, got {self.transport!r}")
        if self.transport == "http" and not self.server.startswith(("http://", "https://")):
            raise ValueError(f"for --transport http, --server is a URL like http://127.0.0.1:8000, got {self.server!r}")
        if self.transport == "zenoh" and not _ZENOH_ENDPOINT.match(self.server):
            raise ValueError(
                f"for --transport zenoh, --server is a Zenoh endpoint like tcp/127.0.0.1:7447, got {self.server!r}"
            )
        if not self.robots or any(not 1 <= n <= MAX_ROBOTS for n in self.robots):
            raise ValueError(f"robot counts must be between 1 and {MAX_ROBOTS}, got {list(self.robots)}")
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
            "token": "set" if self.token else None,
        }
