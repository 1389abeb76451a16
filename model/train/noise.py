"""The DDPM forward process and loss the official policy trains with (diffusers' add_noise, written out).

Official `compute_loss`: eps ~ N(0, I), t ~ U{0..99} per sample, x_t = sqrt(abar_t) x0 +
sqrt(1 - abar_t) eps, loss = mean((unet(x_t, t, readout) - eps)^2) over every element
(the inpainting mask is empty). The schedule is squaredcos_cap_v2 over 100 steps.
"""

from __future__ import annotations

import torch

from ..ddim import cosine_betas
from ..unet import ConditionalUnet1D


class NoiseSchedule:
    """betas, alphas and their cumulative product, float32 as diffusers keeps them."""

    def __init__(self, num_train_timesteps: int = 100):
        self.num_train_timesteps = num_train_timesteps
        self.betas = cosine_betas(num_train_timesteps)
        self.alphas = 1.0 - self.betas
        self.alphas_cumprod = torch.cumprod(self.alphas, dim=0)

    def add_noise(self, sample: torch.Tensor, noise: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """x_t for each sample's timestep; coefficients broadcast over every non-batch axis."""
        abar = self.alphas_cumprod.to(sample.device)[timesteps].to(sample.dtype)
        shape = (-1,) + (1,) * (sample.dim() - 1)
        return abar.sqrt().reshape(shape) * sample + (1 - abar).sqrt().reshape(shape) * noise


def diffusion_loss(
    unet: ConditionalUnet1D,
    schedule: NoiseSchedule,
    readout: torch.Tensor,
    actions: torch.Tensor,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Epsilon-prediction MSE for normalised action chunks [B, T, A] conditioned on readout [B, G]."""
    batch = actions.shape[0]
    noise = torch.randn(actions.shape, generator=generator, device=actions.device, dtype=actions.dtype)
    timesteps = torch.randint(0, schedule.num_train_timesteps, (batch,), generator=generator, device=actions.device)
    noisy = schedule.add_noise(actions, noise, timesteps)
    return torch.mean((unet(noisy, timesteps, readout) - noise) ** 2)
