"""Checks of a request's frame that need the model's processing settings, made before decoding.

Preprocessing voxelises the whole back-projected cloud before the workspace crop (as the
official pipeline does), so intrinsics that are finite but absurd (fx = 1e-6, cy = 1e11) would
spread the cloud over more voxels than an int32 grid index holds along an axis, or than the exact
replay's packed keys hold in all (fx = fy = 1e-3, a focal length in metres), and the voxeliser
would fail deep inside; such a frame is the client's mistake, refused with a message that says so.
"""

from __future__ import annotations

from ..model.config import ProcessingConfig
from ..protocol.frames import Intrinsics
from ..protocol.wire import ErrorCode, ProtocolError

_GRID_CELLS = 2**31 - 1  # voxel indices are int32 along each axis
# The exact replay packs a voxel's three indices into one float64 key, so the whole grid must hold
# fewer cells than float64 counts exactly (model/voxel_grid.py); a real camera's grid is ~10^8 cells.
_GRID_TOTAL = 2**53


def cloud_span_m(width: int, height: int, k: Intrinsics, depth_trunc: float) -> tuple[float, float]:
    """Upper bounds on the back-projected cloud's extent along x and y, metres.

    x = (u - cx) z / fx for pixels u in [0, width - 1] and depths z in (0, depth_trunc].
    """
    span_x = (max(0.0, width - 1 - k.cx) + max(0.0, k.cx)) * depth_trunc / k.fx
    span_y = (max(0.0, height - 1 - k.cy) + max(0.0, k.cy)) * depth_trunc / k.fy
    return span_x, span_y


def check_projection(
    width: int, height: int, k: Intrinsics, processing: ProcessingConfig, request_id: str | None = None
) -> None:
    """Refuse intrinsics whose back-projection no voxel grid of this model can index."""
    span_x, span_y = cloud_span_m(width, height, k, processing.depth_trunc)
    widest, voxel = max(span_x, span_y), processing.voxel_size
    limit = voxel * _GRID_CELLS
    # cells along each axis, with the grid's half-voxel margins and rounding up
    cells = (span_x / voxel + 2) * (span_y / voxel + 2) * (processing.depth_trunc / voxel + 2)
    if not (widest <= limit and cells < _GRID_TOTAL):  # also catches inf and NaN
        raise ProtocolError(
            ErrorCode.BAD_REQUEST,
            f"intrinsics fx={k.fx:g}, fy={k.fy:g}, cx={k.cx:g}, cy={k.cy:g} for a {width}x{height} image "
            f"back-project depth up to {processing.depth_trunc:g} m over {span_x:.3g} x {span_y:.3g} m, "
            f"more than a {voxel:g} m voxel grid can index ({limit:.3g} m along an axis, {_GRID_TOTAL:.3g} "
            "cells in all): send the colour camera's intrinsics in pixels of this image",
            request_id,
        )
