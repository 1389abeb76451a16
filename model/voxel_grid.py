"""open3d 0.20 `PointCloud.voxel_down_sample`, bit for bit and in its row order, in numpy.

What open3d computes (cpp/open3d/geometry/PointCloud.cpp, VoxelDownSample):

* `min_bound - voxel_size * 0.5` is the grid origin (min over the whole cloud, per axis);
  a point's voxel is `int(floor((p - origin) / voxel_size))` per axis, in float64;
* each voxel accumulates its points and colours in point order (`sum += p`, from 0) and
  emits `sum / double(count)`;
* voxels come out in the iteration order of its hash map (`stl_hash_order`), which
  depends on the voxel keys' first-occurrence order.

The cloud is walked in blocks of ~40 k points, small enough to stay in cache, twice:

1. voxel keys, run-length encoded (neighbouring pixels mostly share a voxel: frame 0's
   919 k points are 137 k runs), with a helper thread the later half of the blocks there; a
   table over the runs' key span (a sort where the span is too wide for one) then numbers
   the voxels by first occurrence;
2. the sums: a serial scatter-add (`_add_in_order`) adds one point at a time in point order
   into each voxel's running sum, exactly open3d's sequential accumulation, continued block
   after block (pass 1 keeps each block's coordinates: reading them back beat computing them
   again, 31 against 36 ms per frame at 2 threads, 39 against 43 at 1, interleaved on the
   EPYC). Coordinates and colours are separate sums, so a helper thread can add the
   coordinates and then works out open3d's row order while the caller adds the colours: the
   same sums, at any thread count.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np
import torch

from .stl_hash_order import hash_eigen3, unordered_map_order

__all__ = [
    "BLOCK_POINTS",
    "ArrayBlocks",
    "Grid",
    "PointBlocks",
    "VoxelMeans",
    "point_rows",
    "voxel_down_sample",
    "voxel_means",
    "voxel_means_first_seen",
]

BLOCK_POINTS = 40_960  # points per block: a block's dozen float64 temporaries fit in L2
_INT_MAX = 2**31 - 1
_EXACT_FLOAT_INT = 2**53  # every integer below this is exact in float64


@dataclass(frozen=True)
class VoxelMeans:
    """Voxel averages in open3d's row order. points, colors: float64 [M, 3]."""

    points: np.ndarray
    colors: np.ndarray

    def __len__(self) -> int:
        return int(self.points.shape[0])


class Grid:
    """open3d's voxel grid over one cloud, given the cloud's per-axis min and max."""

    def __init__(self, low: np.ndarray, high: np.ndarray, voxel_size: float):
        half = voxel_size * 0.5
        self.origin = np.asarray(low, dtype=np.float64) - half
        if voxel_size * _INT_MAX < float(np.max(np.asarray(high) + half - self.origin)):
            raise ValueError(f"voxel_size {voxel_size} is too small for a cloud this wide (open3d refuses it too)")
        self.voxel_size = voxel_size
        # floor is monotone, so the highest point has the largest index
        nx, self.ny, self.nz = (int(np.floor((high[a] - self.origin[a]) / voxel_size)) + 1 for a in range(3))
        if nx * self.ny * self.nz >= _EXACT_FLOAT_INT:
            raise ValueError(
                f"a {nx} x {self.ny} x {self.nz} voxel grid is too large for the exact replay's packed keys; "
                "use --preprocess open3d for a cloud this wide"
            )

    @classmethod
    def around(cls, points: np.ndarray, voxel_size: float) -> Grid:
        """open3d's grid over a cloud held in memory (points: float64 [3, N], N >= 1)."""
        return cls(points.min(axis=1), points.max(axis=1), voxel_size)

    def keys(self, xyz: np.ndarray) -> np.ndarray:
        """(ix * ny + iy) * nz + iz of each point (xyz: float64 [3, b]), packed in float64 (exact)."""
        key = self._index(xyz[0], 0)
        key *= self.ny
        key += self._index(xyz[1], 1)
        key *= self.nz
        key += self._index(xyz[2], 2)
        return key

    def meets(self, xyz: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
        """Which points (xyz: float64 [3, b]) lie in a voxel whose mean can lie in [low, high].

        A voxel's mean lies between its points, and a point's voxel index never decreases as
        the point moves up an axis (the same rounding as `keys`), so such a voxel's index lies
        between those of low and high on every axis.
        """
        inside = np.ones(xyz.shape[1], dtype=bool)
        for axis in range(3):
            index = self._index(xyz[axis], axis)
            bounds = self._index(np.array([low[axis], high[axis]], dtype=np.float64), axis)
            inside &= (index >= bounds[0]) & (index <= bounds[1])
        return inside

    def decode(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """int64 keys -> (ix, iy, iz)."""
        rest, iz = np.divmod(keys, self.nz)
        ix, iy = np.divmod(rest, self.ny)
        return ix, iy, iz

    def _index(self, values: np.ndarray, axis: int) -> np.ndarray:
        index = np.subtract(values, self.origin[axis])
        index /= self.voxel_size
        return np.floor(index, out=index)


class PointBlocks(Protocol):
    """A cloud in point order, cut into consecutive blocks."""

    def __len__(self) -> int: ...

    def xyz(self, block: int) -> np.ndarray:
        """float64 [3, b]: the block's coordinates."""
        ...

    def values(self, block: int) -> np.ndarray:
        """float64 [6, b]: the block's coordinates and colours (r, g, b)."""
        ...

    def colors(self, block: int) -> np.ndarray:
        """float64 [3, b]: the block's colours (r, g, b)."""
        ...


class ArrayBlocks:
    """PointBlocks over float64 [3, N] points and colours held in memory."""

    def __init__(self, points: np.ndarray, colors: np.ndarray, block: int = BLOCK_POINTS):
        self.points, self.rgb = points, colors
        self.starts = range(0, points.shape[1], block)
        self.block = block

    def __len__(self) -> int:
        return len(self.starts)

    def xyz(self, block: int) -> np.ndarray:
        return self.points[:, self._slice(block)]

    def values(self, block: int) -> np.ndarray:
        part = self._slice(block)
        return np.concatenate([self.points[:, part], self.rgb[:, part]])

    def colors(self, block: int) -> np.ndarray:
        return self.rgb[:, self._slice(block)]

    def _slice(self, block: int) -> slice:
        return slice(self.starts[block], self.starts[block] + self.block)


def voxel_down_sample(
    points: np.ndarray, colors: np.ndarray, voxel_size: float, helper: Executor | None = None
) -> VoxelMeans:
    """points, colors: float64 [3, N] (one contiguous row per axis / channel), in point order."""
    if points.shape[1] == 0:
        return VoxelMeans(points=np.zeros((0, 3)), colors=np.zeros((0, 3)))
    return voxel_means(ArrayBlocks(points, colors), Grid.around(points, voxel_size), helper)


def point_rows(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An [N, 6] cloud (xyz + rgb) as float64 [3, N] points and colours, one contiguous row per axis
    and channel (open3d's Vector3dVector widens to float64 too; rows per axis suit the voxel pass)."""
    return (
        np.ascontiguousarray(points[:, :3].T, dtype=np.float64),
        np.ascontiguousarray(points[:, 3:].T, dtype=np.float64),
    )


def voxel_means(blocks: PointBlocks, grid: Grid, helper: Executor | None = None) -> VoxelMeans:
    """Per-voxel means of a cloud (at least one point) in open3d's row order.

    helper: a thread that finds the voxels of the later half of the blocks, then sums the
    coordinates and works out the row order while this one sums the colours (the same sums,
    each still in point order); None does all of it here.
    """
    return _rows(
        _first_seen_means(blocks, grid, helper, lambda keys: unordered_map_order(hash_eigen3(*grid.decode(keys))))
    )


def voxel_means_first_seen(blocks: PointBlocks, grid: Grid) -> VoxelMeans:
    """The same means as `voxel_means`, in order of each voxel's first point instead of open3d's."""
    return _rows(_first_seen_means(blocks, grid))


def _rows(means: np.ndarray) -> VoxelMeans:
    return VoxelMeans(points=means[:3].T.copy(), colors=means[3:].T.copy())


def _first_seen_means(
    blocks: PointBlocks,
    grid: Grid,
    helper: Executor | None = None,
    order_of: Callable[[np.ndarray], np.ndarray] | None = None,
) -> np.ndarray:
    """float64 [6, M] voxel means, voxels in order of first occurrence, or in the order that
    `order_of` gives for their int64 [M] voxel keys (computed beside the colour sums)."""
    # Pass 1: run-length encoded voxel keys, block by block (runs never span blocks), the later
    # blocks on the helper thread: each block's runs depend on that block alone.
    if helper is None:
        runs = _block_runs(blocks, grid, range(len(blocks)))
    else:
        split = len(blocks) // 2
        later = helper.submit(_block_runs, blocks, grid, range(split, len(blocks)))
        runs = _block_runs(blocks, grid, range(split)) + later.result()
    block_points = np.cumsum([0] + [r.xyz.shape[1] for r in runs])  # each block's first point, then the total
    run_starts = np.concatenate([r.starts + offset for r, offset in zip(runs, block_points[:-1], strict=True)])
    run_keys = np.concatenate([r.keys for r in runs])
    run_lengths = np.diff(np.append(run_starts, block_points[-1]))
    run_voxel, first_runs = _first_occurrence(run_keys)

    # Pass 2: sums in point order, continued block by block. Coordinates and colours are
    # separate sums, so a helper thread can take the coordinates.
    n_voxels = len(first_runs)
    point_voxel = np.repeat(run_voxel, run_lengths)  # each point's voxel, in point order
    counts = np.bincount(run_voxel, weights=run_lengths, minlength=n_voxels)  # integers: exact in any order
    sums = np.zeros((6, n_voxels))

    def add(rows: slice, values_of: Callable[[int], np.ndarray]) -> None:
        for block in range(len(blocks)):
            _add_rows(sums[rows], point_voxel[block_points[block] : block_points[block + 1]], values_of(block))

    def xyz(block: int) -> np.ndarray:
        return runs[block].xyz

    def coordinates_then_order() -> np.ndarray | None:
        add(slice(0, 3), xyz)
        return order_of(run_keys[first_runs]) if order_of is not None else None

    # the colours' side computes its values as it goes, so the order goes to the other side
    other = helper.submit(coordinates_then_order) if helper is not None else None
    add(slice(3, 6), blocks.colors)
    order = other.result() if other is not None else coordinates_then_order()
    sums /= counts
    return sums if order is None else sums[:, order]


class _BlockRuns(NamedTuple):
    """One block after pass 1: where its runs of equal voxel keys start, their keys, its points."""

    starts: np.ndarray  # int64, within the block
    keys: np.ndarray  # int64
    xyz: np.ndarray  # float64 [3, b], kept for the coordinate sums


def _block_runs(blocks: PointBlocks, grid: Grid, block_range: range) -> list[_BlockRuns]:
    runs = []
    for block in block_range:
        xyz = blocks.xyz(block)
        key = grid.keys(xyz)
        first = _run_starts(key)
        runs.append(_BlockRuns(first, key[first].astype(np.int64), xyz))
    return runs


def _add_rows(sums: np.ndarray, point_voxel: np.ndarray, values: np.ndarray) -> None:
    """Add one block's points (values [R, b], in point order) into the running sums [R, M]."""
    for row in range(len(sums)):
        _add_in_order(sums[row], point_voxel, values[row])


def _add_in_order(target: np.ndarray, index: np.ndarray, values: np.ndarray) -> None:
    """target[index[i]] += values[i] for i = 0, 1, ...: one element at a time, open3d's `sum += p`.

    torch's CPU `index_add_` of a 1-D tensor is that serial loop, as `np.add.at` is, but it
    lets go of the GIL, so a helper thread's sums run beside this thread's.
    """
    torch.from_numpy(target).index_add_(0, torch.from_numpy(index), torch.from_numpy(values))


def _run_starts(key: np.ndarray) -> np.ndarray:
    """Indices where a run of equal consecutive keys begins."""
    change = np.empty(len(key), dtype=bool)
    change[0] = True
    np.not_equal(key[1:], key[:-1], out=change[1:])
    return np.flatnonzero(change)


def _first_occurrence(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Number the distinct keys 0, 1, ... in order of first occurrence.

    Returns (each entry's number, each number's first entry).
    """
    n = len(keys)
    low, high = int(keys.min()), int(keys.max())
    if high - low < max(_TABLE_KEYS_PER_ENTRY * n, _TABLE_MIN_CELLS):
        return _first_occurrence_by_table(keys - low, high - low + 1)
    entry = np.arange(n, dtype=np.int64)
    # key * n + entry is unique, so the fast unstable sort keeps equal keys in entry order
    fits = high < np.iinfo(np.int64).max // n
    by_key = np.argsort(keys * n + entry) if fits else np.argsort(keys, kind="stable")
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


# A frame's run keys span a few hundred thousand grid cells (the scene's bounding box, packed):
# a table over that span numbers them without a sort (frame 0's 137 k runs: 1.7 ms against 6.6 ms
# for the sort, timed side by side in one scratch run).
_TABLE_KEYS_PER_ENTRY = 8
_TABLE_MIN_CELLS = 1 << 21  # 16 MiB of int64 at most when the entries are few


def _first_occurrence_by_table(cells: np.ndarray, span: int) -> tuple[np.ndarray, np.ndarray]:
    """`_first_occurrence` for keys already shifted to 0 .. span-1, through a table over the span."""
    n = len(cells)
    entry = np.arange(n, dtype=np.int64)
    first = np.full(span, n, dtype=np.int64)
    np.minimum.at(first, cells, entry)  # each cell's first entry
    first_of_entry = first[cells]
    is_first = first_of_entry == entry
    number = np.cumsum(is_first) - 1  # an entry that opens its cell gets the next number
    return number[first_of_entry], np.flatnonzero(is_first)
