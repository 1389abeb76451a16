"""RGB-D frame values shared by the robot client, the server and the tools (numpy only)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the colour camera (depth must be registered to colour)."""

    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"intrinsics.{name} must be a finite number, got {value!r}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.fx, self.fy, self.cx, self.cy)


@dataclass(frozen=True)
class RGBD:
    """One aligned colour + depth frame.

    color: uint8 [H, W, 3] RGB. depth: uint16 [H, W], metres = value * depth_scale, 0 = no
    measurement. capture_time: seconds on the robot's monotonic clock when the frame was taken.
    """

    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    depth_scale: float = 0.001
    capture_time: float = 0.0

    def __post_init__(self) -> None:
        if self.color.dtype != np.uint8 or self.color.ndim != 3 or self.color.shape[2] != 3:
            raise ValueError(f"color must be uint8 [H, W, 3], got {self.color.dtype} {self.color.shape}")
        if self.depth.dtype != np.uint16 or self.depth.ndim != 2:
            raise ValueError(f"depth must be uint16 [H, W], got {self.depth.dtype} {self.depth.shape}")
        if self.depth.shape != self.color.shape[:2]:
            raise ValueError(
                f"depth {self.depth.shape} and color {self.color.shape[:2]} sizes differ: align depth to colour"
            )
        if not (isinstance(self.depth_scale, int | float) and math.isfinite(self.depth_scale) and self.depth_scale > 0):
            raise ValueError(
                f"depth_scale must be a positive finite number of metres per unit, got {self.depth_scale!r}"
            )
        if not math.isfinite(self.capture_time):
            raise ValueError("capture_time must be finite")

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])

    def depth_metres(self) -> np.ndarray:
        """float32 metres, rounded once from float64 (what the official RealSense wrapper yields)."""
        return (self.depth.astype(np.float64) * self.depth_scale).astype(np.float32)
