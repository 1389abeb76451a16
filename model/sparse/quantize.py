"""Duplicate-coordinate handling with MinkowskiEngine's CPU semantics."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .coords import pack_keys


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


def average_duplicates(feats: torch.Tensor, quantization: Quantization) -> torch.Tensor:
    """UNWEIGHTED_AVERAGE mode: each distinct coordinate gets the mean of its rows."""
    n = len(quantization.unique_rows)
    total = feats.new_zeros(n, feats.shape[1]).index_add_(0, quantization.inverse, feats)
    count = torch.bincount(quantization.inverse, minlength=n).to(feats.dtype)
    return total / count.unsqueeze(1)
