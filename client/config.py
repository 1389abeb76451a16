"""RiseClient configuration (validated once, frozen)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .calibration import Calibration
from .ensemble import available_modes
from .images import COLOR_ENCODINGS, DEPTH_ENCODINGS
from .options import option
from .safety import SafetyConfig

TRANSPORTS = ("zenoh", "http")


@dataclass(frozen=True)
class ClientConfig:
    transport: str = option("'zenoh' or 'http'", "zenoh")
    endpoint: str = option("zenoh: the server or router endpoint; http: the server URL", "tcp/127.0.0.1:7447")
    key_prefix: str = option("zenoh key prefix of the served model", "rise/rise-demo")
    token: str | None = option("access token, if the server requires one", None)
    robot_id: str = option("identifies this robot in server logs and metrics", "robot")
    calibration: Calibration = field(default_factory=Calibration, metadata={"help": "camera -> base transform"})
    ensemble: str = option(f"temporal ensembling mode, one of {available_modes()}", "rise-act")
    ensemble_params: tuple[tuple[str, float], ...] = option("mode parameters, e.g. (('k', 0.01),)", ())
    control_rate_hz: float = option("how often step() is called; used for pacing checks and defaults", 10.0)
    action_dt_s: float = option("time between consecutive actions of a chunk (the training frame interval)", 0.1)
    action_offset_steps: int = option("chunk element i is due at capture_time + (i + offset) * dt", 0)
    request_horizon_s: float = option("ask for a new chunk when fewer seconds of actions remain buffered", 1.0)
    request_timeout_s: float = option("give up on a reply after this long", 3.0)
    deadline_ms: float | None = option("server-side deadline per request (None: none)", None)
    hold_on_error: bool = option("hold the arm after a server error until a fresh chunk arrives", True)
    backoff_min_s: float = option("first retry delay after a failure", 0.1)
    backoff_max_s: float = option("longest retry delay (reconnect attempts are bounded by it)", 2.0)
    color_encoding: str = option(f"colour payload encoding, one of {COLOR_ENCODINGS}", "raw")
    depth_encoding: str = option(f"depth payload encoding, one of {DEPTH_ENCODINGS}", "raw")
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
