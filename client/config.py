"""RiseClient configuration (validated once, frozen)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from .calibration import Calibration
from .ensemble import available_modes
from .images import COLOR_ENCODINGS, DEPTH_ENCODINGS
from .safety import SafetyConfig

TRANSPORTS = ("zenoh", "http")


def _help(text: str, default: Any) -> Any:
    return field(default=default, metadata={"help": text})


@dataclass(frozen=True)
class ClientConfig:
    transport: str = _help("'zenoh' or 'http'", "zenoh")
    endpoint: str = _help("zenoh: the server or router endpoint; http: the server URL", "tcp/127.0.0.1:7447")
    key_prefix: str = _help("zenoh key prefix of the served model", "rise/rise-demo-untrained")
    token: str | None = _help("access token, if the server requires one", None)
    robot_id: str = _help("identifies this robot in server logs and metrics", "robot")
    calibration: Calibration = field(default_factory=Calibration, metadata={"help": "camera -> base transform"})
    ensemble: str = _help(f"temporal ensembling mode, one of {available_modes()}", "rise-act")
    ensemble_params: tuple[tuple[str, float], ...] = _help("mode parameters, e.g. (('k', 0.01),)", ())
    control_rate_hz: float = _help("how often step() is called; used for pacing checks and defaults", 10.0)
    action_dt_s: float = _help("time between consecutive actions of a chunk (the training frame interval)", 0.1)
    action_offset_steps: int = _help("chunk element i is due at capture_time + (i + offset) * dt", 0)
    request_horizon_s: float = _help("ask for a new chunk when fewer seconds of actions remain buffered", 1.0)
    request_timeout_s: float = _help("give up on a reply after this long", 3.0)
    deadline_ms: float | None = _help("server-side deadline per request (None: none)", None)
    hold_on_error: bool = _help("hold the arm after a server error until a fresh chunk arrives", True)
    backoff_min_s: float = _help("first retry delay after a failure", 0.1)
    backoff_max_s: float = _help("longest retry delay (reconnect attempts are bounded by it)", 2.0)
    color_encoding: str = _help(f"colour payload encoding, one of {COLOR_ENCODINGS}", "raw")
    depth_encoding: str = _help(f"depth payload encoding, one of {DEPTH_ENCODINGS}", "raw")
    safety: SafetyConfig = field(default_factory=SafetyConfig, metadata={"help": "limits applied before the arm"})

    def __post_init__(self) -> None:
        if self.transport not in TRANSPORTS:
            raise ValueError(f"transport must be one of {TRANSPORTS}, got {self.transport!r}")
        if self.transport == "http" and not self.endpoint.startswith(("http://", "https://")):
            raise ValueError(f"an http endpoint is a URL like http://host:8000, got {self.endpoint!r}")
        if self.ensemble not in available_modes():
            raise ValueError(f"unknown ensembling mode {self.ensemble!r}; choose one of {available_modes()}")
        for name in (
            "control_rate_hz",
            "action_dt_s",
            "request_horizon_s",
            "request_timeout_s",
            "backoff_min_s",
            "backoff_max_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ClientConfig.{name} must be positive, got {value}")
        if self.backoff_max_s < self.backoff_min_s:
            raise ValueError("backoff_max_s must be at least backoff_min_s")
        if self.color_encoding not in COLOR_ENCODINGS or self.depth_encoding not in DEPTH_ENCODINGS:
            raise ValueError(f"encodings: colour {COLOR_ENCODINGS}, depth {DEPTH_ENCODINGS}")
        if not self.robot_id:
            raise ValueError("robot_id must not be empty")
