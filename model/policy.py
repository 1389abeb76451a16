"""The RISE policy: sparse encoder -> transformer readout -> diffusion action head."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from .config import RiseConfig
from .diffusion import DiffusionUNetPolicy
from .encoder import EmptyCloudError, Sparse3DEncoder, Tokens, require_tokens
from .sparse import SparseTensor
from .transformer import Transformer


class RISE(nn.Module):
    """Same submodules, names and registration order as the official `policy.RISE`."""

    def __init__(self, config: RiseConfig | None = None):
        super().__init__()
        self.config = config = config or RiseConfig()
        self.sparse_encoder = Sparse3DEncoder(
            config.input_dim,
            config.obs_feature_dim,
            max_num_token=config.max_num_token,
            init_dim=config.encoder_init_dim,
            planes=config.encoder_planes,
        )
        self.transformer = Transformer(
            config.hidden_dim,
            config.nheads,
            config.num_encoder_layers,
            config.num_decoder_layers,
            config.dim_feedforward,
        )
        self.action_decoder = DiffusionUNetPolicy(
            config.action_dim,
            config.num_action,
            config.obs_feature_dim,
            num_train_timesteps=config.num_train_timesteps,
            num_inference_steps=config.num_inference_steps,
            diffusion_step_embed_dim=config.diffusion_step_embed_dim,
            down_dims=config.down_dims,
            kernel_size=config.unet_kernel_size,
            n_groups=config.unet_groups,
        )
        self.readout_embed = nn.Embedding(1, config.hidden_dim)

    def encode(self, cloud: SparseTensor, batch_size: int, source_coords: Sequence[np.ndarray] | None = None) -> Tokens:
        """See `Sparse3DEncoder.forward` for `source_coords` (needed for official token choice)."""
        return require_tokens(self.sparse_encoder(cloud, batch_size, source_coords))

    def readout(self, tokens: Tokens) -> torch.Tensor:
        return self.transformer(tokens.tokens, tokens.pos, tokens.padding_mask, self.readout_embed.weight)

    def forward(
        self,
        cloud: SparseTensor,
        batch_size: int,
        noise: torch.Tensor,
        source_coords: Sequence[np.ndarray] | None = None,
    ) -> torch.Tensor:
        """Normalised action chunks [B, T, A] (camera frame, all values in [-1, 1])."""
        tokens = self.encode(cloud, batch_size, source_coords)
        return self.action_decoder.predict_action(self.readout(tokens), noise)


__all__ = ["RISE", "EmptyCloudError"]
