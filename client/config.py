"""RiseClient configuration (validated once, frozen)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from ..protocol.calibration import Calibration
from ..protocol.defaults import DEMO_PREFIX, LOCAL_ZENOH_ENDPOINT
from ..protocol.fields import MAX_ID_LENGTH
from ..protocol.images import COLOR_ENCODINGS, DEPTH_ENCODINGS
from ..protocol.options import option, section
from .ensemble import available_modes, ensembler
from .fleet_config import FleetConfig
from .safety import SafetyConfig
from .transports import available_transports, check_transport

# request ids are the robot id plus "-<pid>-<5 digits>-<count>" (policy_client.py), and must fit the wire's limit
MAX_ROBOT_ID_LENGTH = MAX_ID_LENGTH - 32


@dataclass(frozen=True)
class ClientConfig:
    transport: str = option(f"how to reach the server, one of {available_transports()} (client/transports.py)", "zenoh")
    endpoint: str = option(
        "zenoh, fleet: the server or router endpoint (tcp/host:7447); http: the server URL", LOCAL_ZENOH_ENDPOINT
    )
    key_prefix: str = option("zenoh key prefix of the served model (zenoh, fleet)", DEMO_PREFIX)
    zenoh_config: str | None = option(
        "zenoh, fleet: a JSON5 Zenoh config file the session starts from, for TLS or user/password "
        "(deploy/zenoh/client-tls.json5, client-auth.json5); `endpoint` replaces its connect endpoints",
        None,
    )
    fleet: FleetConfig = section("failover and discovery of the 'fleet' transport", FleetConfig)
    token: str | None = option("access token, if the server requires one", None)
    robot_id: str = option("identifies this robot in server logs and metrics", "robot")
    calibration: Calibration = field(default_factory=Calibration, metadata={"help": "camera -> base transform"})
    ensemble: str = option(f"temporal ensembling mode, one of {available_modes()}", "rise-act")
    ensemble_params: tuple[tuple[str, float], ...] = option("mode parameters, e.g. (('k', 0.01),)", ())
    control_rate_hz: float = option(
        "how often step() is called: the length of the tick the motion limits are per (SafetyConfig), "
        "and the request lead",
        10.0,
    )
    action_dt_s: float = option("time between consecutive actions of a chunk (the training frame interval)", 0.1)
    action_offset_steps: int = option("chunk element i is due at capture_time + (i + offset) * dt", 0)
    request_horizon_s: float | None = option(
        "ask for a new chunk when fewer seconds of actions remain covered; None derives it from the measured "
        "round trips (p99 + request_margin_s + one control tick)",
        None,
    )
    request_margin_s: float = option("extra lead on top of the p99 round trip when the horizon is derived", 0.1)
    latency_window: int = option("how many recent round trips the p99 is taken over", 50)
    latency_prior_s: float = option("round trip assumed until 5 have been measured (the larger of the two counts)", 1.0)
    max_in_flight: int = option(
        "most requests out at once; more than one goes out only when a round trip exceeds about half a chunk", 3
    )
    clock_tolerance_s: float = option(
        "refuse frames whose capture_time is further than this from the client clock (another clock)", 5.0
    )
    request_timeout_s: float = option("give up on a reply after this long", 3.0)
    deadline_ms: float | None = option("server-side deadline per request (None: none)", None)
    hold_on_error: bool = option("hold the arm after a server error until a fresh chunk arrives", True)
    backoff_min_s: float = option("first retry delay after a failure", 0.1)
    backoff_max_s: float = option(
        "longest retry delay, also for a server's retry_after_ms hint (reconnect attempts are bounded by it)", 2.0
    )
    color_encoding: str = option(f"colour payload encoding, one of {COLOR_ENCODINGS}", "raw")
    depth_encoding: str = option(f"depth payload encoding, one of {DEPTH_ENCODINGS}", "raw")
    safety: SafetyConfig = field(default_factory=SafetyConfig, metadata={"help": "limits applied before the arm"})

    def __post_init__(self) -> None:
        check_transport(self)
        if self.zenoh_config is not None and not Path(self.zenoh_config).is_file():
            raise ValueError(f"ClientConfig.zenoh_config {self.zenoh_config}: no such file")
        if not all(isinstance(p, tuple) and len(p) == 2 and isinstance(p[0], str) for p in self.ensemble_params):
            raise ValueError(
                f"ensemble_params must be (name, value) pairs, e.g. (('k', 0.01),); got {self.ensemble_params!r}"
            )
        ensembler(self.ensemble, **dict(self.ensemble_params))  # an unknown mode, parameter or value stops here
        for name in (
            "control_rate_hz",
            "action_dt_s",
            "latency_prior_s",
            "clock_tolerance_s",
            "request_timeout_s",
            "backoff_min_s",
            "backoff_max_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"ClientConfig.{name} must be positive, got {value}")
        if self.request_horizon_s is not None and not (
            math.isfinite(self.request_horizon_s) and self.request_horizon_s > 0
        ):
            raise ValueError(f"ClientConfig.request_horizon_s must be positive or None, got {self.request_horizon_s}")
        if not (math.isfinite(self.request_margin_s) and self.request_margin_s >= 0):
            raise ValueError(f"ClientConfig.request_margin_s must be zero or more, got {self.request_margin_s}")
        for name in ("latency_window", "max_in_flight"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"ClientConfig.{name} must be an integer of at least 1, got {getattr(self, name)!r}")
        if self.backoff_max_s < self.backoff_min_s:
            raise ValueError("backoff_max_s must be at least backoff_min_s")
        if self.transport == "fleet" and not self.fleet.attempt_timeout_s < self.request_timeout_s:
            raise ValueError(
                f"ClientConfig.fleet.attempt_timeout_s ({self.fleet.attempt_timeout_s:g} s) must be below "
                f"request_timeout_s ({self.request_timeout_s:g} s): otherwise a replica that does not answer "
                "uses the whole request and no other replica gets a turn"
            )
        if self.color_encoding not in COLOR_ENCODINGS or self.depth_encoding not in DEPTH_ENCODINGS:
            raise ValueError(f"encodings: colour {COLOR_ENCODINGS}, depth {DEPTH_ENCODINGS}")
        if self.deadline_ms is not None and not (math.isfinite(self.deadline_ms) and self.deadline_ms > 0):
            raise ValueError(f"ClientConfig.deadline_ms must be positive or None, got {self.deadline_ms}")
        # it travels in HTTP headers (ASCII only) and inside every request id
        if not (
            isinstance(self.robot_id, str)
            and 0 < len(self.robot_id) <= MAX_ROBOT_ID_LENGTH
            and self.robot_id.isascii()
            and self.robot_id.isprintable()
        ):
            raise ValueError(
                f"robot_id must be 1-{MAX_ROBOT_ID_LENGTH} printable ASCII characters, got {self.robot_id!r}"
            )
