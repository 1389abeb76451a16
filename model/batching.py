"""Collate per-frame clouds into one sparse tensor (ME.utils.sparse_collate + ME.SparseTensor)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from .preprocess import Cloud
from .sparse import SparseTensor


def collate(clouds: Sequence[Cloud], device: torch.device | str = "cpu") -> SparseTensor:
    """Prepend the batch index, then keep the first occurrence of every duplicate voxel.

    Survivors stay in input row order, which is what MinkowskiEngine's default
    RANDOM_SUBSAMPLE does on the CPU; which duplicate survives changes the actions.
    """
    if not clouds:
        raise ValueError("cannot collate an empty batch")
    batch = np.concatenate([np.full(len(c), i, dtype=np.int64) for i, c in enumerate(clouds)])
    coords = np.concatenate([batch[:, None], np.concatenate([c.coords for c in clouds]).astype(np.int64)], axis=1)
    feats = np.concatenate([c.feats for c in clouds])
    # Duplicate removal runs where the network runs (plain torch on either device).
    return SparseTensor.from_points(torch.from_numpy(coords).to(device), torch.from_numpy(feats).to(device))
