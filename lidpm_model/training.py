"""Diffusion training of :class:`~lidpm_model.network.LiDPMNet` on (scan, ground truth) pairs: the diffusion
:class:`~lidpm_model.trainer.Task` of the one training loop (:mod:`lidpm_model.trainer`: resume, seeding, AMP,
DDP, checkpoints).

``train(config, samples, out_dir)`` runs it over any sequence of ``(scan (M, 3), gt (N, 3))`` numpy pairs (the
store's ``sample`` stage gives scan (18000, 3) and gt (180000, 3)).

* Each sample: ``gt`` to ``n_points`` and ``scan`` to ``n_cond`` points (a random subset without replacement,
  or random tiling when there are fewer), then LiDiff's augmentations applied jointly to both
  (:mod:`lidpm_model.samples`, reference.md §2.5). The paper trains on all 180 000 / 18 000 points; the ``tiny``
  preset defaults to 20 000 / 2 000 so CPU steps stay around a second.
* Loss: :func:`lidpm_model.diffusion.diffusion_loss` (``lidpm`` or ``lidiff`` formulation) on the config's
  schedule; t, ε and the condition dropout come from the loop's per-rank torch generator.
* Adam with LiDPM's batch-size scaling (Malladi et al. SDE rule, reference.md §8.3): with
  m = world_size · batch_size / 2, lr = lr·sqrt(m), betas = (1 − m(1 − β1), 1 − m(1 − β2)), eps = eps/sqrt(m)
  (m = 4 for the paper's 4 GPUs × 2 gives 2e-4, (0.6, 0.996), 5e-9). ``batch_scaling=False`` uses the values
  as given. No learning-rate schedule (LiDPM); LiDiff's halving every 5 epochs is not reproduced.
* AMP (bfloat16 by default) on CUDA; DDP under ``torchrun``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .configs import TrainConfig
from .diffusion import diffusion_loss, predicted_x0
from .errors import CheckpointError
from .network import LiDPMNet, net_config
from .samples import augment, augment_pair, check_sample, epoch_order, resize
from .trainer import StepOutput, Task, TrainProgress, TrainResult

__all__ = ["TrainConfig", "TrainProgress", "TrainResult", "DiffusionTask", "DIFFUSION", "adam_hyperparameters",
           "augment", "resize", "epoch_order", "prepare_sample", "train"]


def adam_hyperparameters(lr: float, beta1: float, beta2: float, eps: float, effective_batch: int,
                         scaling: bool = True) -> dict:
    """LiDPM's Adam settings for ``effective_batch`` = world size × per-process batch (see module doc)."""
    m = effective_batch / 2 if scaling else 1.0
    b1, b2 = 1.0 - m * (1.0 - beta1), 1.0 - m * (1.0 - beta2)
    if not (0.0 <= b1 < 1.0 and 0.0 <= b2 < 1.0):
        raise ValueError(f"effective batch {effective_batch} gives Adam betas ({b1:.3f}, {b2:.4f}) outside "
                         "[0, 1); use a smaller batch or batch_scaling=False")
    return {"lr": lr * math.sqrt(m), "betas": (b1, b2), "eps": eps / math.sqrt(m)}


def prepare_sample(sample, i: int, rng: np.random.Generator, cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """(scan (n_cond, 3), gt (n_points, 3)) float32 after resizing and augmentation."""
    scan, gt = check_sample(i, sample)
    gt = resize(gt, cfg.n_points, rng)
    scan = resize(scan, cfg.n_cond, rng)
    scan, gt = augment_pair(scan, gt, rng, cfg)
    return scan.astype(np.float32), gt.astype(np.float32)


class DiffusionTask(Task):
    """The LiDPM (or LiDiff) noise predictor and condition encoder."""

    name = "diffusion"
    config_type = TrainConfig
    config_kind = "lidpm-train"
    label = "training config"
    rng_stream = 11

    def check_resume(self, saved: TrainConfig, given: TrainConfig, path: Path) -> None:
        if "formulation" in given.model_fields_set and saved.formulation != given.formulation:
            raise CheckpointError(path, f"checkpoint was trained with formulation {saved.formulation!r}, "
                                        f"not {given.formulation!r}")

    def build(self, cfg: TrainConfig) -> nn.Module:
        return LiDPMNet(net_config(cfg.preset))

    def adam(self, cfg: TrainConfig, global_batch: int) -> dict:
        return adam_hyperparameters(cfg.lr, cfg.beta1, cfg.beta2, cfg.adam_eps, global_batch, cfg.batch_scaling)

    def prepare(self, sample, i: int, rng: np.random.Generator, cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
        return prepare_sample(sample, i, rng, cfg)

    def forward(self, model: nn.Module, batch: list[torch.Tensor], gen: torch.Generator, cfg: TrainConfig
                ) -> StepOutput:
        scan, gt = batch
        terms = diffusion_loss(model, gt, scan, cfg.formulation, cfg.schedule, cfg.uncond_prob,
                               cfg.scale_condition, cfg.reg_weight, generator=gen, t_max=cfg.t_max)
        report = {"mse": float(terms.mse.detach()), "reg": None if terms.reg is None else float(terms.reg.detach()),
                  "t": terms.t.tolist(), "conditioned": terms.conditioned}
        return StepOutput(terms.loss, report, terms)

    def preview(self, batch: list[torch.Tensor], out: StepOutput, cfg: TrainConfig) -> dict:
        scan, gt = batch
        terms = out.state
        x0 = predicted_x0(terms.x_t[:1].float(), terms.eps_hat[:1].float(), terms.t[:1], cfg.schedule,
                          cfg.formulation)
        return {"x_t": terms.x_t[0].float().cpu().numpy(), "x0_hat": x0[0].cpu().numpy(),
                "gt": gt[0].cpu().numpy(), "scan": scan[0].cpu().numpy(), "t": int(terms.t[0])}


DIFFUSION = DiffusionTask()


def train(config: TrainConfig, samples: Sequence | Iterable, out_dir: str | Path | None = None,
          resume: bool | str | Path = False, callback: Callable[[TrainProgress], None] | None = None
          ) -> TrainResult:
    """Train a diffusion network (see :meth:`lidpm_model.trainer.Task.train`); a checkpoint of another
    formulation than an explicitly given one raises :class:`CheckpointError` on resume."""
    return DIFFUSION.train(config, samples, out_dir, resume, callback)
