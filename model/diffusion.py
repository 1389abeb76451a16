"""The diffusion action head: a conditional U-Net run through a fixed DDIM schedule."""

from __future__ import annotations

import torch
from torch import nn

from .ddim import DDIMSchedule
from .unet import ConditionalUnet1D, film_split


class LowdimMaskGenerator(nn.Module):
    """Holds only the official `_dummy_variable` (an empty parameter that checkpoints carry).

    With obs_dim = 0 the official mask is all False, so no inpainting ever happens.
    """

    def __init__(self) -> None:
        super().__init__()
        self._dummy_variable = nn.Parameter(torch.empty(0))


class DDIMSampler(nn.Module):
    """actions = sampler(readout [B, G], noise [B, T, A]): all DDIM steps, unrolled.

    The loop bounds are Python constants, so tracing or exporting this module gives one
    graph with the U-Net's weights shared across steps.
    """

    def __init__(self, unet: ConditionalUnet1D, schedule: DDIMSchedule):
        super().__init__()
        self.unet = unet
        self.schedule = schedule

    def forward(self, readout: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        sample = noise
        for index, t in enumerate(self.schedule.timesteps):
            timestep = torch.full((1,), t, dtype=torch.int64, device=noise.device)
            eps = self.unet(sample, timestep, readout)
            sample = self.schedule.step(index, sample, eps)
        return sample


class FilmTableSampler(nn.Module):
    """DDIMSampler's result with every block's FiLM computed once per request, not once per step.

    The timesteps are fixed, so each step's conditioning is a table row plus one product of the
    readout (`unet.film_split`), as in the ONNX sampler (export/sampler_graph.py): the step MLP
    and the blocks' conditioning Linears leave the 20-step loop. Only rounding changes. On CUDA
    that is ~28 fewer kernels in each step's ~120 of the captured graph; on the CPU it skips
    re-reading the conditioning weights (~19 MB) in every step.
    """

    def __init__(self, unet: ConditionalUnet1D, schedule: DDIMSchedule):
        super().__init__()
        self.unet = unet
        self.schedule = schedule
        split = film_split(unet, schedule.timesteps)
        self.register_buffer("table", split.table)  # [S, F]
        self.register_buffer("readout_weight", split.readout_weight)  # [G, F]
        self.widths = split.widths

    def forward(self, readout: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        per_request = nn.functional.mish(readout) @ self.readout_weight  # [B, F]
        films = per_request[:, None] + self.table  # [B, S, F]
        sample = noise
        for index in range(len(self.schedule)):
            eps = self.unet.predict(sample, films[:, index].split(self.widths, dim=1))
            sample = self.schedule.step(index, sample, eps)
        return sample


class DiffusionUNetPolicy(nn.Module):
    """Module named like the official `action_decoder` so its keys match."""

    def __init__(
        self,
        action_dim: int,
        horizon: int,
        obs_feature_dim: int,
        num_train_timesteps: int = 100,
        num_inference_steps: int = 20,
        diffusion_step_embed_dim: int = 256,
        down_dims: tuple[int, ...] = (256, 512),
        kernel_size: int = 5,
        n_groups: int = 8,
    ):
        super().__init__()
        self.action_dim, self.horizon = action_dim, horizon
        self.model = ConditionalUnet1D(
            input_dim=action_dim,
            global_cond_dim=obs_feature_dim,
            diffusion_step_embed_dim=diffusion_step_embed_dim,
            down_dims=down_dims,
            kernel_size=kernel_size,
            n_groups=n_groups,
        )
        self.mask_generator = LowdimMaskGenerator()
        self.num_train_timesteps = num_train_timesteps
        self.schedule = DDIMSchedule.official(num_train_timesteps, num_inference_steps)

    def sampler(self, num_inference_steps: int | None = None) -> DDIMSampler:
        """The unrolled sampler, optionally with a different number of DDIM steps."""
        steps = len(self.schedule) if num_inference_steps is None else num_inference_steps
        return DDIMSampler(self.model, DDIMSchedule.official(self.num_train_timesteps, steps))

    def predict_action(self, readout: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Normalised action chunk [B, T, A] from the readout and the initial noise."""
        expected = (readout.shape[0], self.horizon, self.action_dim)
        if tuple(noise.shape) != expected:
            raise ValueError(f"initial noise must have shape {expected}, got {tuple(noise.shape)}")
        return DDIMSampler(self.model, self.schedule)(readout, noise)
