"""Samplers for LiDPM completion: DDPM ancestral and multistep solvers (diffusers), started at an intermediate step.

Both follow k-diffusion's shape — a pure function taking a noise predictor, the start cloud and a per-step
``callback`` — and leave the schedule to small functions. The predictor ``eps_fn(x_t, t)`` receives the
current points ``[B, N, 3]`` and the integer training timestep ``t`` and returns ε̂ of the same shape; classifier-
free guidance lives in the predictor (:func:`guided`), so the samplers never call the network twice.

LiDPM's two inference scripts, re-implemented from their description (reference.md §4.6):

* :func:`sample_ddpm` — x_{t0-1} = q(x_init, t0-1) on the training schedule, then all t0 ancestral steps with
  σ_t² = β_t (fewer steps need the solver; LiDPM issue #6).
* :func:`sample_dpm_solver` — diffusers' ``DPMSolverMultistepScheduler`` (sde-dpmsolver++, order 2) rebuilt on the
  *truncated* schedule linspace(β_start, β_{t0}, t0), ``set_timesteps(steps)`` → 299, 284, …, 15 for t0 = 300 and
  20 steps; the scheduler's integer t goes to the network unchanged. ``solver`` swaps the scheduler for another
  multistep solver on the same schedule and timesteps (:data:`SOLVERS`: DPM-Solver++ 2M / 3M, SDE or ODE, and
  UniPC), diffusers' defaults otherwise (lower-order final steps, final σ = 0).

LiDiff's own sampler (reference.md §4.5), for LiDiff's weights ("local" formulation):

* :func:`sample_lidiff` — the same scheduler on the full 1000-step schedule, ``set_timesteps(50)`` (999, 979,
  ..., 20), started from x_init + N(0, I); the solver is given the offsets x_t − x_init and every step puts
  x_init back: x ← x_init + step(ε̂, t, x − x_init).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

import torch

from .diffusion import Schedule

EpsFn = Callable[[torch.Tensor, int], torch.Tensor]
StepCallback = Callable[[dict], None]


def cfg_combine(eps_cond: torch.Tensor, eps_uncond: torch.Tensor, guidance: float) -> torch.Tensor:
    """Classifier-free guidance: ε = ε_u + γ·(ε_c − ε_u). γ = 0 is unconditional, γ = 1 purely conditional."""
    return eps_uncond + guidance * (eps_cond - eps_uncond)


def guided(eps_pair_fn: Callable[[torch.Tensor, int], tuple[torch.Tensor, torch.Tensor]], guidance: float) -> EpsFn:
    """Wrap a predictor returning (ε_cond, ε_uncond) from one batched pass into a guided ε predictor."""

    def eps_fn(x: torch.Tensor, t: int) -> torch.Tensor:
        eps_c, eps_u = eps_pair_fn(x, t)
        return cfg_combine(eps_c, eps_u, guidance)

    return eps_fn


Generators = torch.Generator | list[torch.Generator] | None


def noise_like(x: torch.Tensor, generator: Generators) -> torch.Tensor:
    """Standard normal noise shaped like ``x``; a list of generators draws each sample from its own, so a
    scan's result does not depend on the batch it was put in."""
    if isinstance(generator, list):
        if len(generator) != x.shape[0]:
            raise ValueError(f"{len(generator)} generators for a batch of {x.shape[0]}")
        return torch.cat([torch.randn((1, *x.shape[1:]), generator=g, device=x.device, dtype=x.dtype)
                          for g in generator])
    return torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)


def _check_start(x_init: torch.Tensor, t0: int, schedule: Schedule) -> None:
    if x_init.ndim != 3 or x_init.shape[-1] != 3:
        raise ValueError(f"x_init must be [B, N, 3], got {tuple(x_init.shape)}")
    if not 1 <= t0 <= schedule.t_steps:
        raise ValueError(f"t0 must be in 1..{schedule.t_steps}, got {t0}")


@torch.no_grad()
def sample_ddpm(
    eps_fn: EpsFn,
    x_init: torch.Tensor,
    t0: int = 300,
    schedule: Schedule = Schedule(),
    generator: Generators = None,
    callback: StepCallback | None = None,
) -> torch.Tensor:
    """DDPM ancestral sampling from q(x_init, t0−1): t = t0−1 … 0, x ← (x − β_t/√(1−ᾱ_t)·ε̂)/√α_t + √β_t·z."""
    _check_start(x_init, t0, schedule)
    betas = schedule.betas()
    abar = schedule.alphas_cumprod()
    t_start = t0 - 1
    x = math.sqrt(abar[t_start]) * x_init + math.sqrt(1 - abar[t_start]) * noise_like(x_init, generator)
    for i, t in enumerate(range(t_start, -1, -1)):
        eps = eps_fn(x, t)
        beta, a_bar = float(betas[t]), float(abar[t])
        x0_pred = (x - math.sqrt(1 - a_bar) * eps) / math.sqrt(a_bar)
        x = (x - beta / math.sqrt(1 - a_bar) * eps) / math.sqrt(1 - beta)
        if t > 0:
            x = x + math.sqrt(beta) * noise_like(x, generator)
        if callback is not None:
            callback({"i": i, "t": t, "x": x, "x0_pred": x0_pred, "n_steps": t0})
    return x


SOLVERS: dict[str, tuple[str, str | None, int]] = {
    "dpm++2m-sde": ("dpm", "sde-dpmsolver++", 2),  # LiDPM's and LiDiff's
    "dpm++2m": ("dpm", "dpmsolver++", 2),
    "dpm++3m-sde": ("dpm", "sde-dpmsolver++", 3),
    "dpm++3m": ("dpm", "dpmsolver++", 3),
    "unipc": ("unipc", None, 2),  # UniPC-bh2 predictor-corrector (an ODE solver)
}
"""Solver name -> (scheduler family, DPM-Solver algorithm type, order). SDE solvers draw noise every step."""
DEFAULT_SOLVER = "dpm++2m-sde"


def is_stochastic(solver: str) -> bool:
    """Whether ``solver`` draws fresh noise at each step (the SDE variants)."""
    return _solver(solver)[1] == "sde-dpmsolver++"


def _solver(solver: str) -> tuple[str, str | None, int]:
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; choose one of {', '.join(SOLVERS)}")
    return SOLVERS[solver]


#: Held while a scheduler class is imported (see :func:`multistep_scheduler`).
_IMPORT_LOCK = threading.Lock()


def multistep_scheduler(n_train: int, beta_start: float, beta_end: float, steps: int, solver: str = DEFAULT_SOLVER):
    """A diffusers multistep scheduler of ``solver`` on linspace(beta_start, beta_end, n_train), ``steps`` steps."""
    family, algorithm, order = _solver(solver)
    common = dict(num_train_timesteps=n_train, beta_start=beta_start, beta_end=beta_end, beta_schedule="linear",
                  solver_order=order, prediction_type="epsilon")
    with _IMPORT_LOCK:  # diffusers' lazy top-level module is not thread-safe: threads of a dask worker import at once
        if family == "unipc":
            from diffusers.schedulers.scheduling_unipc_multistep import UniPCMultistepScheduler as cls
        else:
            from diffusers.schedulers.scheduling_dpmsolver_multistep import DPMSolverMultistepScheduler as cls
    sched = cls(**common) if family == "unipc" else cls(algorithm_type=algorithm, **common)
    sched.set_timesteps(steps)
    return sched


def dpm_solver_scheduler(t0: int = 300, steps: int = 20, schedule: Schedule = Schedule(),
                         solver: str = DEFAULT_SOLVER):
    """LiDPM's DPM-Solver++ (or another ``solver``): the scheduler rebuilt on the truncated schedule
    linspace(β_start, β_{t0}, t0)."""
    if not 1 <= steps <= t0:
        raise ValueError(f"steps must be in 1..t0={t0}, got {steps}")
    betas = schedule.betas().float()
    beta_end = float(betas[min(t0, schedule.t_steps - 1)])
    return multistep_scheduler(t0, schedule.beta_start, beta_end, steps, solver)


def _step(sched, solver: str, eps: torch.Tensor, t: int, x: torch.Tensor, generator: Generators) -> torch.Tensor:
    if is_stochastic(solver):
        return sched.step(eps, t, x, generator=generator).prev_sample
    return sched.step(eps, t, x).prev_sample


def dpm_solver_timesteps(t0: int = 300, steps: int = 20, solver: str = DEFAULT_SOLVER) -> list[int]:
    return [int(t) for t in dpm_solver_scheduler(t0, steps, solver=solver).timesteps]


@torch.no_grad()
def sample_dpm_solver(
    eps_fn: EpsFn,
    x_init: torch.Tensor,
    t0: int = 300,
    steps: int = 20,
    schedule: Schedule = Schedule(),
    generator: Generators = None,
    callback: StepCallback | None = None,
    solver: str = DEFAULT_SOLVER,
) -> torch.Tensor:
    """DPM-Solver++ (SDE, order 2; or ``solver``) from q'(x_init, t0−1) on the truncated schedule, ``steps``
    network calls."""
    _check_start(x_init, t0, schedule)
    sched = dpm_solver_scheduler(t0, steps, schedule, solver)
    timesteps = [int(t) for t in sched.timesteps]
    noise = noise_like(x_init, generator)
    x = sched.add_noise(x_init, noise, torch.tensor([timesteps[0]]))
    abar = sched.alphas_cumprod.to(torch.float64)
    for i, t in enumerate(timesteps):
        eps = eps_fn(x, t)
        a_bar = float(abar[t])
        x0_pred = (x - math.sqrt(1 - a_bar) * eps) / math.sqrt(a_bar)
        x = _step(sched, solver, eps, t, x, generator)
        if callback is not None:
            callback({"i": i, "t": t, "x": x, "x0_pred": x0_pred, "n_steps": len(timesteps)})
    return x


def lidiff_scheduler(steps: int = 50, schedule: Schedule = Schedule(), solver: str = DEFAULT_SOLVER):
    """LiDiff's DPM-Solver++ (sde-dpmsolver++, order 2; or ``solver``) on the full training schedule."""
    if not 1 <= steps <= schedule.t_steps:
        raise ValueError(f"steps must be in 1..{schedule.t_steps}, got {steps}")
    return multistep_scheduler(schedule.t_steps, schedule.beta_start, schedule.beta_end, steps, solver)


@torch.no_grad()
def sample_lidiff(
    eps_fn: EpsFn,
    x_init: torch.Tensor,
    steps: int = 50,
    schedule: Schedule = Schedule(),
    generator: Generators = None,
    callback: StepCallback | None = None,
    solver: str = DEFAULT_SOLVER,
) -> torch.Tensor:
    """LiDiff's completion loop: x = x_init + N(0, I) at t = T−1, then ``steps`` solver steps on the offsets
    x − x_init, x_init added back after each (the VP solver sees the offset as a sample whose x_0 ≈ 0)."""
    _check_start(x_init, schedule.t_steps, schedule)
    sched = lidiff_scheduler(steps, schedule, solver)
    timesteps = [int(t) for t in sched.timesteps]
    x = x_init + noise_like(x_init, generator)
    abar = schedule.alphas_cumprod()
    for i, t in enumerate(timesteps):
        eps = eps_fn(x, t)
        x0_pred = x - math.sqrt(1 - float(abar[t])) * eps  # local formulation: x_t = x_0 + σ_t ε
        x = x_init + _step(sched, solver, eps, t, x - x_init, generator)
        if callback is not None:
            callback({"i": i, "t": t, "x": x, "x0_pred": x0_pred, "n_steps": len(timesteps)})
    return x


SAMPLERS = {"dpm-solver": sample_dpm_solver, "ddpm": sample_ddpm, "lidiff": sample_lidiff}
