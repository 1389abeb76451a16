"""Our DDIM arithmetic against diffusers' DDIMScheduler with the official RISE arguments."""

from __future__ import annotations

import pytest
import torch

from rise_serve.model.ddim import DDIMSchedule

diffusers = pytest.importorskip("diffusers")


def official_scheduler(steps: int = 20):
    scheduler = diffusers.DDIMScheduler(
        num_train_timesteps=100,
        beta_start=0.0001,
        beta_end=0.02,
        beta_schedule="squaredcos_cap_v2",
        clip_sample=True,
        set_alpha_to_one=True,
        steps_offset=0,
        prediction_type="epsilon",
    )
    scheduler.set_timesteps(steps)
    return scheduler


@pytest.mark.parametrize("steps", [20, 10, 4])
def test_timesteps_match(steps):
    assert DDIMSchedule.official(100, steps).timesteps == tuple(official_scheduler(steps).timesteps.tolist())


def test_reference_values_from_the_specification():
    # rise-reference §1.5: alpha-bar at t = 0, 5, 50, 95 (derived by hand there).
    alphas = torch.cumprod(
        1 - diffusers.DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2").betas, 0
    )
    ours = DDIMSchedule.official(100, 20)
    for t, expected in ((95, 0.003881), (50, 0.47827), (5, 0.98897)):
        index = ours.timesteps.index(t)
        assert ours.sqrt_alpha[index].item() ** 2 == pytest.approx(expected, rel=1e-3)
        assert alphas[t].item() == pytest.approx(expected, rel=1e-3)


@pytest.mark.parametrize("steps", [20, 4])
def test_each_step_matches_diffusers(steps):
    scheduler = official_scheduler(steps)
    ours = DDIMSchedule.official(100, steps)
    gen = torch.Generator().manual_seed(0)
    for index, t in enumerate(scheduler.timesteps):
        # large samples exercise the x0 clipping
        sample = torch.randn(3, 20, 10, generator=gen) * 3
        eps = torch.randn(3, 20, 10, generator=gen)
        expected = scheduler.step(eps, t, sample).prev_sample
        got = ours.step(index, sample, eps)
        assert torch.max(torch.abs(got - expected)).item() <= 1e-6


def test_full_loop_matches_diffusers():
    """20 steps with a nonlinear stand-in for the U-Net: errors must not accumulate."""
    scheduler = official_scheduler(20)
    ours = DDIMSchedule.official(100, 20)
    weight = torch.randn(10, 10, generator=torch.Generator().manual_seed(1)) * 0.3

    def model(x, t):
        return torch.tanh(x @ weight) + 0.01 * float(t)

    start = torch.randn(2, 20, 10, generator=torch.Generator().manual_seed(2))
    a, b = start.clone(), start.clone()
    for index, t in enumerate(scheduler.timesteps):
        a = scheduler.step(model(a, t), t, a).prev_sample
        b = ours.step(index, b, model(b, t))
    assert torch.max(torch.abs(a - b)).item() <= 1e-6
    # set_alpha_to_one: the result is the clipped x0 estimate, inside [-1, 1]
    assert b.abs().max().item() <= 1.0
