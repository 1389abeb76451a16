"""Checks of a request's frame that need the model's processing settings, made before decoding.

Preprocessing voxelises the whole back-projected cloud before the workspace crop (as the
official pipeline does), so intrinsics that are finite but absurd (fx = 1e-6, cy = 1e11) would
spread the cloud over more voxels than an int32 grid index holds, and the voxeliser would fail
deep inside; such a frame is the client's mistake, and is refused with a message that says so.
"""

from __future__ import annotations

from ..model.config import ProcessingConfig
from ..protocol.frames import Intrinsics
from ..protocol.wire import ErrorCode, ProtocolError

_GRID_CELLS = 2**31 - 1  # voxel indices are int32 along each axis


def widest_cloud_m(width: int, height: int, k: Intrinsics, depth_trunc: float) -> float:
    """An upper bound on the back-projected cloud's extent along x or y, metres.

    x = (u - cx) z / fx for pixels u in [0, width - 1] and depths z in (0, depth_trunc].
    """
    span_x = (max(0.0, width - 1 - k.cx) + max(0.0, k.cx)) * depth_trunc / k.fx
    span_y = (max(0.0, height - 1 - k.cy) + max(0.0, k.cy)) * depth_trunc / k.fy
    return max(span_x, span_y)


def check_projection(
    width: int, height: int, k: Intrinsics, processing: ProcessingConfig, request_id: str | None = None
) -> None:
    """Refuse intrinsics whose back-projection no voxel grid of this model can index."""
    widest = widest_cloud_m(width, height, k, processing.depth_trunc)
    limit = processing.voxel_size * _GRID_CELLS
    if not widest <= limit:  # also catches inf
        raise ProtocolError(
            ErrorCode.BAD_REQUEST,
            f"intrinsics fx={k.fx:g}, fy={k.fy:g}, cx={k.cx:g}, cy={k.cy:g} for a {width}x{height} image "
            f"back-project depth up to {processing.depth_trunc:g} m over {widest:.3g} m, more than the "
            f"{limit:.3g} m a {processing.voxel_size:g} m voxel grid can index: send the colour camera's "
            "intrinsics in pixels of this image",
            request_id,
        )
