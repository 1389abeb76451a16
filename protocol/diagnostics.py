"""What the server saw in a frame: input diagnostics and their warnings (telemetry on the wire).

The numbers are computed server-side (`rise_serve.model.diagnostics`) and travel in every chunk
reply, and in `empty_workspace` errors, as a `diagnostics` map beside `timings`: never mixed
into the actions (docs/protocol.md). Warnings carry a stable machine-readable `code` and a
`message` that says what is probably wrong. A receiver treats codes as plain strings, so a
server may add codes within protocol version 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Any

MAX_WARNINGS = 16
MAX_MESSAGE_LENGTH = 1000
MAX_CODE_LENGTH = 64


class WarningCode(str, Enum):
    """The warnings this server version emits (a client must accept others)."""

    NO_DEPTH = "no_depth"  # no pixel has a usable depth
    DEPTH_SCALE = "depth_scale"  # depth median beyond 10 m or under 5 cm
    FEW_POINTS_IN_WORKSPACE = "few_points_in_workspace"  # under 1 % of the points inside the crop box
    FEW_TOKENS = "few_tokens"  # the encoder saw almost nothing
    INTRINSICS_SIZE = "intrinsics_size"  # principal point far from the image centre: another resolution's K


@dataclass(frozen=True)
class InputWarning:
    code: str
    message: str


@dataclass(frozen=True)
class Diagnostics:
    """What one frame looked like to the server.

    points: back-projected points the pipeline keeps (pixels with 0 < depth < depth_trunc; for a
    raw cloud, its rows). points_in_workspace: those inside the workspace crop box. voxels: the
    voxel means inside the box, i.e. the rows given to the encoder. tokens: encoder tokens kept
    (None when the model did not run). The pixel and depth fields are None for a raw cloud;
    depth_*_m are over the pixels with a non-zero depth, in metres (depth * depth_scale).
    """

    points: int
    points_in_workspace: int
    voxels: int | None = None
    tokens: int | None = None
    pixels: int | None = None
    pixels_with_depth: int | None = None
    depth_median_m: float | None = None
    depth_min_m: float | None = None
    depth_max_m: float | None = None
    warnings: tuple[InputWarning, ...] = ()

    @property
    def depth_coverage(self) -> float | None:
        """Fraction of the pixels that have a (non-zero) depth measurement."""
        if self.pixels is None or self.pixels_with_depth is None or self.pixels == 0:
            return None
        return self.pixels_with_depth / self.pixels

    @property
    def workspace_fraction(self) -> float:
        return self.points_in_workspace / self.points if self.points else 0.0

    @property
    def codes(self) -> tuple[str, ...]:
        return tuple(w.code for w in self.warnings)

    def to_message(self) -> dict[str, Any]:
        return {
            "points": self.points,
            "points_in_workspace": self.points_in_workspace,
            "voxels": self.voxels,
            "tokens": self.tokens,
            "pixels": self.pixels,
            "pixels_with_depth": self.pixels_with_depth,
            "depth_coverage": self.depth_coverage,
            "depth_median_m": self.depth_median_m,
            "depth_min_m": self.depth_min_m,
            "depth_max_m": self.depth_max_m,
            "warnings": [{"code": w.code, "message": w.message} for w in self.warnings],
        }

    @classmethod
    def from_message(cls, value: Any) -> Diagnostics:
        """Parse a `diagnostics` map; ValueError says what is malformed (depth_coverage is derived)."""
        if not isinstance(value, dict):
            raise ValueError("diagnostics must be a map")
        counts: dict[str, Any] = {name: _count(value, name, optional=name not in _REQUIRED) for name in _COUNTS}
        metres: dict[str, Any] = {
            name: _metres(value, name) for name in ("depth_median_m", "depth_min_m", "depth_max_m")
        }
        raw = value.get("warnings", [])
        if not isinstance(raw, list) or len(raw) > MAX_WARNINGS:
            raise ValueError(f"diagnostics.warnings must be a list of at most {MAX_WARNINGS} maps")
        return cls(**counts, **metres, warnings=tuple(_warning(item) for item in raw))


_REQUIRED = ("points", "points_in_workspace")
_COUNTS = (*_REQUIRED, "voxels", "tokens", "pixels", "pixels_with_depth")


def _count(message: dict[str, Any], name: str, optional: bool) -> Any:
    value = message.get(name)
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"diagnostics.{name} must be a non-negative integer")
    return value


def _metres(message: dict[str, Any], name: str) -> float | None:
    value = message.get(name)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"diagnostics.{name} must be a finite number or nil")
    return float(value)


def _warning(item: Any) -> InputWarning:
    if not isinstance(item, dict) or not isinstance(item.get("code"), str) or not isinstance(item.get("message"), str):
        raise ValueError("each diagnostics warning must be a map with string code and message")
    code, message = item["code"], item["message"]
    if not code or len(code) > MAX_CODE_LENGTH:
        raise ValueError(f"a warning code must be 1-{MAX_CODE_LENGTH} characters")
    return InputWarning(code=code, message=message[:MAX_MESSAGE_LENGTH])
