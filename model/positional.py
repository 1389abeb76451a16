"""RISE's sparse sinusoidal positional encoding (official `SparsePositionalEncoding`)."""

from __future__ import annotations

import torch
from torch import nn


def _axis_table(channels: int, max_pos: int, temperature: float) -> torch.Tensor:
    """[max_pos, channels]: sin/cos of p / T^(2*floor(j/2)/channels), interleaved per frequency."""
    positions = torch.arange(max_pos, dtype=torch.float32)
    dim_t = torch.arange(channels, dtype=torch.float32)
    dim_t = temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / channels)
    angles = positions[:, None] / dim_t
    return torch.stack((angles[:, 0::2].sin(), angles[:, 1::2].cos()), dim=2).flatten(1)


class SparsePositionalEncoding(nn.Module):
    """Per-axis lookup tables indexed by integer voxel coordinate + max_pos // 2.

    Channels split floor(C/3) / floor(C/3) / rest over x / y / z. The tables are buffers
    that are not saved (the official tables are plain attributes, absent from checkpoints).
    """

    def __init__(self, num_pos_feats: int = 512, temperature: float = 10000.0, max_pos: int = 800):
        super().__init__()
        self.max_pos = max_pos
        self.origin_pos = max_pos // 2
        x_dim = num_pos_feats // 3
        z_dim = num_pos_feats - 2 * x_dim
        self.register_buffer("table_x", _axis_table(x_dim, max_pos, temperature), persistent=False)
        self.register_buffer("table_y", _axis_table(x_dim, max_pos, temperature), persistent=False)
        self.register_buffer("table_z", _axis_table(z_dim, max_pos, temperature), persistent=False)

    def forward(self, coords: torch.Tensor) -> torch.Tensor:
        """coords [N, 3] integer (x, y, z) in input-voxel units -> [N, num_pos_feats]."""
        index = (coords.to(torch.int64) + self.origin_pos).clamp(0, self.max_pos - 1)
        return torch.cat((self.table_x[index[:, 0]], self.table_y[index[:, 1]], self.table_z[index[:, 2]]), dim=1)
