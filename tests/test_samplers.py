"""Samplers: LiDPM's DPM-Solver timesteps, oracle recovery of x0, the CFG combination, seeding."""

from __future__ import annotations

import math

import pytest
import torch

from lidpm_model.diffusion import Schedule
from lidpm_model.samplers import (
    SOLVERS,
    cfg_combine,
    dpm_solver_scheduler,
    dpm_solver_timesteps,
    guided,
    is_stochastic,
    sample_ddpm,
    sample_dpm_solver,
    sample_lidiff,
)

LIDPM_TIMESTEPS = [299, 284, 269, 254, 239, 224, 209, 194, 179, 164, 150, 135, 120, 105, 90, 75, 60, 45, 30, 15]


def test_lidpm_dpm_solver_timesteps_and_schedule():
    assert dpm_solver_timesteps(300, 20) == LIDPM_TIMESTEPS
    sched = dpm_solver_scheduler(300, 20)
    assert math.isclose(sched.config.beta_end, 0.0021265916, rel_tol=1e-6)
    assert abs(float(sched.alphas_cumprod[299]) - 0.72291) < 5e-5
    abar = Schedule().alphas_cumprod()
    assert abs(float(abar[299]) - 0.72367) < 5e-5 and abs(float(abar[999]) - 0.02943) < 5e-5


def _oracle(x0: torch.Tensor, abar: torch.Tensor):
    def eps_fn(x, t):
        a = float(abar[t])
        return (x - math.sqrt(a) * x0) / math.sqrt(1 - a)

    return eps_fn


def test_perfect_predictor_recovers_x0_dpm_solver():
    x0 = torch.randn(2, 500, 3, dtype=torch.float64) * 10
    x_init = x0 + 0.3 * torch.randn_like(x0)
    abar = dpm_solver_scheduler(300, 20).alphas_cumprod.double()
    seen = []
    out = sample_dpm_solver(_oracle(x0, abar), x_init, 300, 20, generator=torch.Generator().manual_seed(0),
                            callback=lambda d: seen.append(d["t"]))
    assert seen == LIDPM_TIMESTEPS
    assert torch.allclose(out, x0, atol=1e-4)


def test_lidiff_sampler_solves_for_the_offsets_from_the_start_cloud():
    """LiDiff's loop: 50 steps from t = 999 (linspace spacing), the solver on x − x_init. A predictor that knows
    the clean offsets d0 (ε = (y − sqrt(ᾱ) d0) / sqrt(1 − ᾱ) for y = x − x_init) ends at x_init + d0."""
    x_init = torch.randn(1, 400, 3, dtype=torch.float64) * 10
    d0 = 0.2 * torch.randn_like(x_init)
    abar = Schedule().alphas_cumprod()
    seen = []

    def eps_fn(x, t):
        a = float(abar[t])
        return (x - x_init - math.sqrt(a) * d0) / math.sqrt(1 - a)

    out = sample_lidiff(eps_fn, x_init, 50, generator=torch.Generator().manual_seed(2),
                        callback=lambda d: seen.append(d["t"]))
    assert len(seen) == 50 and seen[:5] == [999, 979, 959, 939, 919] and seen[-1] == 20
    assert torch.allclose(out, x_init + d0, atol=1e-4)


def test_perfect_predictor_recovers_x0_ddpm():
    x0 = torch.randn(1, 400, 3, dtype=torch.float64) * 10
    abar = Schedule().alphas_cumprod()
    steps = []
    out = sample_ddpm(_oracle(x0, abar), x0.clone(), 300, generator=torch.Generator().manual_seed(1),
                      callback=lambda d: steps.append(d["t"]))
    assert steps == list(range(299, -1, -1))
    # the ancestral noise is re-absorbed by the oracle; what is left is the last step's sub-mm residue
    assert (out - x0).abs().max() < 1e-6


def test_cfg_combination():
    g = torch.Generator().manual_seed(0)
    eps_c, eps_u = torch.randn(4, 3, generator=g), torch.randn(4, 3, generator=g)
    # float32 rounding of u + g (c - u) is ~1e-7 absolute: an element of c near 0 fails a purely relative check
    assert torch.allclose(cfg_combine(eps_c, eps_u, 6.0), eps_u + 6.0 * (eps_c - eps_u), atol=1e-6)
    assert torch.equal(cfg_combine(eps_c, eps_u, 0.0), eps_u)
    assert torch.allclose(cfg_combine(eps_c, eps_u, 1.0), eps_c, atol=1e-6)
    fn = guided(lambda x, t: (x * 2, x), 6.0)
    x = torch.ones(1, 2, 3)
    assert torch.allclose(fn(x, 5), x + 6.0 * x)


@pytest.mark.parametrize("sampler", ["dpm", "ddpm"])
def test_deterministic_per_seed(sampler):
    x_init = torch.randn(1, 300, 3)

    def eps_fn(x, t):
        return 0.1 * x

    def run(seed):
        g = torch.Generator().manual_seed(seed)
        if sampler == "dpm":
            return sample_dpm_solver(eps_fn, x_init, 300, 20, generator=g)
        return sample_ddpm(eps_fn, x_init, 50, generator=g)

    assert torch.equal(run(3), run(3))
    assert not torch.equal(run(3), run(4))


def test_bad_arguments():
    with pytest.raises(ValueError, match="t0"):
        sample_ddpm(lambda x, t: x, torch.zeros(1, 5, 3), t0=0)
    with pytest.raises(ValueError, match="B, N, 3"):
        sample_dpm_solver(lambda x, t: x, torch.zeros(5, 3))


@pytest.mark.parametrize("sampler", ["dpm", "ddpm"])
def test_per_sample_generators_make_results_batch_independent(sampler):
    x_init = torch.randn(2, 200, 3)

    def eps_fn(x, t):
        return 0.05 * x

    def run(x, seeds):
        gens = [torch.Generator().manual_seed(s) for s in seeds]
        if sampler == "dpm":
            return sample_dpm_solver(eps_fn, x, 300, 20, generator=gens)
        return sample_ddpm(eps_fn, x, 30, generator=gens)

    both = run(x_init, [7, 8])
    assert torch.allclose(both[0:1], run(x_init[0:1], [7]), atol=1e-6)
    assert torch.allclose(both[1:2], run(x_init[1:2], [8]), atol=1e-6)


def _gaussian_eps(mean: float, std: float, abar: torch.Tensor, seen: list):
    """Exact ε of data N(mean, std²): x_t ~ N(√ᾱ mean, ᾱ std² + 1 − ᾱ), ε = √(1−ᾱ)(x − √ᾱ mean) / var. Records
    the first x it is called with (the sampler's x_t0)."""

    def eps_fn(x, t):
        if not seen:
            seen.append((x.clone(), t))
        a = float(abar[t])
        var = a * std**2 + 1 - a
        return math.sqrt(1 - a) * (x - math.sqrt(a) * mean) / var

    return eps_fn


@pytest.mark.parametrize("solver", list(SOLVERS))
def test_solvers_sample_a_gaussian_and_odes_follow_its_flow(solver):
    """Every solver on the truncated schedule, with the exact ε of Gaussian data and a start drawn from that
    data: the samples have the data's mean and std. The ODE solvers must also land each point where the
    probability-flow ODE takes it (x0 = mean + std·z for x_t0 = √ᾱ mean + √var·z), closer at 20 steps than at 4;
    the SDE solvers must not (their noise moves points off the flow).

    diffusers' third-order SDE update (added in diffusers PR #9104) over-disperses: std +12 % at 20 steps and
    still +4 % at 299 (measured with this test's setup), so its bound is loose; the others are within 2 % at 20."""
    mean, std = 2.0, 0.5
    x_init = mean + std * torch.randn(1, 20_000, 3, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    errors = {}
    for steps in (4, 20):
        abar = dpm_solver_scheduler(300, steps, solver=solver).alphas_cumprod.double()
        seen: list = []
        out = sample_dpm_solver(_gaussian_eps(mean, std, abar, seen), x_init, 300, steps,
                                generator=torch.Generator().manual_seed(6), solver=solver)
        tol = 0.15 if solver == "dpm++3m-sde" else (0.05 if steps == 4 else 0.02)
        assert abs(float(out.mean()) - mean) < 0.01 and abs(float(out.std()) / std - 1) < tol, (steps, out.std())
        x_t, t = seen[0]
        a = float(abar[t])
        flow = mean + std * (x_t - math.sqrt(a) * mean) / math.sqrt(a * std**2 + 1 - a)
        errors[steps] = float((out - flow).abs().mean())
    if is_stochastic(solver):
        assert errors[20] > 0.05 * std
    else:
        assert errors[20] < errors[4] and errors[20] < 5e-3 * std, errors


def test_unknown_solver_is_refused():
    with pytest.raises(ValueError, match="unknown solver 'euler'.*unipc"):
        dpm_solver_scheduler(300, 20, solver="euler")
