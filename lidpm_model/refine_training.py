"""Training of the refinement network (:class:`~lidpm_model.refine.RefineNet`) on (scan, ground truth) pairs:
the refinement :class:`~lidpm_model.trainer.Task` of the one training loop (:mod:`lidpm_model.trainer`).

As LiDiff's ``train_refine.py`` (reference.md §5): the diffusion model is not in the loop; the network learns to
denoise and upsample a jittered copy of the ground truth.

* Each sample: ``gt`` and ``scan`` are augmented jointly (the diffusion training's augmentations,
  :mod:`lidpm_model.samples`: yaw, small rotations, scale, y flip); the **input** is ``gt ∪ scan`` jittered per
  coordinate by clip(σ·N(0, 1), ±clip) (σ = 0.2 m, clip 0.3 m), kept at d < 50 m and sampled to ``n_points``;
  the **target** is ``gt`` deduplicated at 0.1 m (one point per occupied 0.1 m cell), kept at d < 50 m and
  sampled to ``2·n_points`` (random subset, or random tiling when there are fewer points).
* Loss: the Chamfer distance (:mod:`lidpm_model.chamfer`) between the ``k·n_points`` refined points and the
  target. Adam lr 1e-4, betas (0.9, 0.999), no schedule, no batch-size scaling (LiDiff).
* ``input_run`` (``train --task refine --input-run RUN``): the input is instead the sample's stored completion
  (a third array: the diffusion model's output for that scan, what the network refines at inference), augmented
  with the pair, kept at d < 50 m and sampled to ``n_points``; the target is the same.
* ``n_points`` is the size of the clouds the model refines: the diffusion output, 180 000 for the paper model
  and 20 000 for the ``tiny`` one (the ``refine-tiny`` default).
* Checkpoints with ``task: "refine"``; exact resume, DDP under ``torchrun`` as the diffusion training; float32
  unless ``amp`` is asked for (on CUDA).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .chamfer import chamfer_distance
from .checkpoint import load_checkpoint, load_net
from .configs import RefineTrainConfig
from .errors import CheckpointError, TrainingDataError
from .refine import RefineNet, refine_config
from .samples import augment_pair, check_sample, resize
from .trainer import StepOutput, Task, TrainProgress, TrainResult

TASK = "refine"


# ----------------------------------------------------------------------------------------------- data
def dedupe(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point (the first) per occupied ``floor(p / voxel)`` cell, in the original order."""
    cells = np.floor(np.asarray(points, np.float64) / voxel).astype(np.int64)
    if len(cells) == 0:
        return points
    cells -= cells.min(0)
    span = cells.max(0) + 1
    keys = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]  # one int64 per cell (< 2^63 here)
    _, first = np.unique(keys, return_index=True)
    return points[np.sort(first)]


def jitter(points: np.ndarray, sigma: float, clip: float, rng: np.random.Generator) -> np.ndarray:
    """``points + clip(sigma · N(0, 1), -clip, clip)`` per coordinate (LiDiff's ``jitter_point_cloud``)."""
    noise = np.clip(sigma * rng.standard_normal(points.shape), -clip, clip)
    return (points + noise).astype(np.float32)


def _in_range(points: np.ndarray, max_range: float) -> np.ndarray:
    return points[np.linalg.norm(points, axis=1) < max_range]


def prepare_refine_sample(sample, i: int, rng: np.random.Generator, cfg: RefineTrainConfig
                          ) -> tuple[np.ndarray, np.ndarray]:
    """(input (n_points, 3), target (target_factor·n_points, 3)) float32 for one (scan, gt) pair, or with
    ``cfg.input_run`` one (scan, gt, completion) triple."""
    if cfg.input_run is not None:
        if not isinstance(sample, (tuple, list)) or len(sample) != 3:
            raise TrainingDataError(f"sample {i}: input_run {cfg.input_run!r} needs (scan, gt, completion) samples")
        scan, gt = check_sample(i, sample[:2])
        comp = np.asarray(sample[2])
        if comp.ndim != 2 or comp.shape[1] != 3 or comp.shape[0] == 0 or not np.isfinite(comp).all():
            raise TrainingDataError(f"sample {i}: the completion must be a non-empty finite (N, 3) array, "
                                    f"got {comp.dtype} {comp.shape}")
        both, gt = augment_pair(np.concatenate([comp, scan]).astype(np.float32), np.asarray(gt, np.float32), rng,
                                cfg)
        noisy = _in_range(both[: len(comp)], cfg.max_range)
    else:
        scan, gt = check_sample(i, sample)
        scan, gt = augment_pair(np.asarray(scan, np.float32), np.asarray(gt, np.float32), rng, cfg)
        noisy = _in_range(jitter(np.concatenate([gt, scan]), cfg.jitter_sigma, cfg.jitter_clip, rng),
                          cfg.max_range)
    target = _in_range(dedupe(gt, cfg.dedup_voxel), cfg.max_range)
    if len(target) == 0 or len(noisy) == 0:
        raise TrainingDataError(f"sample {i}: no ground-truth point within {cfg.max_range} m")
    return (resize(noisy, cfg.n_points, rng).astype(np.float32),
            resize(target, cfg.target_factor * cfg.n_points, rng).astype(np.float32))


# ----------------------------------------------------------------------------------------------- the task
class RefineTask(Task):
    """LiDiff's refinement network (no diffusion model in the loop)."""

    name = TASK
    config_type = RefineTrainConfig
    config_kind = "lidpm-train-refine"
    label = "refinement training config"
    rng_stream = 13

    def check_resume(self, saved: RefineTrainConfig, given: RefineTrainConfig, path: Path) -> None:
        if "input_run" in given.model_fields_set and saved.input_run != given.input_run:
            raise CheckpointError(path, f"checkpoint was trained on the completions of run {saved.input_run!r}, "
                                        f"not {given.input_run!r}")

    def build(self, cfg: RefineTrainConfig) -> nn.Module:
        return RefineNet(refine_config(cfg.preset))

    def prepare(self, sample, i: int, rng: np.random.Generator, cfg: RefineTrainConfig
                ) -> tuple[np.ndarray, np.ndarray]:
        return prepare_refine_sample(sample, i, rng, cfg)

    def forward(self, model: nn.Module, batch: list[torch.Tensor], gen: torch.Generator, cfg: RefineTrainConfig
                ) -> StepOutput:
        x, target = batch
        refined = model(x)
        return StepOutput(chamfer_distance(refined, target), {}, refined)

    def preview(self, batch: list[torch.Tensor], out: StepOutput, cfg: RefineTrainConfig) -> dict:
        x, target = batch
        return {"input": x[0].cpu().numpy(), "refined": out.state[0].detach().float().cpu().numpy(),
                "target": target[0].cpu().numpy()}


REFINE = RefineTask()


def train_refine(config: RefineTrainConfig, samples: Sequence | Iterable, out_dir: str | Path | None = None,
                 resume: bool | str | Path = False, callback: Callable[[TrainProgress], None] | None = None
                 ) -> TrainResult:
    """Train a refinement network (see :meth:`lidpm_model.trainer.Task.train`)."""
    return REFINE.train(config, samples, out_dir, resume, callback)


def load_refine_checkpoint(path: str | Path, preset: str | None = None) -> dict:
    """A validated refinement checkpoint (``task: "refine"``); see :func:`lidpm_model.checkpoint.load_checkpoint`."""
    return load_checkpoint(path, preset=preset, task=TASK)


def load_refine_net(path: str | Path, device: torch.device | str = "cpu") -> RefineNet:
    """The refinement network of a checkpoint file, in eval mode on ``device``."""
    return load_net(path, device, task=TASK)  # type: ignore[return-value]
