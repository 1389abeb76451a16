"""RGB-D frame values shared by the robot client, the server and the tools (numpy only)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Real
from typing import Any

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
            if not _finite_number(value):
                raise ValueError(f"intrinsics.{name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.fx, self.fy, self.cx, self.cy)


ACCEPTED_INTRINSICS = (
    "an Intrinsics(fx, fy, cx, cy); a tuple or list (fx, fy, cx, cy); a 3x3 pinhole matrix K "
    "[[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (numpy array or nested list) or the official 3x4 [K | 0]; "
    "or a pyrealsense2 intrinsics object (.fx, .fy, .ppx, .ppy)"
)


def as_intrinsics(value: Any, image_size: tuple[int, int] | None = None) -> Intrinsics:
    """Normalise the forms cameras and calibration tools hand out to `Intrinsics`.

    image_size (width, height), when given, is checked against a pyrealsense2 object's own
    .width/.height: intrinsics of another stream or resolution silently misplace every point.
    """
    if isinstance(value, Intrinsics):
        return value
    if all(hasattr(value, name) for name in ("fx", "fy", "ppx", "ppy")):  # pyrealsense2.intrinsics
        size = (getattr(value, "width", None), getattr(value, "height", None))
        if image_size is not None and None not in size and tuple(size) != tuple(image_size):
            raise ValueError(
                f"the intrinsics are for a {size[0]}x{size[1]} stream but the image is "
                f"{image_size[0]}x{image_size[1]}: use the colour stream's intrinsics at the resolution you stream "
                "(depth aligned to colour)"
            )
        return _intrinsics_from_numbers((value.fx, value.fy, value.ppx, value.ppy), value)
    if isinstance(value, np.ndarray | list | tuple):
        try:
            matrix = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"intrinsics {value!r} are not numbers; pass {ACCEPTED_INTRINSICS}") from None
        if matrix.shape == (4,):
            return _intrinsics_from_numbers(tuple(matrix), value)
        if matrix.shape == (3, 4) and np.all(matrix[:, 3] == 0):
            matrix = matrix[:, :3]
        if matrix.shape == (3, 3):
            return _intrinsics_from_matrix(matrix)
        raise ValueError(f"intrinsics of shape {matrix.shape} are not understood; pass {ACCEPTED_INTRINSICS}")
    raise ValueError(f"intrinsics of type {type(value).__name__} are not understood; pass {ACCEPTED_INTRINSICS}")


def _intrinsics_from_numbers(numbers: tuple[Any, ...], original: Any) -> Intrinsics:
    if not all(_finite_number(v) for v in numbers):
        raise ValueError(f"intrinsics {original!r} are not numbers; pass {ACCEPTED_INTRINSICS}")
    return Intrinsics(*(float(v) for v in numbers))


def _intrinsics_from_matrix(k: np.ndarray) -> Intrinsics:
    zeros = (k[0, 1], k[1, 0], k[2, 0], k[2, 1])
    if not np.isfinite(k).all() or any(abs(z) > 1e-9 for z in zeros) or abs(k[2, 2] - 1.0) > 1e-9:
        raise ValueError(
            f"{k.tolist()} is not a pinhole camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] "
            "(no skew, last row 0 0 1); a calibration with skew or distortion must be undistorted first"
        )
    return Intrinsics(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))


def _finite_number(value: Any) -> bool:
    return isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(value)


@dataclass(frozen=True)
class RGBD:
    """One aligned colour + depth frame.

    color: uint8 [H, W, 3] RGB. depth: uint16 [H, W], metres = value * depth_scale, 0 = no
    measurement. intrinsics: any form `as_intrinsics` accepts, stored as `Intrinsics`.
    capture_time: seconds on the client's clock (time.monotonic()) when the frame was taken;
    0 means "now" (RiseClient stamps it on arrival).
    """

    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    depth_scale: float = 0.001
    capture_time: float = 0.0

    def __post_init__(self) -> None:
        # Everything here raises ValueError: the server turns it into a bad_request reply.
        for name in ("color", "depth"):
            if not isinstance(getattr(self, name), np.ndarray):
                kind = "uint8 [H, W, 3]" if name == "color" else "uint16 [H, W]"
                raise ValueError(f"{name} must be a numpy array ({kind}), got {type(getattr(self, name)).__name__}")
        if self.color.dtype != np.uint8 or self.color.ndim != 3 or self.color.shape[2] != 3:
            raise ValueError(f"color must be uint8 [H, W, 3], got {self.color.dtype} {self.color.shape}")
        if self.depth.dtype != np.uint16 or self.depth.ndim != 2:
            raise ValueError(f"depth must be uint16 [H, W], got {self.depth.dtype} {self.depth.shape}")
        if self.depth.shape != self.color.shape[:2]:
            raise ValueError(
                f"depth {self.depth.shape} and color {self.color.shape[:2]} sizes differ: align depth to colour"
            )
        if 0 in self.depth.shape:
            raise ValueError(f"images must be at least 1x1 pixels, got {self.width}x{self.height}")
        if not (_finite_number(self.depth_scale) and self.depth_scale > 0):
            raise ValueError(
                f"depth_scale must be a positive finite number of metres per unit, got {self.depth_scale!r}"
            )
        if not _finite_number(self.capture_time):
            raise ValueError(
                f"capture_time must be a finite number of seconds (time.monotonic()), got {self.capture_time!r}"
            )
        object.__setattr__(self, "intrinsics", as_intrinsics(self.intrinsics, (self.width, self.height)))
        object.__setattr__(self, "depth_scale", float(self.depth_scale))
        object.__setattr__(self, "capture_time", float(self.capture_time))

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])

    def depth_metres(self) -> np.ndarray:
        """float32 metres, rounded once from float64 (what the official RealSense wrapper yields)."""
        return (self.depth.astype(np.float64) * self.depth_scale).astype(np.float32)
