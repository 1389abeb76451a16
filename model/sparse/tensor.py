"""The sparse tensor value passed between sparse layers."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .coords import CoordinateManager, CoordinateSet
from .quantize import quantize


def _check_shapes(coords: torch.Tensor, feats: torch.Tensor) -> None:
    if coords.ndim != 2 or coords.shape[1] != 4:
        raise ValueError(f"coords must be [N, 4] (batch, x, y, z), got {tuple(coords.shape)}")
    if feats.ndim != 2 or feats.shape[0] != coords.shape[0]:
        raise ValueError(f"feats must be [N, C] with N = {coords.shape[0]}, got {tuple(feats.shape)}")


@dataclass(frozen=True)
class SparseTensor:
    """Features on a sparse voxel set at one tensor stride (MinkowskiEngine's SparseTensor).

    `coords` rows are (batch, x, y, z) in input-voxel units, so at tensor stride s every
    spatial coordinate is a multiple of s. All tensors of one forward pass share `manager`.
    """

    feats: torch.Tensor
    stride: int
    manager: CoordinateManager

    @classmethod
    def from_unique(cls, coords: torch.Tensor, feats: torch.Tensor) -> SparseTensor:
        """Wrap unique coordinates [N, 4] (no duplicates) and their features [N, C]."""
        _check_shapes(coords, feats)
        return cls(feats=feats, stride=1, manager=CoordinateManager(coords))

    @classmethod
    def from_points(cls, coords: torch.Tensor, feats: torch.Tensor) -> SparseTensor:
        """Wrap coordinates that may repeat: each distinct coordinate keeps the features of the row
        where it first appears, in input order (`ME.SparseTensor`'s default on the CPU, see `quantize`)."""
        _check_shapes(coords, feats)
        coords = coords.to(torch.int64)
        found = CoordinateSet.first_occurrences(coords)  # the manager checks the coordinate range
        if found is None:
            rows = quantize(coords).unique_rows
            return cls.from_unique(coords[rows], feats[rows])
        unique, rows = found
        return cls(feats=feats.index_select(0, rows), stride=1, manager=CoordinateManager(unique.coords, unique))

    @property
    def coords(self) -> torch.Tensor:
        return self.manager.coordinates(self.stride).coords

    def with_feats(self, feats: torch.Tensor, stride: int | None = None) -> SparseTensor:
        return SparseTensor(feats=feats, stride=self.stride if stride is None else stride, manager=self.manager)
