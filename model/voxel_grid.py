"""open3d 0.20 `PointCloud.voxel_down_sample`, bit for bit and in its row order, in numpy.

What open3d computes (cpp/open3d/geometry/PointCloud.cpp, VoxelDownSample):

* `min_bound - voxel_size * 0.5` is the grid origin (min over the whole cloud, per axis);
  a point's voxel is `int(floor((p - origin) / voxel_size))` per axis, in float64;
* each voxel accumulates its points and colours in point order (`sum += p`, from 0) and
  emits `sum / double(count)`;
* voxels come out in the iteration order of its hash map (`stl_hash_order`), keyed by the
  voxel index, which depends on the keys' first-occurrence order.

Neighbouring pixels mostly share a voxel, so the voxel keys are run-length encoded in
point order first: the first occurrence of every key survives, and the distinct-key sort
runs over ~7x fewer entries. `np.bincount` adds its weights one by one in input order,
which is exactly open3d's per-voxel summation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .stl_hash_order import hash_eigen3, unordered_map_order

__all__ = ["VoxelMeans", "voxel_down_sample"]

_INT_MAX = 2**31 - 1
_EXACT_FLOAT_INT = 2**53  # every integer up to this is exact in float64


@dataclass(frozen=True)
class VoxelMeans:
    """Voxel averages in open3d's row order. points, colors: float64 [M, 3]."""

    points: np.ndarray
    colors: np.ndarray

    def __len__(self) -> int:
        return int(self.points.shape[0])


class _Grid:
    """open3d's voxel grid over one cloud: origin and the float64 index arithmetic."""

    def __init__(self, points: np.ndarray, voxel_size: float):
        half = voxel_size * 0.5
        low, high = points.min(axis=1), points.max(axis=1)
        self.origin = low - half
        if voxel_size * _INT_MAX < float(np.max(high + half - self.origin)):
            raise ValueError(f"voxel_size {voxel_size} is too small for a cloud this wide (open3d refuses it too)")
        self.points = points
        self.voxel_size = voxel_size
        # floor is monotone, so the largest index is the highest point's
        self.dims = [int(np.floor((high[a] - self.origin[a]) / voxel_size)) + 1 for a in range(3)]

    def index(self, axis: int, out: np.ndarray | None = None, rows: np.ndarray | None = None) -> np.ndarray:
        """floor((p - origin) / voxel_size) along one axis, float64 (all rows, or `rows`)."""
        values = self.points[axis] if rows is None else self.points[axis, rows]
        out = np.subtract(values, self.origin[axis], out=out)
        out /= self.voxel_size
        return np.floor(out, out=out)

    def indices(self, rows: np.ndarray) -> tuple[np.ndarray, ...]:
        return tuple(self.index(a, rows=rows).astype(np.int64) for a in range(3))


def voxel_down_sample(points: np.ndarray, colors: np.ndarray, voxel_size: float) -> VoxelMeans:
    """points, colors: float64 [3, N] (one contiguous row per axis / channel), in point order."""
    n_points = points.shape[1]
    if n_points == 0:
        return VoxelMeans(points=np.zeros((0, 3)), colors=np.zeros((0, 3)))
    grid = _Grid(points, voxel_size)
    run_starts, run_keys = _run_keys(grid)
    run_lengths = np.diff(np.append(run_starts, n_points))
    run_voxel, first_runs = _first_occurrence(run_keys)

    n_voxels = len(first_runs)
    point_voxel = np.repeat(run_voxel, run_lengths)
    counts = np.bincount(run_voxel, weights=run_lengths, minlength=n_voxels)
    sums = np.empty((6, n_voxels))
    for row, values in enumerate((*points, *colors)):
        sums[row] = np.bincount(point_voxel, weights=values, minlength=n_voxels)
    sums /= counts

    order = unordered_map_order(hash_eigen3(*grid.indices(run_starts[first_runs])))
    means = sums[:, order]
    return VoxelMeans(points=means[:3].T.copy(), colors=means[3:].T.copy())


def _run_keys(grid: _Grid) -> tuple[np.ndarray, np.ndarray]:
    """Start index and one int64 key per run of consecutive points in the same voxel."""
    nx, ny, nz = grid.dims
    if nx * ny * nz >= _EXACT_FLOAT_INT:
        return _wide_run_keys(grid)
    # (ix * ny + iy) * nz + iz packed in float64: exact, and no int64 casts of N values
    key = grid.index(0)
    key *= ny
    scratch = grid.index(1)
    key += scratch
    key *= nz
    key += grid.index(2, out=scratch)
    starts = _run_starts(key[1:] != key[:-1])
    return starts, key[starts].astype(np.int64)


def _wide_run_keys(grid: _Grid) -> tuple[np.ndarray, np.ndarray]:
    """Clouds too wide to pack: compare the three indices, then rank the distinct triples."""
    index = np.stack([grid.index(a) for a in range(3)])
    starts = _run_starts(np.any(index[:, 1:] != index[:, :-1], axis=0))
    _, keys = np.unique(index[:, starts].T, axis=0, return_inverse=True)
    return starts, keys.reshape(-1).astype(np.int64)


def _run_starts(changed: np.ndarray) -> np.ndarray:
    """Indices where a run begins, given `changed[i]` = entry i+1 differs from entry i."""
    return np.flatnonzero(np.concatenate([[True], changed]))


def _first_occurrence(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Number the distinct keys 0, 1, ... in order of first occurrence.

    Returns (each entry's number, each number's first entry).
    """
    n = len(keys)
    entry = np.arange(n, dtype=np.int64)
    if int(keys.max()) < np.iinfo(np.int64).max // n:
        # key * n + entry is unique, so the fast unstable sort keeps equal keys in entry order
        by_key = np.argsort(keys * n + entry)
    else:
        by_key = np.argsort(keys, kind="stable")
    sorted_keys = keys[by_key]
    starts_group = np.concatenate([[True], sorted_keys[1:] != sorted_keys[:-1]])
    group = np.cumsum(starts_group) - 1
    firsts = by_key[starts_group]  # each group's first entry, groups in key order
    is_first = np.zeros(n, dtype=bool)
    is_first[firsts] = True
    number = (np.cumsum(is_first) - 1)[firsts]  # each group's first-occurrence number
    numbers = np.empty(n, dtype=np.int64)
    numbers[by_key] = number[group]
    first_entries = np.empty(len(firsts), dtype=np.int64)
    first_entries[number] = firsts
    return numbers, first_entries
