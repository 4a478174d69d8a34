"""The one-pass completer: the LiDPM network (:class:`~lidpm_model.network.LiDPMNet`, same trunk, same condition
encoder, same weights layout) called **once** per scan, trained with the Chamfer distance to the ground truth.

LiNeXt's idea (a single-pass network trained on Chamfer distance, AAAI'26), written here from its description on
top of this project's diffusion network rather than as LiNeXt's own architecture:

* the start cloud is the one LiDPM's sampler uses: FPS(scan ∪ ground disc, n_cond) × duplication (10), noised to
  the fixed step t* = ``t_start`` (299 = t0 − 1, where DPM-Solver starts): x* = sqrt(ᾱ)·x_init + sqrt(1 − ᾱ)·ε,
  ε from a generator seeded per scan (so another seed gives another completion, as for the diffusion model);
* the network is told t* and the condition (the scan's FPS, scaled by sqrt(ᾱ) as LiDPM's); its ε̂ is read as
  the clean cloud through the DDPM inverse x̂0 = (x* − sqrt(1 − ᾱ)·ε̂) / sqrt(ᾱ) — the same reading a
  diffusion model's first step makes, so ``init_from`` the bundled diffusion weights starts from the diffusion
  model's own one-step guess (CD-wise already a completion) and only sharpens it;
* loss: the Chamfer distance (:mod:`lidpm_model.chamfer`) between x̂0 (n_cond × duplication points) and
  ``n_points`` ground-truth points; one conditional pass, no classifier-free guidance (no null condition is
  trained or used).

Training is the third :class:`~lidpm_model.trainer.Task` of the one loop (resume, seeding, checkpoints with
``task: "onepass"``); the condition and the start cloud are built in :func:`prepare_onepass_sample` from each
store sample as ``complete`` builds them from a scan (FPS, disc at z = −lidar_height, r ≤ disc_radius).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .chamfer import chamfer_distance
from .configs import OnePassTrainConfig
from .diffusion import Schedule
from .network import LiDPMNet, net_config
from .samples import augment_pair, check_sample, resize
from .trainer import StepOutput, Task, TrainProgress, TrainResult

TASK = "onepass"
_KDLINE_HEIGHT = 7


# ----------------------------------------------------------------------------------------------- data
def fps(points: np.ndarray, n: int) -> np.ndarray:
    """``n`` points by farthest-point sampling (fpsample's QuickFPS, the store's default); a cloud of at most
    ``n`` points is tiled to ``n``."""
    pts = np.ascontiguousarray(np.asarray(points, np.float32)[:, :3])
    if len(pts) == 0:
        raise ValueError("cannot sample an empty cloud")
    if len(pts) <= n:
        return np.resize(pts, (n, 3)).astype(np.float32)
    import fpsample

    h = min(_KDLINE_HEIGHT, max(1, int(math.log2(len(pts))) - 1))
    idx = np.sort(fpsample.bucket_fps_kdline_sampling(pts, n, h=h, start_idx=0).astype(np.int64))
    return pts[idx]


def disc_points(n: int, radius: float, height: float, rng: np.random.Generator) -> np.ndarray:
    """LiDPM's ground disc under the car: ``n`` points uniform in area within ``radius`` at z = −``height``."""
    theta = rng.uniform(0.0, 2 * np.pi, n)
    r = np.sqrt(rng.uniform(0.0, radius * radius, n))
    return np.stack([r * np.cos(theta), r * np.sin(theta), np.full(n, -height)], axis=1).astype(np.float32)


def prepare_onepass_sample(sample, i: int, rng: np.random.Generator, cfg: OnePassTrainConfig
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(condition (n_cond, 3), start cloud (n_cond·duplication, 3), target (n_points, 3)) float32 of one
    (scan, gt) pair, after the joint augmentation."""
    scan, gt = check_sample(i, sample)
    gt = resize(gt, cfg.n_points, rng)
    scan, gt = augment_pair(np.asarray(scan, np.float32), np.asarray(gt, np.float32), rng, cfg)
    disc = disc_points(cfg.disc_points, cfg.disc_radius, cfg.lidar_height, rng)
    start = np.tile(fps(np.concatenate([disc, scan]), cfg.n_cond), (cfg.duplication, 1))
    return fps(scan, cfg.n_cond), start.astype(np.float32), gt.astype(np.float32)


# ----------------------------------------------------------------------------------------------- the network call
def noised_start(x_init: torch.Tensor, noise: torch.Tensor, t: int, schedule: Schedule) -> torch.Tensor:
    """x* = sqrt(ᾱ_t)·x_init + sqrt(1 − ᾱ_t)·noise."""
    a, s = _coefficients(t, schedule)
    return a * x_init + s * noise


def _coefficients(t: int, schedule: Schedule) -> tuple[float, float]:
    abar = float(schedule.alphas_cumprod()[t])
    return math.sqrt(abar), math.sqrt(1.0 - abar)


def onepass_x0(net: LiDPMNet, x_init: torch.Tensor, cond: torch.Tensor, noise: torch.Tensor, t: int,
               schedule: Schedule) -> torch.Tensor:
    """The completed clouds ``[B, N, 3]``: one conditional pass of ``net`` on the start clouds ``x_init`` noised
    to ``t`` by ``noise``, ε̂ read as x̂0 (see the module docstring). Differentiable (training)."""
    a, s = _coefficients(t, schedule)
    x_t = noised_start(x_init, noise, t, schedule)
    eps = net(x_t, t, a * cond)
    return (x_t - s * eps.to(x_t.dtype)) / a


# ----------------------------------------------------------------------------------------------- the task
class OnePassTask(Task):
    """The one-pass completer (the diffusion network called once, Chamfer loss)."""

    name = TASK
    config_type = OnePassTrainConfig
    config_kind = "lidpm-train-onepass"
    label = "one-pass training config"
    rng_stream = 17
    init_tasks = (TASK, "diffusion")

    def build(self, cfg: OnePassTrainConfig) -> nn.Module:
        return LiDPMNet(net_config(cfg.preset))

    def prepare(self, sample, i: int, rng: np.random.Generator, cfg: OnePassTrainConfig
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return prepare_onepass_sample(sample, i, rng, cfg)

    def forward(self, model: nn.Module, batch: list[torch.Tensor], gen: torch.Generator, cfg: OnePassTrainConfig
                ) -> StepOutput:
        cond, start, gt = batch
        noise = torch.randn(start.shape, device=start.device, dtype=start.dtype, generator=gen)
        x0 = onepass_x0(model, start, cond, noise, cfg.t_start, cfg.schedule)
        return StepOutput(chamfer_distance(x0.float(), gt.float()), {}, (start, noise, x0))

    def preview(self, batch: list[torch.Tensor], out: StepOutput, cfg: OnePassTrainConfig) -> dict:
        cond, start, gt = batch
        x_init, noise, x0 = out.state
        x_t = noised_start(x_init[:1].float(), noise[:1].float(), cfg.t_start, cfg.schedule)
        return {"x_t": x_t[0].cpu().numpy(), "x0_hat": x0[0].detach().float().cpu().numpy(),
                "gt": gt[0].cpu().numpy(), "scan": cond[0].cpu().numpy(), "t": cfg.t_start}


ONEPASS = OnePassTask()


def train_onepass(config: OnePassTrainConfig, samples: Sequence | Iterable, out_dir: str | Path | None = None,
                  resume: bool | str | Path = False, callback: Callable[[TrainProgress], None] | None = None
                  ) -> TrainResult:
    """Train a one-pass completer (see :meth:`lidpm_model.trainer.Task.train`)."""
    return ONEPASS.train(config, samples, out_dir, resume, callback)
