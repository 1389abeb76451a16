"""The exportable pieces of RISE traced from torch: small nn.Modules with plain tensor inputs and outputs.

The shipped graphs are written directly (`transformer_graph`, `sampler_graph`); these are
traced for the U-Net step design, for transformers the writer does not cover (more than one
decoder layer), and for comparison (`SamplerGraph`: the model's own sampler as traced).
"""

from __future__ import annotations

import torch
from torch import nn

from ..model.diffusion import DDIMSampler, FilmTableSampler
from ..model.policy import RISE


class TransformerGraph(nn.Module):
    """(tokens [B, N, C], pos [B, N, C], padding_mask [B, N] bool) -> readout [B, C]."""

    def __init__(self, policy: RISE):
        super().__init__()
        self.transformer = policy.transformer
        self.register_buffer("query", policy.readout_embed.weight.detach().clone())

    def forward(self, tokens: torch.Tensor, pos: torch.Tensor, padding_mask: torch.Tensor) -> torch.Tensor:
        return self.transformer(tokens, pos, padding_mask, self.query)


class UnetStepGraph(nn.Module):
    """(sample [B, T, A], timestep [1] int64, readout [B, C]) -> predicted noise [B, T, A]."""

    def __init__(self, policy: RISE):
        super().__init__()
        self.unet = policy.action_decoder.model

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, readout: torch.Tensor) -> torch.Tensor:
        return self.unet(sample, timestep, readout)


class SamplerGraph(nn.Module):
    """(readout [B, C], noise [B, T, A]) -> normalised actions [B, T, A]: the model's sampler as traced.

    film_table: each block's FiLM from a table made here and one product per request
    (`FilmTableSampler`, what the PyTorch pipeline runs) instead of recomputed in every step.
    """

    def __init__(self, policy: RISE, film_table: bool = False):
        super().__init__()
        decoder = policy.action_decoder
        sampler = FilmTableSampler if film_table else DDIMSampler
        self.sampler = sampler(decoder.model, decoder.schedule)

    def forward(self, readout: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        return self.sampler(readout, noise)
