"""open3d 0.20 RGB-D back-projection (`PointCloud.create_from_rgbd_image`), bit for bit, in numpy.

What open3d computes, read off cpp/open3d/geometry (RGBDImageFactory.cpp, Image.cpp,
PointCloudFactory.cpp) for a float32 depth image, depth_scale 1 and the identity extrinsic:

* `ConvertDepthToFloatImage`: a depth `d` (float32) becomes 0 when `d >= depth_trunc`,
  the comparison done in float64;
* pixels with `d > 0` are taken row by row (v), column by column (u);
* in float64, `x = (u - cx) * z / fx` and `y = (v - cy) * z / fy`, evaluated left to
  right, `z = d`; the identity pose leaves them unchanged;
* colour = uint8 RGB / 255.0.

`FrameBlocks` computes the points a band of rows at a time for `voxel_grid`, which walks
them twice (keeping the coordinates, ~22 MB for a 1280x720 frame, and computing the colours
again in the second pass).
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np

from ..protocol.frames import RGBD, Intrinsics
from .cloud import float32_at_or_above
from .voxel_grid import BLOCK_POINTS

__all__ = [
    "DepthExtremes",
    "FrameBlocks",
    "backproject",
    "bounds_from_extremes",
    "float32_below",
    "float32_metres",
    "valid_depth_units",
]


def float32_below(depth: np.ndarray, limit: float) -> np.ndarray:
    """`depth < limit` for a float32 array, with the comparison done in float64.

    The smallest float32 t with float64(t) >= limit splits float32 values exactly as
    the float64 comparison does, so the array never has to be widened.
    """
    return depth < float32_at_or_above(limit)


class FrameBlocks:
    """The pixels open3d keeps (0 < depth < depth_trunc) as points, in open3d's order, by bands of rows."""

    def __init__(self, frame: RGBD, depth_trunc: float, block_points: int = BLOCK_POINTS):
        self.depth, self.scale, self.k = frame.depth, frame.depth_scale, frame.intrinsics
        low, high = valid_depth_units(frame.depth_scale, depth_trunc)
        # 0 < metres < depth_trunc is a range of uint16 values (metres grows with the value);
        # the subtraction wraps values below `low` past the top of that range.
        if low <= high:
            self.valid = (frame.depth - np.uint16(low)) <= np.uint16(high - low)
        else:
            self.valid = np.zeros(frame.depth.shape, dtype=bool)
        self.per_row = np.count_nonzero(self.valid, axis=1)
        self.count = int(self.per_row.sum())
        self.column = np.arange(frame.width) - self.k.cx  # u - cx, float64
        self.row = np.arange(frame.height) - self.k.cy
        self.planes = np.ascontiguousarray(np.moveaxis(frame.color, 2, 0))  # [3, H, W]: a mask per channel is fast
        self.band = max(1, block_points // frame.width)
        self.bands = [r for r in range(0, frame.height, self.band) if self.per_row[r : r + self.band].any()]

    def __len__(self) -> int:
        return len(self.bands)

    def xyz(self, block: int) -> np.ndarray:
        rows = self._rows(block)
        mask = self.valid[rows]
        xyz = np.empty((3, int(self.per_row[rows].sum())))
        z = float32_metres(self.depth[rows][mask], self.scale, out=xyz[2])
        np.multiply(np.broadcast_to(self.column, mask.shape)[mask], z, out=xyz[0])
        xyz[0] /= self.k.fx
        np.multiply(np.repeat(self.row[rows], self.per_row[rows]), z, out=xyz[1])
        xyz[1] /= self.k.fy
        return xyz

    def values(self, block: int) -> np.ndarray:
        xyz = self.xyz(block)
        values = np.empty((6, xyz.shape[1]))
        values[:3] = xyz
        self.colors(block, out=values[3:])
        return values

    def colors(self, block: int, out: np.ndarray | None = None) -> np.ndarray:
        """float64 [3, b]: the block's colours, into `out` when given."""
        rows = self._rows(block)
        mask = self.valid[rows]
        if out is None:
            out = np.empty((3, int(self.per_row[rows].sum())))
        for channel, plane in zip(out, self.planes, strict=True):
            np.divide(plane[rows][mask], 255.0, out=channel)
        return out

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-axis (min, max) of all the points, from each column's and row's depth extremes."""
        depth, valid, top = self.depth, self.valid, np.iinfo(np.uint16).max
        nearest = [depth.min(axis=a, where=valid, initial=top) for a in (0, 1)]
        farthest = [depth.max(axis=a, where=valid, initial=0) for a in (0, 1)]
        return bounds_from_extremes(self.k, self.scale, DepthExtremes(*nearest, *farthest))

    def _rows(self, block: int) -> slice:
        return slice(self.bands[block], self.bands[block] + self.band)


class DepthExtremes(NamedTuple):
    """The least and greatest valid depth (uint16 units) of each column and row: 65535 and 0 where none."""

    column_min: np.ndarray
    row_min: np.ndarray
    column_max: np.ndarray
    row_max: np.ndarray


def bounds_from_extremes(k: Intrinsics, depth_scale: float, extremes: DepthExtremes) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis (min, max) of a frame's points, from its depth extremes.

    Along one column x = (u - cx) * z / fx is monotone in z (rounding is monotone), and so is
    y along a row, so the extremes lie at the nearest or farthest depth there.
    """
    columns, rows = extremes.column_max > 0, extremes.row_max > 0  # valid depths are >= 1 unit
    near = [float32_metres(extremes.column_min, depth_scale), float32_metres(extremes.row_min, depth_scale)]
    far = [float32_metres(extremes.column_max, depth_scale), float32_metres(extremes.row_max, depth_scale)]
    column = np.arange(len(columns)) - k.cx  # u - cx, float64
    row = np.arange(len(rows)) - k.cy
    x = np.concatenate([column * z / k.fx for z in (near[0], far[0])])[np.tile(columns, 2)]
    y = np.concatenate([row * z / k.fy for z in (near[1], far[1])])[np.tile(rows, 2)]
    low = np.array([x.min(), y.min(), near[0][columns].min()])
    high = np.array([x.max(), y.max(), far[0][columns].max()])
    return low, high


def float32_metres(units: np.ndarray, depth_scale: float, out: np.ndarray | None = None) -> np.ndarray:
    """RGBD.depth_metres' float32 metres (float64 product, then rounded), widened to float64."""
    metres = np.multiply(units, depth_scale, dtype=np.float64).astype(np.float32)
    if out is None:
        return metres.astype(np.float64)
    out[...] = metres
    return out


def backproject(frame: RGBD, depth_trunc: float) -> tuple[np.ndarray, np.ndarray]:
    """Every pixel with 0 < depth < depth_trunc as a point, in open3d's pixel order.

    Returns (points, colors): float64 [3, N], one contiguous row per axis / channel
    (x, y, z in metres, camera frame; r, g, b in [0, 1]).
    """
    blocks = FrameBlocks(frame, depth_trunc)
    values = np.concatenate([blocks.values(b) for b in range(len(blocks))], axis=1) if len(blocks) else np.zeros((6, 0))
    return values[:3], values[3:]


@lru_cache(maxsize=16)
def valid_depth_units(depth_scale: float, depth_trunc: float) -> tuple[int, int]:
    """The uint16 depth values that open3d keeps: float32 metres in (0, depth_trunc)."""
    metres = (np.arange(2**16, dtype=np.float64) * depth_scale).astype(np.float32)
    kept = np.flatnonzero((metres > 0) & float32_below(metres, depth_trunc))
    return (int(kept[0]), int(kept[-1])) if len(kept) else (1, 0)
