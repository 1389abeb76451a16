"""Duplicate-coordinate handling with MinkowskiEngine's CPU semantics."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .coords import grid_pays, pack_keys


@dataclass(frozen=True)
class Quantization:
    """Distinct rows of a coordinate list, in order of first appearance.

    `unique_rows[j]` is the input row where distinct coordinate j first appears
    (strictly increasing); `inverse[i]` is the distinct index of input row i.
    """

    unique_rows: torch.Tensor
    inverse: torch.Tensor


def quantize(coords: torch.Tensor) -> Quantization:
    """Keep-first-occurrence deduplication of [N, 4] (batch, x, y, z) coordinates.

    This is what `ME.SparseTensor` (default RANDOM_SUBSAMPLE, which on CPU is not random)
    and `ME.utils.sparse_quantize(return_index=True)` do; which duplicate survives changes
    the features fed to the network, so the rule must be exact.
    """
    if len(coords) == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=coords.device)
        return Quantization(unique_rows=empty, inverse=empty)
    cells = _grid_cells(coords)
    if cells is not None:
        return _quantize_on_grid(*cells)
    keys = pack_keys(coords)
    sorted_keys, order = torch.sort(keys, stable=True)
    group_start = torch.ones_like(sorted_keys, dtype=torch.bool)
    group_start[1:] = sorted_keys[1:] != sorted_keys[:-1]
    first_in_group = order[group_start]  # stable sort: the earliest row of each key
    group_id = torch.cumsum(group_start, 0) - 1
    appearance_rank = torch.empty_like(first_in_group)
    appearance_rank[torch.argsort(first_in_group)] = torch.arange(len(first_in_group), device=keys.device)
    inverse = torch.empty_like(keys)
    inverse[order] = appearance_rank[group_id]
    return Quantization(unique_rows=torch.sort(first_in_group).values, inverse=inverse)


def _grid_cells(coords: torch.Tensor) -> tuple[torch.Tensor, int] | None:
    """Each row's index in a dense grid over the coordinates' bounding box, if that grid is small."""
    c = coords.to(torch.int64)
    low, high = c.min(0).values, c.max(0).values
    extent = (high - low + 1).tolist()
    cells = 1
    for e in extent:
        cells *= e
    if not grid_pays(cells, len(coords)):
        return None
    rel = c - low
    return ((rel[:, 0] * extent[1] + rel[:, 1]) * extent[2] + rel[:, 2]) * extent[3] + rel[:, 3], cells


def _quantize_on_grid(cell: torch.Tensor, cells: int) -> Quantization:
    """First occurrence per cell as the smallest row index that lands there (no sort)."""
    rows = torch.arange(len(cell), device=cell.device)
    first = torch.full((cells,), len(cell), dtype=torch.int64, device=cell.device)
    first.scatter_reduce_(0, cell, rows, "amin")
    first_of_row = first.index_select(0, cell)
    is_first = first_of_row == rows
    rank = torch.cumsum(is_first, 0) - 1
    return Quantization(unique_rows=is_first.nonzero().squeeze(1), inverse=rank.index_select(0, first_of_row))


def average_duplicates(feats: torch.Tensor, quantization: Quantization) -> torch.Tensor:
    """UNWEIGHTED_AVERAGE mode: each distinct coordinate gets the mean of its rows."""
    n = len(quantization.unique_rows)
    total = feats.new_zeros(n, feats.shape[1]).index_add_(0, quantization.inverse, feats)
    count = torch.bincount(quantization.inverse, minlength=n).to(feats.dtype)
    return total / count.unsqueeze(1)
