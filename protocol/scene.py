"""What the encoder got for one frame, sent back when a request asks for it (`want: ["scene"]`).

Not telemetry: a normal reply never carries it (docs/protocol.md). The server sends the voxel
means it cropped and gave the encoder (camera frame, metres) in their true colours, and the
encoder's output cells, so a person can draw exactly what that server computed (`rise-view
--server`). Bounded by the frame: at most one row per voxel the encoder saw, 15 bytes each.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .arrays import pack_array, unpack_array
from .fields import FieldError

__all__ = ["SCENE", "WANTS", "Scene"]

SCENE = "scene"
WANTS = (SCENE,)  # what a request may ask for in `want`, beyond the actions


@dataclass(frozen=True)
class Scene:
    """points: float32 [N, 3], the voxel means inside the workspace box (the encoder's input rows,
    camera frame, metres); colors: uint8 [N, 3], their RGB; token_cells: int32 [C, 3], the
    encoder's output cells (a cell spans [c, c + 1) * cell_size metres per axis)."""

    points: np.ndarray
    colors: np.ndarray
    token_cells: np.ndarray
    cell_size: float

    def to_message(self) -> dict[str, Any]:
        return {
            "points": pack_array(np.asarray(self.points, dtype="<f4")),
            "colors": pack_array(np.asarray(self.colors, dtype=np.uint8)),
            "token_cells": pack_array(np.asarray(self.token_cells, dtype="<i4")),
            "cell_size": float(self.cell_size),
        }

    @classmethod
    def from_message(cls, value: Any) -> Scene:
        """Parse a `scene` map; FieldError says what is malformed."""
        if not isinstance(value, dict):
            raise FieldError("scene must be a map")
        points = _rows(value, "points", np.float32)
        colors = _rows(value, "colors", np.uint8)
        cells = _rows(value, "token_cells", np.int32)
        if len(colors) != len(points):
            raise FieldError(f"scene has {len(points)} points but {len(colors)} colours")
        if not np.isfinite(points).all():
            raise FieldError("scene.points must be finite")
        size = value.get("cell_size")
        if isinstance(size, bool) or not isinstance(size, int | float) or not (math.isfinite(size) and size > 0):
            raise FieldError("scene.cell_size must be a positive number of metres")
        return cls(points=points, colors=colors, token_cells=cells, cell_size=float(size))


def _rows(message: dict[str, Any], name: str, dtype: type) -> np.ndarray:
    array = unpack_array(message.get(name), f"scene.{name}")
    if array.dtype != np.dtype(dtype) or array.ndim != 2 or array.shape[1] != 3:
        raise FieldError(f"scene.{name} must be {np.dtype(dtype).name} [N, 3]")
    return array
