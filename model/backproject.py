"""open3d 0.20 RGB-D back-projection (`PointCloud.create_from_rgbd_image`), bit for bit, in numpy.

What open3d computes, read off cpp/open3d/geometry (RGBDImageFactory.cpp, Image.cpp,
PointCloudFactory.cpp) for a float32 depth image, depth_scale 1 and the identity extrinsic:

* `ConvertDepthToFloatImage`: a depth `d` (float32) becomes 0 when `d >= depth_trunc`,
  the comparison done in float64;
* pixels with `d > 0` are taken row by row (v), column by column (u);
* in float64, `x = (u - cx) * z / fx` and `y = (v - cy) * z / fy`, evaluated left to
  right, `z = d`; the identity pose leaves them unchanged;
* colour = uint8 RGB / 255.0.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from ..client.frames import RGBD

__all__ = ["backproject", "float32_below"]


def float32_below(depth: np.ndarray, limit: float) -> np.ndarray:
    """`depth < limit` for a float32 array, with the comparison done in float64.

    The smallest float32 t with float64(t) >= limit splits float32 values exactly as
    the float64 comparison does, so the array never has to be widened.
    """
    t = np.float32(limit)
    if float(t) < limit:
        t = np.nextafter(t, np.float32(np.inf))
    return depth < t


def backproject(frame: RGBD, depth_trunc: float) -> tuple[np.ndarray, np.ndarray]:
    """Every pixel with 0 < depth < depth_trunc as a point, in open3d's pixel order.

    Returns (points, colors): float64 [3, N], one contiguous row per axis / channel
    (x, y, z in metres, camera frame; r, g, b in [0, 1]).
    """
    low, high = _valid_units(frame.depth_scale, depth_trunc)
    # 0 < metres < depth_trunc is a range of uint16 values (metres grows with the value);
    # the subtraction wraps values below `low` past the top of that range.
    if low <= high:
        valid = (frame.depth - np.uint16(low)) <= np.uint16(high - low)
    else:
        valid = np.zeros(frame.depth.shape, dtype=bool)
    metres = np.multiply(frame.depth[valid], frame.depth_scale, dtype=np.float64).astype(np.float32)
    z = metres.astype(np.float64)  # RGBD.depth_metres (float64 product, float32), widened as open3d does
    k = frame.intrinsics
    points = np.empty((3, len(z)))
    column = np.arange(frame.width) - k.cx  # u - cx, float64
    row = np.arange(frame.height) - k.cy
    np.multiply(np.broadcast_to(column, valid.shape)[valid], z, out=points[0])
    points[0] /= k.fx
    np.multiply(np.broadcast_to(row[:, None], valid.shape)[valid], z, out=points[1])
    points[1] /= k.fy
    points[2] = z

    # Pick whole 3-byte pixels in one pass, then convert each channel to float64.
    color = np.ascontiguousarray(frame.color)
    pixels = color.reshape(-1).view(np.dtype((np.void, 3)))[valid.reshape(-1)]
    rgb = pixels.view(np.uint8).reshape(-1, 3)
    colors = np.empty((3, len(z)))
    np.divide(rgb.T, 255.0, out=colors)
    return points, colors


@lru_cache(maxsize=16)
def _valid_units(depth_scale: float, depth_trunc: float) -> tuple[int, int]:
    """The uint16 depth values that open3d keeps: float32 metres in (0, depth_trunc)."""
    metres = (np.arange(2**16, dtype=np.float64) * depth_scale).astype(np.float32)
    kept = np.flatnonzero((metres > 0) & float32_below(metres, depth_trunc))
    return (int(kept[0]), int(kept[-1])) if len(kept) else (1, 0)
