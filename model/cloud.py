"""The policy's input cloud and the official steps after voxel down-sampling.

Every preprocessing strategy (`rise_serve.model.preprocess`) ends here: float32 voxel
means, the inclusive workspace crop, ImageNet colour normalisation, int32 coordinates.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .config import ProcessingConfig


@dataclass(frozen=True)
class Cloud:
    """The policy input for one frame, before duplicate removal (official row order).

    feats: float32 [N, 6] = xyz metres (camera frame) + normalised rgb.
    coords: int32 [N, 3] = trunc(xyz / voxel_size).
    """

    feats: np.ndarray
    coords: np.ndarray

    def __len__(self) -> int:
        return int(self.feats.shape[0])


def check_point_array(points: np.ndarray) -> None:
    """A raw cloud must be finite [N, 6]: xyz metres + rgb in [0, 1], camera frame."""
    if points.ndim != 2 or points.shape[1] != 6:
        raise ValueError(f"a point array must be [N, 6] (xyz + rgb), got {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError("point array contains NaN or infinite values")


def finish_cloud(points: np.ndarray, colors: np.ndarray, config: ProcessingConfig) -> Cloud:
    """Voxel means (float64 [M, 3] each, in row order) -> the official policy input."""
    xyz = points.astype(np.float32)
    # The official crop compares float32 values with float64 bounds, inclusive; the nearest float32
    # bounds inward split float32 values the same way, so no column is widened (one per axis: a
    # row-wise `all` over [M, 3] costs six times more).
    low, high = float32_bounds_within(tuple(config.workspace_min), tuple(config.workspace_max))
    inside = (xyz[:, 0] >= low[0]) & (xyz[:, 0] <= high[0])
    for axis in (1, 2):
        inside &= (xyz[:, axis] >= low[axis]) & (xyz[:, axis] <= high[axis])
    if not inside.all():
        xyz, colors = xyz[inside], colors[inside]
    feats = np.empty((len(xyz), 6), dtype=np.float32)
    feats[:, :3] = xyz
    # float32 colours normalised in float64, as numpy promotes them, then rounded to float32
    feats[:, 3:] = (colors.astype(np.float32) - np.asarray(config.img_mean)) / np.asarray(config.img_std)
    coords = (xyz / np.float32(config.voxel_size)).astype(np.int32)  # truncates toward zero
    return Cloud(feats=feats, coords=coords)


def float32_at_or_above(value: float) -> np.float32:
    """The least float32 >= value: float32 v >= value (compared in float64) iff v >= it."""
    nearest = np.float32(value)
    return np.nextafter(nearest, np.float32(np.inf)) if float(nearest) < value else nearest


def float32_at_or_below(value: float) -> np.float32:
    """The greatest float32 <= value: float32 v <= value (compared in float64) iff v <= it."""
    nearest = np.float32(value)
    return np.nextafter(nearest, np.float32(-np.inf)) if float(nearest) > value else nearest


@lru_cache(maxsize=16)
def float32_bounds_within(low: Sequence[float], high: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Per axis, the float32 bounds inward of [low, high] (a config's workspace box: computed once)."""
    inward = (
        np.array([float32_at_or_above(v) for v in low], dtype=np.float32),
        np.array([float32_at_or_below(v) for v in high], dtype=np.float32),
    )
    for bounds in inward:
        bounds.flags.writeable = False  # shared by every call with the same box
    return inward
