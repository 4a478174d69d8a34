"""Training of the refinement network (:class:`~lidpm_model.refine.RefineNet`) on (scan, ground truth) pairs.

As LiDiff's ``train_refine.py`` (reference.md §5): the diffusion model is not in the loop; the network learns to
denoise and upsample a jittered copy of the ground truth.

* Each sample: ``gt`` and ``scan`` are augmented jointly (the diffusion training's augmentations, reference.md
  §2.5: yaw, small rotations, scale, y flip); the **input** is ``gt ∪ scan`` jittered per coordinate by
  clip(σ·N(0, 1), ±clip) (σ = 0.2 m, clip 0.3 m), kept at d < 50 m and sampled to ``n_points``; the **target**
  is ``gt`` deduplicated at 0.1 m (one point per occupied 0.1 m cell), kept at d < 50 m and sampled to
  ``2·n_points`` (random subset, or random tiling when there are fewer points).
* Loss: the Chamfer distance (:mod:`lidpm_model.chamfer`) between the ``k·n_points`` refined points and the
  target. Adam lr 1e-4, betas (0.9, 0.999), no schedule, no batch-size scaling (LiDiff).
* ``n_points`` is the size of the clouds the model refines: the diffusion output, 180 000 for the paper model
  and 20 000 for the ``tiny`` one (the ``refine-tiny`` default).
* Checkpoints as the diffusion training (:mod:`lidpm_model.checkpoint`, ``task: "refine"``), written atomically
  to ``out_dir/checkpoints/last.pt``; exact resume (epoch order a function of (seed, epoch), generator states
  saved). Single process (no DDP); float32 (no AMP).

Progress goes to ``callback(RefineProgress)`` after every step; nothing here prints.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, model_validator

from .chamfer import chamfer_distance
from .checkpoint import FORMAT, VERSION, load_checkpoint, load_weights, save_checkpoint
from .errors import CheckpointError, TrainingDataError
from .refine import RefineNet, RefinePresetName, refine_config
from .training import _as_sequence, _check_sample, _write_config, augment, epoch_order, resize

TASK = "refine"
REFINE_DEFAULTS: dict[str, dict[str, int]] = {
    "refine-paper": {"batch_size": 8, "n_points": 180_000},
    "refine-tiny": {"batch_size": 1, "n_points": 20_000},
}
RUN_CONTROL = ("epochs", "max_steps", "checkpoint_every", "preview_every", "device", "keep_checkpoints")


class RefineTrainConfig(BaseModel):
    """Refinement training settings (saved in every checkpoint and as ``config.yaml`` in the run folder)."""

    model_config = ConfigDict(extra="forbid")

    preset: RefinePresetName = "refine-tiny"
    """``refine-paper`` (21.7 M parameters, LiDiff's) or ``refine-tiny`` (channel multiplier 0.25)."""
    epochs: int | None = None
    max_steps: int | None = None
    batch_size: int | None = None
    """Samples per step (default: refine-paper 8 as LiDiff, refine-tiny 1)."""
    n_points: int | None = None
    """Input points per sample (default: refine-paper 180000, refine-tiny 20000); the target has twice as many."""
    target_factor: int = 2
    """Target size = target_factor × n_points (LiDiff: 2)."""
    jitter_sigma: float = 0.2
    jitter_clip: float = 0.3
    dedup_voxel: float = 0.1
    """The target keeps one point per cell of this edge (m)."""
    max_range: float = 50.0
    lr: float = 1e-4
    beta1: float = 0.9
    beta2: float = 0.999
    adam_eps: float = 1e-8
    augment: bool = True
    perturb_sigma: float = 0.06
    perturb_clip: float = 0.18
    scale_low: float = 0.95
    scale_high: float = 1.05
    flip_prob: float = 0.5
    seed: int = 42
    device: str = "cpu"
    checkpoint_every: int = 500
    keep_checkpoints: bool = False
    preview_every: int = 0
    """Steps between previews (input, refined output and target of sample 0) in the progress callback."""

    @model_validator(mode="after")
    def _check(self) -> RefineTrainConfig:
        if self.epochs is not None and self.max_steps is not None:
            raise ValueError("give epochs or max_steps, not both")
        for name in ("epochs", "max_steps", "batch_size", "n_points", "target_factor"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ValueError(f"{name} must be at least 1, got {v}")
        if self.checkpoint_every < 1:
            raise ValueError("checkpoint_every must be at least 1")
        if self.jitter_sigma < 0 or self.jitter_clip < 0 or self.dedup_voxel <= 0:
            raise ValueError("jitter_sigma, jitter_clip must be >= 0 and dedup_voxel > 0")
        return self

    def resolved(self) -> RefineTrainConfig:
        upd = {k: v for k, v in REFINE_DEFAULTS[self.preset].items() if getattr(self, k) is None}
        return self.model_copy(update=upd)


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
    """(input (n_points, 3), target (target_factor·n_points, 3)) float32 for one (scan, gt) pair."""
    scan, gt = _check_sample(i, sample)
    gt = np.asarray(gt, np.float32)
    scan = np.asarray(scan, np.float32)
    if cfg.augment:
        both = augment(np.concatenate([gt, scan]), rng, cfg)
        gt, scan = both[: len(gt)], both[len(gt):]
    target = _in_range(dedupe(gt, cfg.dedup_voxel), cfg.max_range)
    noisy = _in_range(jitter(np.concatenate([gt, scan]), cfg.jitter_sigma, cfg.jitter_clip, rng), cfg.max_range)
    if len(target) == 0 or len(noisy) == 0:
        raise TrainingDataError(f"sample {i}: no ground-truth point within {cfg.max_range} m")
    return (resize(noisy, cfg.n_points, rng).astype(np.float32),
            resize(target, cfg.target_factor * cfg.n_points, rng).astype(np.float32))


# ----------------------------------------------------------------------------------------------- loop
@dataclass
class RefineProgress:
    step: int
    total_steps: int
    epoch: int
    loss: float
    lr: float
    seconds: float
    preview: dict | None = None
    """Every ``preview_every`` steps: numpy ``input``, ``refined`` and ``target`` of sample 0."""


@dataclass
class RefineTrainResult:
    steps: int
    losses: list[float] = field(default_factory=list)
    checkpoint: Path | None = None
    config: RefineTrainConfig | None = None


def load_refine_checkpoint(path: str | Path, preset: str | None = None) -> dict:
    """A validated refinement checkpoint (``task: "refine"``); see :func:`lidpm_model.checkpoint.load_checkpoint`."""
    return load_checkpoint(path, preset=preset, task=TASK)


def refine_net_from_checkpoint(ckpt: dict, path: str | Path | None = None) -> RefineNet:
    from .refine import RefineConfig

    try:
        config = RefineConfig(**ckpt["net_config"])
    except Exception as exc:
        raise CheckpointError(path, f"bad refinement network config in checkpoint: {exc}") from None
    net = RefineNet(config)
    load_weights(net, ckpt["model"], path)
    return net


def load_refine_net(path: str | Path, device: torch.device | str = "cpu") -> RefineNet:
    """The refinement network of a checkpoint file, in eval mode on ``device``."""
    return refine_net_from_checkpoint(load_refine_checkpoint(path), path).to(device).eval()


def train_refine(
    config: RefineTrainConfig,
    samples: Sequence | Iterable,
    out_dir: str | Path | None = None,
    resume: bool | str | Path = False,
    callback: Callable[[RefineProgress], None] | None = None,
) -> RefineTrainResult:
    """Train a refinement network; checkpoints go to ``out_dir/checkpoints/last.pt`` (none without ``out_dir``).

    ``resume=True`` continues from ``out_dir/checkpoints/last.pt`` (a path: from that file) with the
    checkpoint's settings, except the run-control fields (epochs, max_steps, device, ...) of ``config``.
    """
    out = Path(out_dir) if out_dir is not None else None
    cfg = config.resolved()
    ckpt = None
    if resume:
        ck_path = Path(resume) if not isinstance(resume, bool) else (
            out / "checkpoints" / "last.pt" if out is not None else None)
        if ck_path is None:
            raise CheckpointError(None, "resume needs a run folder or a checkpoint path")
        explicit = config.model_fields_set
        ckpt = load_refine_checkpoint(ck_path, preset=cfg.preset if "preset" in explicit else None)
        try:
            saved = RefineTrainConfig(**ckpt["config"])
        except ValueError as exc:
            raise CheckpointError(ck_path, f"bad refinement training config in checkpoint: {exc}") from None
        upd = {k: getattr(config, k) for k in RUN_CONTROL if k in explicit and k not in ("epochs", "max_steps")}
        if config.epochs is not None or config.max_steps is not None:
            upd.update(epochs=config.epochs, max_steps=config.max_steps)
        cfg = RefineTrainConfig(**{**saved.model_dump(), **upd}).resolved()

    data = _as_sequence(samples)
    device = torch.device(cfg.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise TrainingDataError("device 'cuda' requested but CUDA is not available")
    n = len(data)
    steps_per_epoch = n // cfg.batch_size
    if steps_per_epoch == 0:
        raise TrainingDataError(f"{n} samples are fewer than one batch of {cfg.batch_size}")
    total = cfg.max_steps if cfg.max_steps is not None else (cfg.epochs or 1) * steps_per_epoch

    torch.manual_seed(cfg.seed)
    net = RefineNet(refine_config(cfg.preset)).to(device)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, betas=(cfg.beta1, cfg.beta2), eps=cfg.adam_eps)
    np_rng = np.random.default_rng([cfg.seed, 0, 13])
    step = 0
    if ckpt is not None:
        load_weights(net, ckpt["model"])
        net.to(device)
        try:
            opt.load_state_dict(ckpt["optimizer"])
        except (ValueError, KeyError, RuntimeError) as exc:
            raise CheckpointError(None, f"optimizer state does not fit: {exc}") from None
        step = int(ckpt["step"])
        states = ckpt.get("rng") or []
        if states:
            np_rng.bit_generator.state = states[0]["numpy"]
    if out is not None:
        _write_config(out, cfg, kind="lidpm-train-refine")

    result = RefineTrainResult(steps=step, config=cfg)
    net.train()
    ck_path = out / "checkpoints" / "last.pt" if out is not None else None
    while step < total:
        epoch, pos = divmod(step, steps_per_epoch)
        order = epoch_order(cfg.seed, epoch, n)
        idx = order[pos * cfg.batch_size:(pos + 1) * cfg.batch_size]
        t0 = time.perf_counter()
        pairs = [prepare_refine_sample(data[int(i)], int(i), np_rng, cfg) for i in idx]
        x = torch.from_numpy(np.stack([p[0] for p in pairs])).to(device)
        target = torch.from_numpy(np.stack([p[1] for p in pairs])).to(device)
        refined = net(x)
        loss = chamfer_distance(refined, target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        loss_v = float(loss.detach())
        if not math.isfinite(loss_v):
            raise TrainingDataError(f"step {step}: the loss is {loss_v} (diverged)")
        result.losses.append(loss_v)
        result.steps = step
        preview = None
        if cfg.preview_every and step % cfg.preview_every == 0:
            preview = {"input": x[0].cpu().numpy(), "refined": refined[0].detach().cpu().numpy(),
                       "target": target[0].cpu().numpy()}
        if ck_path is not None and (step % cfg.checkpoint_every == 0 or step == total):
            payload = {
                "format": FORMAT, "version": VERSION, "task": TASK,
                "config": cfg.model_dump(mode="json"), "net_config": net.config.model_dump(mode="json"),
                "model": net.state_dict(), "optimizer": opt.state_dict(), "scaler": {},
                "step": step, "epoch": step // steps_per_epoch, "world_size": 1,
                "rng": [{"numpy": np_rng.bit_generator.state}],
            }
            save_checkpoint(ck_path, payload)
            if cfg.keep_checkpoints:
                save_checkpoint(ck_path.with_name(f"step_{step:07d}.pt"), payload)
            result.checkpoint = ck_path
        if callback is not None:
            callback(RefineProgress(step=step, total_steps=total, epoch=epoch, loss=loss_v,
                                    lr=opt.param_groups[0]["lr"], seconds=time.perf_counter() - t0,
                                    preview=preview))
    return result
