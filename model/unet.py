"""Diffusion Policy's conditional 1-D U-Net (byte-identical in the official RISE code).

Module names follow `conditional_unet1d.py` / `conv1d_components.py` so state_dict keys
match: `down_modules.0.0.blocks.0.block.0.weight`, `cond_encoder.1.weight`, ...
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn


class SinusoidalPosEmb(nn.Module):
    """[sin(t * f_i) | cos(t * f_i)], f_i = exp(-i * ln(10000) / (half - 1)): sin first, not interleaved."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        half_dim = self.dim // 2
        scale = math.log(10000) / (half_dim - 1)
        freqs = torch.exp(torch.arange(half_dim, device=x.device) * -scale)
        angles = x[:, None] * freqs[None, :]
        return torch.cat((angles.sin(), angles.cos()), dim=-1)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int = 8):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_channels),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class Downsample1d(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.conv = nn.Conv1d(dim, dim, 3, 2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class Upsample1d(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.conv = nn.ConvTranspose1d(dim, dim, 4, 2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two Conv1dBlocks with FiLM (scale * h + bias, no +1) from the conditioning vector."""

    def __init__(self, in_channels: int, out_channels: int, cond_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.out_channels = out_channels
        self.blocks = nn.ModuleList(
            [
                Conv1dBlock(in_channels, out_channels, kernel_size, n_groups=n_groups),
                Conv1dBlock(out_channels, out_channels, kernel_size, n_groups=n_groups),
            ]
        )
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, out_channels * 2))
        self.residual_conv: nn.Module = (
            nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()
        )

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.modulated(x, self.film(cond))

    def film(self, cond: torch.Tensor) -> torch.Tensor:
        """[B, 2 * C]: the scale, then the shift, that `cond` gives this block."""
        return self.cond_encoder(cond)

    def modulated(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        out = self.blocks[0](x)
        film = film.reshape(film.shape[0], 2, self.out_channels, 1)
        out = film[:, 0] * out + film[:, 1]
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


class ConditionalUnet1D(nn.Module):
    """eps = unet(sample [B, T, A], timestep [B], global_cond [B, G]) -> [B, T, A]."""

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        diffusion_step_embed_dim: int = 256,
        down_dims: tuple[int, ...] = (256, 512),
        kernel_size: int = 5,
        n_groups: int = 8,
    ):
        super().__init__()
        all_dims = [input_dim, *down_dims]
        in_out = list(itertools.pairwise(all_dims))
        cond_dim = diffusion_step_embed_dim + global_cond_dim
        dsed = diffusion_step_embed_dim

        def block(i: int, o: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(i, o, cond_dim, kernel_size, n_groups)

        # Registration order matches the official module (it fixes state_dict() order).
        mid = all_dims[-1]
        self.mid_modules = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, dsed * 4), nn.Mish(), nn.Linear(dsed * 4, dsed)
        )
        self.up_modules = nn.ModuleList()
        for ind, (dim_in, dim_out) in enumerate(reversed(in_out[1:])):
            is_last = ind >= len(in_out) - 1
            self.up_modules.append(
                nn.ModuleList(
                    [
                        block(dim_out * 2, dim_in),
                        block(dim_in, dim_in),
                        Upsample1d(dim_in) if not is_last else nn.Identity(),
                    ]
                )
            )
        self.down_modules = nn.ModuleList()
        for ind, (dim_in, dim_out) in enumerate(in_out):
            is_last = ind >= len(in_out) - 1
            self.down_modules.append(
                nn.ModuleList(
                    [
                        block(dim_in, dim_out),
                        block(dim_out, dim_out),
                        Downsample1d(dim_out) if not is_last else nn.Identity(),
                    ]
                )
            )
        start = down_dims[0]
        self.final_conv = nn.Sequential(
            Conv1dBlock(start, start, kernel_size, n_groups=n_groups), nn.Conv1d(start, input_dim, 1)
        )

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        cond = torch.cat((self.diffusion_step_encoder(timestep.expand(sample.shape[0])), global_cond), dim=-1)
        return self.predict(sample, [block.film(cond) for block in residual_blocks(self)])

    def predict(self, sample: torch.Tensor, films: Sequence[torch.Tensor]) -> torch.Tensor:
        """eps [B, T, A] from each residual block's FiLM [B, 2 * C], in `residual_blocks` order."""
        film = iter(films)
        x = sample.transpose(1, 2)
        skips = []
        for resnet, resnet2, downsample in self.down_modules:
            x = resnet2.modulated(resnet.modulated(x, next(film)), next(film))
            skips.append(x)
            x = downsample(x)
        for mid in self.mid_modules:
            x = mid.modulated(x, next(film))
        for resnet, resnet2, upsample in self.up_modules:
            x = torch.cat((x, skips.pop()), dim=1)
            x = upsample(resnet2.modulated(resnet.modulated(x, next(film)), next(film)))
        return self.final_conv(x).transpose(1, 2)


def residual_blocks(unet: ConditionalUnet1D) -> list[ConditionalResidualBlock1D]:
    """The residual blocks in the order the forward pass visits them."""
    blocks = []
    for resnet, resnet2, _ in unet.down_modules:
        blocks += [resnet, resnet2]
    blocks += list(unet.mid_modules)
    for resnet, resnet2, _ in unet.up_modules:
        blocks += [resnet, resnet2]
    return blocks


@dataclass(frozen=True)
class FilmSplit:
    """Every block's FiLM for a fixed list of timesteps, split into a table and one product.

    A block's FiLM is Linear(Mish(cat(step_embedding(t), readout))); Mish is elementwise and the
    Linear splits over the concatenation, so for the timesteps of a schedule it is
    `table[step] + Mish(readout) @ readout_weight`: the step MLP and the blocks' conditioning
    leave the sampler's loop (only rounding changes). Columns: the blocks in `residual_blocks`
    order, each its scale then its shift (`widths`: 2 * C per block).
    """

    table: torch.Tensor  # [S, F]
    readout_weight: torch.Tensor  # [G, F]
    widths: tuple[int, ...]


@torch.no_grad()
def film_split(unet: ConditionalUnet1D, timesteps: Sequence[int]) -> FilmSplit:
    linears = [block.cond_encoder[1] for block in residual_blocks(unet)]
    step_dim = unet.diffusion_step_encoder[1].in_features
    steps = torch.tensor(list(timesteps), dtype=torch.int64, device=linears[0].weight.device)
    step_features = nn.functional.mish(unet.diffusion_step_encoder(steps))  # [S, E]
    table = torch.cat([step_features @ lin.weight[:, :step_dim].T + lin.bias for lin in linears], 1)
    readout_weight = torch.cat([lin.weight[:, step_dim:] for lin in linears], 0).T
    return FilmSplit(table, readout_weight.contiguous(), tuple(lin.out_features for lin in linears))
