"""An export-only rewrite of the DDIM sampler that does the same arithmetic with less work.

Each residual block's FiLM conditioning is Linear(Mish(cat(step_embedding(t), readout))).
Mish is elementwise and the Linear splits over the concatenation, so

    film_j(t, r) = W_j[:, :E] @ mish(step_embedding(t)) + b_j   +   W_j[:, E:] @ mish(r)

The first term depends only on the (fixed) timestep: it is computed once at export and
stored as a table. The second is computed once per request for all blocks, instead of once
per block and step. That removes the step-embedding MLP and every conditioning matmul (a
quarter of the U-Net's weights) from the 20-step loop. Only the summation order changes, so
results agree with the eager model to float32 rounding; the export's parity check enforces it.

Mish itself is evaluated as x * n / (n + 2), n = e^x (e^x + 2), which equals x * tanh(softplus(x))
and maps onto ONNX Runtime's vectorised Exp instead of its slower Softplus.
"""

from __future__ import annotations

import torch
from torch import nn

from ..model.ddim import DDIMSchedule
from ..model.unet import ConditionalResidualBlock1D, ConditionalUnet1D, Conv1dBlock


def fast_mish(x: torch.Tensor) -> torch.Tensor:
    # Above 20, tanh(softplus(x)) is 1 in float32; clamping keeps exp from overflowing.
    e = torch.exp(torch.clamp(x, max=20.0))
    n = e * (e + 2)
    return torch.where(x > 20.0, x, x * n / (n + 2))


def _conv_block(block: Conv1dBlock, x: torch.Tensor) -> torch.Tensor:
    conv, norm, _ = block.block
    return fast_mish(norm(conv(x)))


def _residual(block: ConditionalResidualBlock1D, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
    out = _conv_block(block.blocks[0], x)
    film = film.reshape(film.shape[0], 2, block.out_channels, 1)
    out = _conv_block(block.blocks[1], film[:, 0] * out + film[:, 1])
    return out + block.residual_conv(x)


def _blocks_in_order(unet: ConditionalUnet1D) -> list[ConditionalResidualBlock1D]:
    """Residual blocks in the order the forward pass visits them."""
    blocks = []
    for resnet, resnet2, _ in unet.down_modules:
        blocks += [resnet, resnet2]
    blocks += list(unet.mid_modules)
    for resnet, resnet2, _ in unet.up_modules:
        blocks += [resnet, resnet2]
    return blocks


class FusedSampler(nn.Module):
    """(readout [B, C], noise [B, T, A]) -> normalised actions; same result as DDIMSampler."""

    def __init__(self, unet: ConditionalUnet1D, schedule: DDIMSchedule):
        super().__init__()
        self.unet = unet
        self.schedule = schedule
        self.blocks = _blocks_in_order(unet)
        step_dim = unet.diffusion_step_encoder[1].in_features
        with torch.no_grad():
            timesteps = torch.tensor(schedule.timesteps, dtype=torch.int64)
            step_features = nn.functional.mish(unet.diffusion_step_encoder(timesteps))  # [S, E]
            weights = [b.cond_encoder[1].weight for b in self.blocks]
            biases = [b.cond_encoder[1].bias for b in self.blocks]
            # [S, sum(2 * out)]: the timestep's part of every block's FiLM, bias included
            step_table = torch.cat(
                [step_features @ w[:, :step_dim].T + bias for w, bias in zip(weights, biases, strict=True)], 1
            )
            readout_weight = torch.cat([w[:, step_dim:] for w in weights], 0)  # [sum(2 * out), C]
        self.register_buffer("step_table", step_table)
        self.register_buffer("readout_weight", readout_weight)
        self.splits = [w.shape[0] for w in weights]

    def forward(self, readout: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        request_film = fast_mish(readout) @ self.readout_weight.T  # [B, sum(2 * out)], once per request
        sample = noise
        for index in range(len(self.schedule)):
            films = torch.split(request_film + self.step_table[index], self.splits, dim=1)
            eps = self._unet(sample, films)
            sample = self.schedule.step(index, sample, eps)
        return sample

    def _unet(self, sample: torch.Tensor, films: tuple[torch.Tensor, ...]) -> torch.Tensor:
        unet, film = self.unet, iter(films)
        x = sample.transpose(1, 2)
        skips = []
        for resnet, resnet2, downsample in unet.down_modules:
            x = _residual(resnet2, _residual(resnet, x, next(film)), next(film))
            skips.append(x)
            x = downsample(x)
        for mid in unet.mid_modules:
            x = _residual(mid, x, next(film))
        for resnet, resnet2, upsample in unet.up_modules:
            x = torch.cat((x, skips.pop()), dim=1)
            x = upsample(_residual(resnet2, _residual(resnet, x, next(film)), next(film)))
        head, last = unet.final_conv
        return last(_conv_block(head, x)).transpose(1, 2)
