"""The exact preprocessing of an RGB-D frame through the compiled voxel sums (`voxel_kernel.c`).

The same float64 operations as the numpy replay (`backproject`, `voxel_grid`) in one pass
over the frame, without the numpy replay's temporaries: bit-identical rows in open3d's order.
The extension is built by `pip install` where a C compiler is found; without it `available()`
is False and the exact preprocessing runs the numpy replay instead.

With a helper thread, the helper adds the colours while the caller adds the coordinates and
then works out open3d's row order; each side numbers the voxels itself, the same way. The row
order is replayed in C too (`open3d_row_order`: libstdc++'s table walked node by node, where
`stl_hash_order` sorts per growth segment; tests/test_stl_hash_order.py holds the two together).
"""

from __future__ import annotations

import ctypes
from concurrent.futures import Executor

import numpy as np

from ..protocol.frames import RGBD
from .backproject import DepthExtremes, bounds_from_extremes, valid_depth_units
from .native import COUNT, POINTER, NativeLibrary
from .stl_hash_order import LIBSTDCXX_BUCKET_COUNTS, check_key_count
from .voxel_grid import Grid, VoxelMeans

__all__ = ["NOT_BUILT", "available", "frame_voxel_means", "open3d_row_order", "use_compiled"]

NOT_BUILT = (
    "the compiled voxel sums (rise_serve.model._voxel_kernel) are not built: reinstall rise-serve where a C "
    "compiler is found (apt-get install gcc), e.g. pip install --force-reinstall --no-deps -e ."
)

_PART_ALL, _PART_POINTS, _PART_COLOURS = 0, 1, 2
_ERRORS = {-1: "out of memory", -2: "more voxels than points", -3: "unknown part", -4: "a point outside the grid"}


class _Geometry(ctypes.Structure):
    _fields_ = [
        ("cx", ctypes.c_double),
        ("cy", ctypes.c_double),
        ("fx", ctypes.c_double),
        ("fy", ctypes.c_double),
        ("depth_scale", ctypes.c_double),
        ("origin", ctypes.c_double * 3),
        ("voxel_size", ctypes.c_double),
        ("ny", ctypes.c_double),
        ("nz", ctypes.c_double),
    ]


_LIBRARY = NativeLibrary(
    "rise_serve.model._voxel_kernel",
    {
        "rise_depth_extremes": (POINTER, COUNT, COUNT, COUNT, COUNT, POINTER, POINTER, POINTER, POINTER),
        "rise_open3d_order": (POINTER, COUNT, COUNT, COUNT, POINTER, COUNT, POINTER),
        "rise_frame_voxel_sums": (
            *(POINTER, POINTER, COUNT, COUNT, COUNT, COUNT, ctypes.POINTER(_Geometry), ctypes.c_int, COUNT),
            *(POINTER, POINTER, POINTER, POINTER),
        ),
    },
    NOT_BUILT,
)


def available() -> bool:
    """Whether the compiled voxel sums were built with this installation."""
    return _LIBRARY.library is not None


def _checked(status: int, what: str) -> int:
    """A C call's result, or the error its negative status names."""
    if status == -1:
        raise MemoryError(f"the compiled {what} ran out of memory")
    if status < 0:
        raise RuntimeError(f"the compiled {what} failed: {_ERRORS.get(status, status)}")
    return status


def use_compiled(asked: bool | None) -> bool:
    """Whether a preprocessor runs frames through the compiled sums: `asked`, or where they were built
    (None); asking for them where they were not built raises, saying how to build them."""
    if asked and not available():
        raise RuntimeError(NOT_BUILT)
    return available() if asked is None else asked


def _address(array: np.ndarray | None) -> int | None:
    return None if array is None else array.ctypes.data


def frame_voxel_means(
    frame: RGBD, depth_trunc: float, voxel_size: float, helper: Executor | None = None, open3d_order: bool = True
) -> VoxelMeans:
    """open3d's voxel means of the frame's points (0 < depth < depth_trunc), in open3d's row order
    (open3d_order=False: in order of each voxel's first pixel, `voxel_means_first_seen`'s order)."""
    lib = _LIBRARY.loaded()
    depth = np.ascontiguousarray(frame.depth, dtype=np.uint16)
    colour = np.ascontiguousarray(frame.color, dtype=np.uint8)
    height, width = depth.shape
    if colour.shape != (height, width, 3):  # RGBD checks it too; the C code reads both by these sizes
        raise ValueError(f"colour {colour.shape} does not match depth {depth.shape}: expected ({height}, {width}, 3)")
    low, high = valid_depth_units(frame.depth_scale, depth_trunc)
    if low > high:
        return _empty()
    span = high - low
    extremes = DepthExtremes(*(np.empty(n, dtype=np.uint16) for n in (width, height, width, height)))
    status = lib.rise_depth_extremes(
        _address(depth),
        height,
        width,
        low,
        span,
        *(_address(e) for e in (extremes.column_min, extremes.column_max)),
        *(_address(e) for e in (extremes.row_min, extremes.row_max)),
    )
    count = _checked(status, "depth extremes")
    if count == 0:
        return _empty()
    grid = Grid(*bounds_from_extremes(frame.intrinsics, frame.depth_scale, extremes), voxel_size)
    k = frame.intrinsics
    geometry = _Geometry(
        k.cx, k.cy, k.fx, k.fy, frame.depth_scale, (ctypes.c_double * 3)(*grid.origin), voxel_size, grid.ny, grid.nz
    )
    # at most one voxel per point; only the voxels' rows are ever touched
    point_sums, colour_sums = np.empty((count, 3)), np.empty((count, 3))
    counts, keys = np.empty(count), np.empty(count, dtype=np.int64)

    def sums(part: int, with_keys: bool) -> int:
        n = lib.rise_frame_voxel_sums(
            _address(depth),
            _address(colour),
            height,
            width,
            low,
            span,
            ctypes.byref(geometry),
            part,
            count,
            _address(point_sums),
            _address(colour_sums),
            _address(counts),
            _address(keys) if with_keys else None,
        )
        return _checked(n, "voxel sums")

    def row_order(voxels: int) -> np.ndarray | slice:
        return open3d_row_order(keys[:voxels], grid) if open3d_order else slice(None)

    if helper is None:
        voxels = sums(_PART_ALL, True)
        order = row_order(voxels)
    else:
        colours = helper.submit(sums, _PART_COLOURS, False)  # ctypes lets go of the GIL for the call
        voxels = sums(_PART_POINTS, True)
        order = row_order(voxels)
        if colours.result() != voxels:
            raise RuntimeError("the two halves of the voxel sums numbered the voxels differently")
    per_voxel = counts[:voxels, None]
    return VoxelMeans(points=(point_sums[:voxels] / per_voxel)[order], colors=(colour_sums[:voxels] / per_voxel)[order])


def open3d_row_order(keys: np.ndarray, grid: Grid) -> np.ndarray:
    """`unordered_map_order(hash_eigen3(*grid.decode(keys)))` in C: the same ranks, one pass."""
    lib = _LIBRARY.loaded()
    check_key_count(len(keys))
    keys = np.ascontiguousarray(keys, dtype=np.int64)
    order = np.empty(len(keys), dtype=np.int64)
    status = lib.rise_open3d_order(
        _address(keys), len(keys), grid.ny, grid.nz, _address(_SCHEDULE), len(_SCHEDULE), _address(order)
    )
    _checked(status, "row-order replay")
    return order


_SCHEDULE = np.array(LIBSTDCXX_BUCKET_COUNTS, dtype=np.int64)


def _empty() -> VoxelMeans:
    return VoxelMeans(points=np.zeros((0, 3)), colors=np.zeros((0, 3)))
