"""Coordinate sets and neighbour maps for sparse convolution, in plain torch.

Coordinates are int64 rows (batch, x, y, z) in input-voxel units, as in MinkowskiEngine.
A `CoordinateManager` is shared by every tensor of one forward pass and caches the
coordinate set of each tensor stride and every neighbour map built between them.

Finding neighbours is the expensive part of a sparse convolution. Each coordinate set
keeps a dense lookup grid over its (padded) bounding box when that grid is small, which
turns a neighbour query into one array read; a tabletop cloud at 5 mm needs well under
a million cells. Larger sets fall back to sorted keys and binary search.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import torch

_COORD_BITS = 18
_COORD_OFFSET = 1 << (_COORD_BITS - 1)
_COORD_MASK = (1 << _COORD_BITS) - 1
COORD_LIMIT = 1 << 16  # |x|, |y|, |z| in voxels; leaves room in each key field for offsets
MAX_BATCH = 1 << (63 - 3 * _COORD_BITS)
DENSE_GRID_MAX_CELLS = 1 << 24  # 64 MiB of int32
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


def check_coordinate_range(coords: torch.Tensor) -> None:
    if coords.numel() == 0:
        return
    largest = int(coords[:, 1:].abs().max())
    if largest >= COORD_LIMIT:
        raise ValueError(f"voxel coordinates must lie within +-{COORD_LIMIT}; got {largest}")
    if int(coords[:, 0].min()) < 0 or int(coords[:, 0].max()) >= MAX_BATCH:
        raise ValueError(f"batch indices must lie in [0, {MAX_BATCH})")


def kernel_offsets(kernel_size: int) -> torch.Tensor:
    """MinkowskiEngine hypercube offsets [K, 3], x varying fastest, then y, then z.

    Odd kernels are centred (-(k-1)/2 .. (k-1)/2); even kernels start at 0 (0 .. k-1).
    """
    start = -(kernel_size // 2) if kernel_size % 2 else 0
    axis = range(start, start + kernel_size)
    rows = [(dx, dy, dz) for dz, dy, dx in itertools.product(axis, axis, axis)]
    return torch.tensor(rows, dtype=torch.int64)


class CoordinateSet:
    """The coordinates of one tensor stride and a structure to find rows by coordinate."""

    def __init__(self, coords: torch.Tensor, stride: int):
        self.coords = coords  # [N, 4] int64, spatial values are multiples of `stride`
        self.stride = stride
        cells = coords[:, 1:] // stride
        self._low = cells.min(0).values - _GRID_PAD if len(coords) else torch.zeros(3, dtype=torch.int64)
        high = cells.max(0).values + _GRID_PAD if len(coords) else torch.zeros(3, dtype=torch.int64)
        self._extent = high - self._low + 1
        num_batches = int(coords[:, 0].max()) + 1 if len(coords) else 1
        self._grid: torch.Tensor | None = None
        self._sorted: tuple[torch.Tensor, torch.Tensor] | None = None
        if num_batches * int(self._extent.prod()) <= DENSE_GRID_MAX_CELLS:
            grid = torch.full((num_batches * int(self._extent.prod()),), -1, dtype=torch.int64, device=coords.device)
            grid[self._linear(coords)] = torch.arange(len(coords), device=coords.device)
            self._grid = grid
        else:
            keys, rows = torch.sort(pack_keys(coords))
            self._sorted = (keys, rows)

    def __len__(self) -> int:
        return int(self.coords.shape[0])

    def _linear(self, coords: torch.Tensor) -> torch.Tensor:
        rel = coords[:, 1:] // self.stride - self._low
        e0, e1, e2 = (int(v) for v in self._extent)
        return ((coords[:, 0] * e0 + rel[:, 0]) * e1 + rel[:, 1]) * e2 + rel[:, 2]

    def lookup(self, base: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """rows[i, k] = row of coordinate base[i] + (0, offsets[k]), or -1 if absent.

        base: [M, 4] coordinates, spatially multiples of this set's stride;
        offsets: [K, 3] voxel offsets, multiples of this set's stride.
        """
        if len(self) == 0 or len(base) == 0:
            return torch.full((len(base), len(offsets)), -1, dtype=torch.int64, device=base.device)
        if self._grid is not None and self._fits(base, offsets):
            e1, e2 = int(self._extent[1]), int(self._extent[2])
            step = offsets // self.stride
            delta = (step[:, 0] * e1 + step[:, 1]) * e2 + step[:, 2]
            return self._grid[self._linear(base).unsqueeze(1) + delta.unsqueeze(0)]
        return self._search(base, offsets)

    def _fits(self, base: torch.Tensor, offsets: torch.Tensor) -> bool:
        cells = base[:, 1:] // self.stride
        step = offsets // self.stride
        low = cells.min(0).values + step.min(0).values
        high = cells.max(0).values + step.max(0).values
        return bool((low >= self._low).all() and (high < self._low + self._extent).all())

    def _search(self, base: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        if self._sorted is None:
            self._sorted = torch.sort(pack_keys(self.coords))
        keys, rows = self._sorted
        delta = (offsets[:, 0] << (2 * _COORD_BITS)) + (offsets[:, 1] << _COORD_BITS) + offsets[:, 2]
        query = (pack_keys(base).unsqueeze(1) + delta.unsqueeze(0)).reshape(-1)
        if query.device.type == "cpu":
            # numpy's binary search is about 3x faster than torch's for int64 on CPU.
            pos = torch.from_numpy(np.searchsorted(keys.numpy(), query.numpy()))
        else:
            pos = torch.searchsorted(keys, query)
        pos = pos.clamp_(max=len(keys) - 1)
        found = torch.where(keys[pos] == query, rows[pos], torch.full_like(pos, -1))
        return found.reshape(len(base), len(offsets))


@dataclass(frozen=True)
class KernelMap:
    """neighbours[u, j] = input row at output u + offset_{offsets[j]} * in_stride, or `num_in`.

    Only kernel offsets that connect at least one pair are kept (`offsets` lists their
    kernel indices): at coarse strides most offsets connect nothing, and skipping them
    skips their share of the matrix multiply. `num_in` doubles as the index of an
    all-zero padding row, so a convolution is one gather and one matrix multiply.
    """

    neighbours: torch.Tensor  # [N_out, K_active] int64
    offsets: torch.Tensor  # [K_active] int64 kernel indices
    num_in: int
    kernel_volume: int

    @property
    def num_out(self) -> int:
        return int(self.neighbours.shape[0])


class CoordinateManager:
    """Caches the coordinate set of each tensor stride and the kernel maps between them."""

    def __init__(self, coords: torch.Tensor) -> None:
        coords = coords.to(torch.int64)
        check_coordinate_range(coords)
        self._sets: dict[int, CoordinateSet] = {1: CoordinateSet(coords, 1)}
        self._inverse: dict[tuple[int, int], torch.Tensor] = {}
        self._maps: dict[tuple[int, int, int], KernelMap] = {}

    def coordinates(self, stride: int) -> CoordinateSet:
        return self._sets[stride]

    def strided(self, in_stride: int, out_stride: int) -> tuple[CoordinateSet, torch.Tensor]:
        """The set at `out_stride` and, for every input row, the output row it falls in.

        Output coordinates are floor(c / out_stride) * out_stride in input-voxel units, the
        set MinkowskiEngine produces. Rows come in lexicographic order (ME uses hash order;
        any fixed order gives the same convolution), which keeps each sample's rows together.
        """
        if (in_stride, out_stride) not in self._inverse:
            coords = self._sets[in_stride].coords.clone()
            coords[:, 1:] = torch.div(coords[:, 1:], out_stride, rounding_mode="floor") * out_stride
            unique_keys, inverse = torch.unique(pack_keys(coords), sorted=True, return_inverse=True)
            if out_stride not in self._sets:
                self._sets[out_stride] = CoordinateSet(unpack_keys(unique_keys), out_stride)
            self._inverse[(in_stride, out_stride)] = inverse
        return self._sets[out_stride], self._inverse[(in_stride, out_stride)]

    def kernel_map(self, in_stride: int, out_stride: int, kernel_size: int) -> KernelMap:
        """Output u reads input u + offset_k * in_stride (a cross-correlation, as in ME)."""
        cache_key = (in_stride, out_stride, kernel_size)
        if cache_key not in self._maps:
            source = self._sets[in_stride]
            target = source if out_stride == in_stride else self.strided(in_stride, out_stride)[0]
            offsets = kernel_offsets(kernel_size).to(source.coords.device) * in_stride
            rows = source.lookup(target.coords, offsets)
            active = (rows >= 0).any(0).nonzero().flatten()
            rows = rows[:, active]
            neighbours = torch.where(rows >= 0, rows, torch.full_like(rows, len(source)))
            self._maps[cache_key] = KernelMap(
                neighbours=neighbours, offsets=active, num_in=len(source), kernel_volume=len(offsets)
            )
        return self._maps[cache_key]
