"""Diffusion training objective of LiDPM ("global" DDPM) and LiDiff ("local"), reference.md §4.

* Schedule: β linear from 3.5e-5 to 0.007 over T = 1000 steps (float64, as numpy upstream), ᾱ_t = Π(1 − β).
* ``lidpm``: x_t = sqrt(ᾱ_t)·x_0 + sqrt(1 − ᾱ_t)·ε; the condition is the scan scaled by sqrt(ᾱ_t) (the
  same t), loss MSE(ε̂, ε).
* ``lidiff``: x_t = x_0 + sqrt(1 − ᾱ_t)·ε ("local", noise added around the clean points); raw condition;
  loss MSE(ε̂, ε) + reg_weight·(mean(ε̂)² + (std(ε̂) − 1)²), mean and (unbiased) std over all elements.
* Both: with probability ``uncond_prob`` (0.1) the whole batch gets the all-zero condition (classifier-free
  guidance training). ``scale_condition`` overrides the formulation's default condition scaling.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F

Formulation = Literal["lidpm", "lidiff"]

BETA_START = 3.5e-5
BETA_END = 0.007
T_STEPS = 1000
UNCOND_PROB = 0.1
REG_WEIGHT = 5.0


@dataclass(frozen=True)
class Schedule:
    """Linear β schedule; tensors are built on demand on the requested device (float32)."""

    beta_start: float = BETA_START
    beta_end: float = BETA_END
    t_steps: int = T_STEPS

    def betas(self, device: torch.device | str | None = None) -> torch.Tensor:
        return torch.linspace(self.beta_start, self.beta_end, self.t_steps, dtype=torch.float64, device=device)

    def alphas_cumprod(self, device: torch.device | str | None = None) -> torch.Tensor:
        """ᾱ_t, t = 0..T−1, in float64."""
        return torch.cumprod(1.0 - self.betas(device), dim=0)

    def coefficients(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(sqrt(ᾱ_t), sqrt(1 − ᾱ_t)) as float32 ``[B, 1, 1]`` on ``t``'s device."""
        abar = self.alphas_cumprod(t.device)[t.long()]
        return abar.sqrt().float()[:, None, None], (1.0 - abar).sqrt().float()[:, None, None]


def q_sample(x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor, schedule: Schedule = Schedule(),
             formulation: Formulation = "lidpm") -> torch.Tensor:
    """Noisy points x_t for ``x0 [B, N, 3]`` at steps ``t [B]`` (see the module docstring)."""
    a, s = schedule.coefficients(t)
    if formulation == "lidpm":
        return a.to(x0.dtype) * x0 + s.to(x0.dtype) * noise
    if formulation == "lidiff":
        return x0 + s.to(x0.dtype) * noise
    raise ValueError(f"unknown formulation {formulation!r}")


def predicted_x0(x_t: torch.Tensor, eps: torch.Tensor, t: torch.Tensor, schedule: Schedule = Schedule(),
                 formulation: Formulation = "lidpm") -> torch.Tensor:
    """The clean points implied by ε̂ (inverse of :func:`q_sample`); for previews and logging."""
    a, s = schedule.coefficients(t)
    if formulation == "lidpm":
        return (x_t - s * eps) / a
    return x_t - s * eps


def regularizer(eps_hat: torch.Tensor) -> torch.Tensor:
    """LiDiff's mean(ε̂)² + (std(ε̂) − 1)² over all elements (unweighted)."""
    return eps_hat.mean() ** 2 + (eps_hat.std() - 1.0) ** 2


@dataclass
class LossTerms:
    loss: torch.Tensor
    mse: torch.Tensor
    reg: torch.Tensor | None
    t: torch.Tensor
    conditioned: bool
    x_t: torch.Tensor
    eps_hat: torch.Tensor


def diffusion_loss(
    net,
    gt: torch.Tensor,
    scan: torch.Tensor,
    formulation: Formulation = "lidpm",
    schedule: Schedule = Schedule(),
    uncond_prob: float = UNCOND_PROB,
    scale_condition: bool | None = None,
    reg_weight: float = REG_WEIGHT,
    generator: torch.Generator | None = None,
    t_max: int | None = None,
) -> LossTerms:
    """One training loss. ``net(x_t, t, cond_points) -> ε̂`` (a :class:`~lidpm_model.network.LiDPMNet`).

    ``gt [B, N, 3]`` clean points, ``scan [B, M, 3]`` the conditioning scan. Randomness (t, ε, the dropout
    draw) comes from ``generator`` (on ``gt``'s device) or torch's global RNG. ``t_max`` draws t from
    0..t_max−1 only (default: all T steps, as the paper).
    """
    b = gt.shape[0]
    dev = gt.device
    if generator is not None and generator.device.type != dev.type:
        raise ValueError(f"generator on {generator.device}, points on {dev}")
    t_hi = schedule.t_steps if t_max is None else min(int(t_max), schedule.t_steps)
    t = torch.randint(0, t_hi, (b,), device=dev, generator=generator)
    noise = torch.randn(gt.shape, device=dev, dtype=gt.dtype, generator=generator)
    x_t = q_sample(gt, t, noise, schedule, formulation)
    conditioned = bool(torch.rand(1, device=dev, generator=generator).item() >= uncond_prob)
    if scale_condition is None:
        scale_condition = formulation == "lidpm"
    if not conditioned:
        cond = torch.zeros_like(scan)
    elif scale_condition:
        cond = schedule.coefficients(t)[0].to(scan.dtype) * scan
    else:
        cond = scan
    eps_hat = net(x_t, t, cond)
    mse = F.mse_loss(eps_hat.float(), noise.float())
    reg = None
    loss = mse
    if formulation == "lidiff":
        reg = regularizer(eps_hat.float())
        loss = mse + reg_weight * reg
    return LossTerms(loss=loss, mse=mse, reg=reg, t=t, conditioned=conditioned, x_t=x_t, eps_hat=eps_hat)
