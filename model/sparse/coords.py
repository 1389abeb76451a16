"""Coordinate sets and neighbour maps for sparse convolution, in plain torch.

Coordinates are int64 rows (batch, x, y, z) in input-voxel units, as in MinkowskiEngine.
A `CoordinateManager` is shared by every tensor of one forward pass and caches the
coordinate set of each tensor stride and every neighbour map built between them.

Finding neighbours is the expensive part of a sparse convolution. Each coordinate set
keeps a dense lookup grid over its (padded) bounding box when that grid is small, which
turns a neighbour query into one array read; a tabletop cloud at 5 mm needs well under
a million cells. Larger or much sparser sets fall back to sorted keys and binary search.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass

import numpy as np
import torch

from . import sparse_kernel
from .kernel_map import (
    KernelMap,
    NeighbourTable,
    map_from_blocks,
    pairs_from_rows,
    symmetric_map,
    symmetric_pairs,
    table_from_rows,
)

_COORD_BITS = 18
_COORD_OFFSET = 1 << (_COORD_BITS - 1)
_COORD_MASK = (1 << _COORD_BITS) - 1
COORD_LIMIT = 1 << 16  # |x|, |y|, |z| in voxels; leaves room in each key field for offsets
MAX_BATCH = 1 << (63 - 3 * _COORD_BITS)
DENSE_GRID_MAX_CELLS = 1 << 24  # 128 MiB of int64
# A grid costs one pass over all its cells (fresh memory, so page faults too); sorted keys cost a
# sort of the rows and a binary search per query. Real frames have ~20 cells of bounding box per
# voxel at any batch size; a batch of 32 simulated frames has ~330 (47 k rows in a 15.7 M-cell
# box), and there sorting deduplicates in 7 ms where filling the grid alone took 45 ms.
GRID_MAX_CELLS_PER_ROW = 256
_GRID_PAD = 2  # cells of margin around the bounding box: covers k<=3 kernels at stride ratio <=2


def pack_keys(coords: torch.Tensor) -> torch.Tensor:
    """(batch, x, y, z) rows -> one int64 key each; ascending keys = lexicographic rows."""
    c = coords.to(torch.int64)
    shifted = c[:, 1:] + _COORD_OFFSET
    return (
        (c[:, 0] << (3 * _COORD_BITS))
        | (shifted[:, 0] << (2 * _COORD_BITS))
        | (shifted[:, 1] << _COORD_BITS)
        | shifted[:, 2]
    )


def unpack_keys(keys: torch.Tensor) -> torch.Tensor:
    """Inverse of `pack_keys`: int64 keys -> [N, 4] (batch, x, y, z)."""
    fields = [
        keys >> (3 * _COORD_BITS),
        ((keys >> (2 * _COORD_BITS)) & _COORD_MASK) - _COORD_OFFSET,
        ((keys >> _COORD_BITS) & _COORD_MASK) - _COORD_OFFSET,
        (keys & _COORD_MASK) - _COORD_OFFSET,
    ]
    return torch.stack(fields, dim=1)


def grid_pays(cells: int, rows: int) -> bool:
    """Whether a dense lookup grid of `cells` cells is worth building for `rows` coordinates."""
    return cells <= DENSE_GRID_MAX_CELLS and cells <= GRID_MAX_CELLS_PER_ROW * max(rows, 1)


def check_coordinate_range(coords: torch.Tensor) -> None:
    if coords.numel() == 0:
        return
    (b_low, *lows), (b_high, *highs) = _column_bounds(coords)
    largest = max(max(abs(v) for v in lows), max(abs(v) for v in highs))
    if largest >= COORD_LIMIT:
        raise ValueError(f"voxel coordinates must lie within +-{COORD_LIMIT}; got {largest}")
    if b_low < 0 or b_high >= MAX_BATCH:
        raise ValueError(f"batch indices must lie in [0, {MAX_BATCH})")


def _column_bounds(rows: torch.Tensor) -> list[list[int]]:
    """[per-column minima, per-column maxima] of a non-empty [N, C] tensor, in one device sync."""
    return torch.stack(torch.aminmax(rows, dim=0)).tolist()


def floor_div(values: torch.Tensor, divisor: int) -> torch.Tensor:
    """values // divisor, as an arithmetic shift for powers of two (every tensor stride in practice).

    Integer division has no vector instruction; a shift is ~20x faster and floors negatives the same way.
    """
    if divisor == 1:
        return values
    if divisor & (divisor - 1) == 0:
        return values >> (divisor.bit_length() - 1)
    return torch.div(values, divisor, rounding_mode="floor")


def kernel_offsets(kernel_size: int) -> torch.Tensor:
    """MinkowskiEngine hypercube offsets [K, 3], x varying fastest, then y, then z.

    Odd kernels are centred (-(k-1)/2 .. (k-1)/2); even kernels start at 0 (0 .. k-1).
    """
    start = -(kernel_size // 2) if kernel_size % 2 else 0
    axis = range(start, start + kernel_size)
    rows = [(dx, dy, dz) for dz, dy, dx in itertools.product(axis, axis, axis)]
    return torch.tensor(rows, dtype=torch.int64)


@dataclass(frozen=True, eq=False)
class Offsets:
    """Voxel offsets [K, 3] on the coordinates' device and their per-axis range as Python ints, so that
    a grid query checks its box without reading the offsets back (on CUDA a read-back waits for the GPU)."""

    values: torch.Tensor  # [K, 3] int64
    low: tuple[int, ...]
    high: tuple[int, ...]

    @classmethod
    def of(cls, offsets: Offsets | torch.Tensor) -> Offsets:
        """`offsets` as they are, or a tensor's offsets with their range read from it."""
        if isinstance(offsets, Offsets):
            return offsets
        if not len(offsets):
            return cls(offsets, (0, 0, 0), (0, 0, 0))
        low, high = _column_bounds(offsets)
        return cls(offsets, tuple(low), tuple(high))

    def __len__(self) -> int:
        return int(self.values.shape[0])


@functools.cache
def _kernel_offsets_on(kernel_size: int, stride: int, device: torch.device, first: int = 0) -> Offsets:
    """Offsets `first`.. of the kernel, times `stride`, on `device`: made once, because on CUDA each new
    one is a copy that waits for the GPU. Shared, so read only."""
    host = Offsets.of(kernel_offsets(kernel_size)[first:] * stride)
    return Offsets(host.values.to(device), host.low, host.high)


class CoordinateSet:
    """The coordinates of one tensor stride and a structure to find rows by coordinate.

    With a dense grid, cell (b, x, y, z) of the padded bounding box sits at linear index
    ((b * e0 + x) * e1 + y) * e2 + z: ascending linear index is lexicographic coordinate order.
    """

    def __init__(self, coords: torch.Tensor, stride: int, index_grid: bool = True):
        self.coords = coords  # [N, 4] int64, spatial values are multiples of `stride`
        self.stride = stride
        self._grid: torch.Tensor | None = None
        self._sorted: tuple[torch.Tensor, torch.Tensor] | None = None
        self._own_linear: torch.Tensor | None = None
        if len(coords):
            cells = floor_div(coords[:, 1:], stride)
            # one device sync for all bounds (a host-made tensor in the cat would be a second one on CUDA)
            values = torch.cat((*torch.aminmax(cells, dim=0), coords[:, 0].amax().unsqueeze(0))).tolist()
            self._low = [v - _GRID_PAD for v in values[:3]]
            self._extent = [hi + _GRID_PAD - lo + 1 for lo, hi in zip(self._low, values[3:6], strict=True)]
            self._batches = values[6] + 1
        else:
            self._low, self._extent, self._batches = [0, 0, 0], [1, 1, 1], 1
        if index_grid and grid_pays(self._cells(), len(coords)):
            grid = torch.full((self._cells(),), len(coords), dtype=torch.int64, device=coords.device)
            grid[self.linear()] = torch.arange(len(coords), device=coords.device)
            self._grid = grid

    @classmethod
    def first_occurrences(cls, coords: torch.Tensor) -> tuple[CoordinateSet, torch.Tensor] | None:
        """The stride-1 set of the distinct rows of `coords` and the row where each first appears.

        The distinct rows have the bounding box of all rows, so one grid finds the first
        occurrences (the smallest row index per cell) and then becomes the set's lookup grid.
        None when the box is too large for a grid (`quantize` then sorts keys instead).
        """
        raw = cls(coords, 1, index_grid=False)
        if not len(coords) or not grid_pays(raw._cells(), len(coords)):
            return None
        at = raw.linear()
        if _compiled(coords):
            grid, first = sparse_kernel.first_occurrences(at, raw._cells())
            kept_at = at.index_select(0, first)
        else:
            rows_in = torch.arange(len(coords), device=coords.device)
            grid = torch.full((raw._cells(),), len(coords), dtype=torch.int64, device=coords.device)
            grid.scatter_reduce_(0, at, rows_in, "amin")
            first = (grid.index_select(0, at) == rows_in).nonzero().squeeze(1)  # ascending: input order
            kept_at = at.index_select(0, first)
            grid.fill_(len(first))
            grid[kept_at] = torch.arange(len(first), device=coords.device)
        unique = cls._from_grid(coords.index_select(0, first), 1, raw._low, raw._extent, raw._batches, grid)
        unique._own_linear = kept_at
        return unique, first

    @classmethod
    def _from_grid(
        cls, coords: torch.Tensor, stride: int, low: list[int], extent: list[int], batches: int, grid: torch.Tensor
    ) -> CoordinateSet:
        self = cls.__new__(cls)
        self.coords, self.stride = coords, stride
        self._low, self._extent, self._batches = low, extent, batches
        self._grid, self._sorted, self._own_linear = grid, None, None
        return self

    def __len__(self) -> int:
        return int(self.coords.shape[0])

    @property
    def batch_bound(self) -> int:
        """One more than the largest batch index (1 when empty), known without reading the rows back."""
        return self._batches

    def _cells(self) -> int:
        return self._batches * self._extent[0] * self._extent[1] * self._extent[2]

    def _linear(self, coords: torch.Tensor) -> torch.Tensor:
        """Grid index of each of `coords`' rows: ((b * e0 + x) * e1 + y) * e2 + z, less the box's
        corner, as three multiply-adds with the extents as scalars. On CUDA each operation is one
        kernel launch, and a tensor of extents would be a copy to the device, which waits for it."""
        e0, e1, e2 = self._extent
        x0, y0, z0 = self._low
        x, y, z = floor_div(coords[:, 1:], self.stride).unbind(1)
        at = torch.add(x, coords[:, 0], alpha=e0)
        at = torch.add(y, at, alpha=e1)
        return torch.add(z, at, alpha=e2).sub_((x0 * e1 + y0) * e2 + z0)

    def linear(self) -> torch.Tensor:
        """Grid index of every row (cached)."""
        if self._own_linear is None:
            self._own_linear = self._linear(self.coords)
        return self._own_linear

    def lookup(self, base: CoordinateSet, offsets: Offsets | torch.Tensor, offset_major: bool = True) -> torch.Tensor:
        """rows[k, i] = row of coordinate base.coords[i] + (0, offsets[k]), or len(self) if absent.

        base: a set at this stride or a multiple of it; offsets: [K, 3] voxel offsets,
        multiples of this set's stride. Offset-major [K, M] keeps each offset's rows together
        (for pair lists); offset_major=False gives [M, K], each output's neighbours together
        (for a dense gather). len(self) is the index of a padding row after the last row.
        """
        offsets = Offsets.of(offsets)
        shape = (len(offsets), len(base)) if offset_major else (len(base), len(offsets))
        if len(self) == 0 or len(base) == 0:
            return torch.full(shape, len(self), dtype=torch.int64, device=base.coords.device)
        query = self.grid_query(base, offsets)
        if query is not None:
            grid, at, delta = query
            cells = delta.unsqueeze(1) + at.unsqueeze(0) if offset_major else at.unsqueeze(1) + delta.unsqueeze(0)
            return grid.index_select(0, cells.reshape(-1)).reshape(shape)
        rows = self._search(base, offsets.values)
        return rows if offset_major else rows.t().contiguous()

    def grid_query(
        self, base: CoordinateSet, offsets: Offsets
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """(grid, at, delta): row of base.coords[i] + offsets[j] = grid[at[i] + delta[j]] (len(self)
        where absent); None where this set has no grid or the queries could leave it."""
        if self._grid is None or not self._fits(base, offsets):
            return None
        _, e1, e2 = self._extent
        step = offsets.values // self.stride
        delta = (step[:, 0] * e1 + step[:, 1]) * e2 + step[:, 2]
        return self._grid, base.linear() if base is self else self._linear(base.coords), delta

    def _fits(self, base: CoordinateSet, offsets: Offsets) -> bool:
        # The base set's padded box, in this set's cells, bounds every query without a pass over the rows.
        ratio = base.stride // self.stride
        for axis in range(3):
            low = (base._low[axis] + _GRID_PAD) * ratio + offsets.low[axis] // self.stride
            high = (base._low[axis] + base._extent[axis] - 1 - _GRID_PAD) * ratio + offsets.high[axis] // self.stride
            if low < self._low[axis] or high >= self._low[axis] + self._extent[axis]:
                return False
        return True

    def coarsened(self, out_stride: int) -> tuple[CoordinateSet, torch.Tensor] | None:
        """The set of floor(c / out_stride) * out_stride in lexicographic order, and each row's row in it.

        Marks the coarse cells in a grid instead of sorting keys; None without a grid.
        """
        ratio = out_stride // self.stride
        if self._grid is None or not len(self) or out_stride % self.stride:
            return None
        low = [(lo + _GRID_PAD) // ratio - _GRID_PAD for lo in self._low]
        high = [(lo + e - 1 - _GRID_PAD) // ratio + _GRID_PAD for lo, e in zip(self._low, self._extent, strict=True)]
        extent = [hi - lo + 1 for lo, hi in zip(low, high, strict=True)]
        device = self.coords.device
        coarse = CoordinateSet._from_grid(self.coords[:0], out_stride, low, extent, self._batches, self._grid[:0])
        at = coarse._linear(self.coords)
        if _compiled(self.coords):
            grid, cells = sparse_kernel.coarse_cells(at, coarse._cells())
        else:
            occupied = torch.zeros(coarse._cells(), dtype=torch.bool, device=device)
            occupied[at] = True
            cells = occupied.nonzero().squeeze(1)  # ascending linear index = lexicographic order
            grid = torch.full((coarse._cells(),), len(cells), dtype=torch.int64, device=device)
            grid[cells] = torch.arange(len(cells), device=device)
        e0, e1, e2 = extent
        z, rest = cells % e2, cells // e2
        y, rest = rest % e1, rest // e1
        x, b = rest % e0, rest // e0
        spatial = torch.stack((x + low[0], y + low[1], z + low[2]), dim=1) * out_stride
        coords = torch.cat((b.unsqueeze(1), spatial), dim=1)
        return CoordinateSet._from_grid(coords, out_stride, low, extent, self._batches, grid), grid[at]

    def _search(self, base: CoordinateSet, offsets: torch.Tensor) -> torch.Tensor:
        keys, rows = self._sorted_keys()
        delta = (offsets[:, 0] << (2 * _COORD_BITS)) + (offsets[:, 1] << _COORD_BITS) + offsets[:, 2]
        # Binary search over ascending needles reads the keys in order (1.3 M queries into 47 k keys:
        # 28 ms against 130 ms in the base's own row order, a scratch measurement on the EPYC), so
        # search in key order and put the answers back afterwards.
        base_keys, base_rows = base._sorted_keys()
        query = (delta.unsqueeze(1) + base_keys.unsqueeze(0)).reshape(-1)
        if query.device.type == "cpu":
            # numpy's binary search is faster than torch's for int64 on CPU.
            pos = torch.from_numpy(np.searchsorted(keys.numpy(), query.numpy()))
        else:
            pos = torch.searchsorted(keys, query)
        pos = pos.clamp_(max=len(keys) - 1)
        found = torch.where(keys[pos] == query, rows[pos], torch.full_like(pos, len(keys)))
        out = torch.empty_like(found).reshape(len(offsets), len(base))
        out[:, base_rows] = found.reshape(len(offsets), len(base))
        return out

    def _sorted_keys(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The packed keys in ascending order and the row of each (cached)."""
        if self._sorted is None:
            self._sorted = torch.sort(pack_keys(self.coords))
        return self._sorted


class CoordinateManager:
    """Caches the coordinate set of each tensor stride and the kernel maps between them."""

    def __init__(self, coords: torch.Tensor, base: CoordinateSet | None = None) -> None:
        """coords: distinct [N, 4] rows; base: their stride-1 set when already built."""
        coords = coords.to(torch.int64)
        check_coordinate_range(coords)
        self._sets: dict[int, CoordinateSet] = {1: base if base is not None else CoordinateSet(coords, 1)}
        self._inverse: dict[tuple[int, int], torch.Tensor] = {}
        self._maps: dict[tuple[int, int, int], KernelMap] = {}
        self._tables: dict[tuple[int, int, int], NeighbourTable] = {}

    def coordinates(self, stride: int) -> CoordinateSet:
        return self._sets[stride]

    def strided(self, in_stride: int, out_stride: int) -> tuple[CoordinateSet, torch.Tensor]:
        """The set at `out_stride` and, for every input row, the output row it falls in.

        Output coordinates are floor(c / out_stride) * out_stride in input-voxel units, the
        set MinkowskiEngine produces. Rows come in lexicographic order (ME uses hash order;
        any fixed order gives the same convolution), which keeps each sample's rows together.
        """
        if (in_stride, out_stride) not in self._inverse:
            source = self._sets[in_stride]
            coarse = source.coarsened(out_stride)
            if coarse is None:
                coords = source.coords.clone()
                coords[:, 1:] = floor_div(coords[:, 1:], out_stride) * out_stride
                unique_keys, inverse = torch.unique(pack_keys(coords), sorted=True, return_inverse=True)
                coarse = (CoordinateSet(unpack_keys(unique_keys), out_stride), inverse)
            self._sets.setdefault(out_stride, coarse[0])
            self._inverse[(in_stride, out_stride)] = coarse[1]
        return self._sets[out_stride], self._inverse[(in_stride, out_stride)]

    def kernel_map(self, in_stride: int, out_stride: int, kernel_size: int) -> KernelMap:
        """Pair lists: output u reads input u + offset_k * in_stride (a cross-correlation, as in ME).

        Built once per (strides, kernel size) and cached. A 1x1 strided map is the centre block
        of the 3x3x3 map between the same strides when that one exists (a ResNet block builds
        its 3x3x3 map first); a stride-1 map of an odd kernel looks up only half its offsets.
        """
        cache_key = (in_stride, out_stride, kernel_size)
        if cache_key not in self._maps:
            self._maps[cache_key] = self._build_map(in_stride, out_stride, kernel_size)
        return self._maps[cache_key]

    def neighbour_table(self, in_stride: int, out_stride: int, kernel_size: int) -> NeighbourTable:
        """The same map as one [N_out, K] table of input rows, for a dense gather (cached)."""
        cache_key = (in_stride, out_stride, kernel_size)
        if cache_key not in self._tables:
            source, target = self._source_target(in_stride, out_stride)
            offsets = _kernel_offsets_on(kernel_size, in_stride, source.coords.device)
            query = _compiled_query(source, target, offsets)
            rows = (
                source.lookup(target, offsets, offset_major=False)
                if query is None
                else sparse_kernel.grid_table(*query)
            )
            self._tables[cache_key] = table_from_rows(rows, len(source))
        return self._tables[cache_key]

    def _source_target(self, in_stride: int, out_stride: int) -> tuple[CoordinateSet, CoordinateSet]:
        source = self._sets[in_stride]
        return source, source if out_stride == in_stride else self.strided(in_stride, out_stride)[0]

    def _build_map(self, in_stride: int, out_stride: int, kernel_size: int) -> KernelMap:
        source, target = self._source_target(in_stride, out_stride)
        volume = kernel_size**3
        wider = self._maps.get((in_stride, out_stride, 3))
        if kernel_size == 1 and wider is not None:
            return wider.restricted_to(wider.kernel_volume // 2, volume)
        device = source.coords.device
        if target is source and kernel_size % 2 and len(source):
            upper = list(range(volume // 2 + 1, volume))
            upper_offsets = _kernel_offsets_on(kernel_size, in_stride, device, volume // 2 + 1)
            query = _compiled_query(source, source, upper_offsets) if upper else None
            if query is not None:
                in_rows, out_rows, upper_counts = sparse_kernel.symmetric_pairs(*query)
                return symmetric_map(in_rows, out_rows, upper, upper_counts, len(source), volume)
            return symmetric_pairs(source.lookup(source, upper_offsets), upper, len(source), volume)
        offsets = _kernel_offsets_on(kernel_size, in_stride, device)
        query = _compiled_query(source, target, offsets)
        if query is not None:
            in_rows, out_rows, counts = sparse_kernel.grid_pairs(*query, len(source))
            return map_from_blocks(in_rows, out_rows, range(volume), counts, len(source), len(target), volume)
        return pairs_from_rows(source.lookup(target, offsets), list(range(volume)), len(source), volume)


def _compiled(coords: torch.Tensor) -> bool:
    """Whether the compiled kernels build this set's structures: CPU, and built."""
    return coords.device.type == "cpu" and sparse_kernel.available()


def _compiled_query(
    source: CoordinateSet, target: CoordinateSet, offsets: Offsets
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
    """The grid query the compiled kernel maps answer (CPU, built, both sets non-empty), else None."""
    if not len(source) or not len(target) or not _compiled(source.coords):
        return None
    return source.grid_query(target, offsets)
