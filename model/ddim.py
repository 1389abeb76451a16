"""DDIM sampling with the official RISE schedule, written out so it can be exported.

Matches diffusers' `DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2",
clip_sample=True, set_alpha_to_one=True, steps_offset=0, prediction_type="epsilon")` with
eta = 0 and "leading" timestep spacing. Every per-step coefficient is computed once, in
float32 with the same operations diffusers uses, so the loop gives the same numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


def cosine_betas(num_train_timesteps: int, max_beta: float = 0.999) -> torch.Tensor:
    """squaredcos_cap_v2: beta_i = min(1 - abar((i+1)/n) / abar(i/n), max_beta), computed in float64."""

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [
        min(1 - alpha_bar((i + 1) / num_train_timesteps) / alpha_bar(i / num_train_timesteps), max_beta)
        for i in range(num_train_timesteps)
    ]
    return torch.tensor(betas, dtype=torch.float32)


@dataclass(frozen=True)
class DDIMSchedule:
    """Timesteps (descending) and the four float32 coefficients each step needs."""

    timesteps: tuple[int, ...]
    sqrt_alpha: torch.Tensor  # sqrt(abar_t)
    sqrt_one_minus_alpha: torch.Tensor  # sqrt(1 - abar_t)
    sqrt_alpha_prev: torch.Tensor  # sqrt(abar_prev), 1 at the final step (set_alpha_to_one)
    sqrt_one_minus_alpha_prev: torch.Tensor  # sqrt(1 - abar_prev)
    clip_sample: float = 1.0

    @classmethod
    def official(cls, num_train_timesteps: int = 100, num_inference_steps: int = 20) -> DDIMSchedule:
        if num_inference_steps <= 0 or num_inference_steps > num_train_timesteps:
            raise ValueError(f"num_inference_steps must be in [1, {num_train_timesteps}], got {num_inference_steps}")
        alphas_cumprod = torch.cumprod(1.0 - cosine_betas(num_train_timesteps), dim=0)
        final_alpha_cumprod = torch.tensor(1.0)
        step_ratio = num_train_timesteps // num_inference_steps
        timesteps = [i * step_ratio for i in reversed(range(num_inference_steps))]
        alpha = torch.stack([alphas_cumprod[t] for t in timesteps])
        alpha_prev = torch.stack(
            [alphas_cumprod[t - step_ratio] if t - step_ratio >= 0 else final_alpha_cumprod for t in timesteps]
        )
        return cls(
            timesteps=tuple(timesteps),
            sqrt_alpha=alpha**0.5,
            sqrt_one_minus_alpha=(1 - alpha) ** 0.5,
            sqrt_alpha_prev=alpha_prev**0.5,
            sqrt_one_minus_alpha_prev=(1 - alpha_prev) ** 0.5,
        )

    def __len__(self) -> int:
        return len(self.timesteps)

    def step(self, index: int, sample: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """One deterministic DDIM update: predict x0, clip it, move to the previous timestep."""
        x0 = (sample - self.sqrt_one_minus_alpha[index] * eps) / self.sqrt_alpha[index]
        x0 = x0.clamp(-self.clip_sample, self.clip_sample)
        return self.sqrt_alpha_prev[index] * x0 + self.sqrt_one_minus_alpha_prev[index] * eps
