"""Diffusion training of :class:`~lidpm_model.network.LiDPMNet` on (scan, ground truth) pairs.

``train(config, samples, out_dir)`` runs the loop over any sequence of ``(scan (M, 3), gt (N, 3))`` numpy pairs
(the store's ``sample`` stage gives scan (18000, 3) and gt (180000, 3)); other iterables are read into a list.

* Each sample: ``gt`` to ``n_points`` and ``scan`` to ``n_cond`` points (a random subset without replacement,
  or random tiling when there are fewer), then LiDiff's augmentations applied jointly to both (reference.md
  §2.5): yaw U[0, 2π), small rotations clip(0.06·N(0, 1), ±0.18) rad about x, y, z (R = Rz·Ry·Rx), a scale
  U[0.95, 1.05], y flipped with p = 0.5. The paper trains on all 180 000 / 18 000 points; the ``tiny`` preset
  defaults to 20 000 / 2 000 so CPU steps stay around a second.
* Loss: :func:`lidpm_model.diffusion.diffusion_loss` (``lidpm`` or ``lidiff`` formulation).
* Adam with LiDPM's batch-size scaling (Malladi et al. SDE rule, reference.md §8.3): with
  m = world_size · batch_size / 2, lr = lr·sqrt(m), betas = (1 − m(1 − β1), 1 − m(1 − β2)), eps = eps/sqrt(m)
  (m = 4 for the paper's 4 GPUs × 2 gives 2e-4, (0.6, 0.996), 5e-9). ``batch_scaling=False`` uses the values
  as given. No learning-rate schedule (LiDPM); LiDiff's halving every 5 epochs is not reproduced.
* AMP (autocast, bfloat16 by default, float16 with a GradScaler) on CUDA only.
* Exact resume: the epoch order is a function of (seed, epoch), the augmentation/subsampling numpy generator
  and the torch generator (t, ε, condition dropout) are saved per rank; a resumed run gives the same next loss
  as an uninterrupted one (same world size and device).
* DDP when ``WORLD_SIZE`` > 1 (``torchrun``): ``init_process_group`` with nccl on CUDA, gloo on CPU; each rank
  takes its slice of every global batch; rank 0 writes checkpoints.

Progress goes to ``callback(TrainProgress)`` after every step; nothing here prints.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, model_validator

from .checkpoint import load_checkpoint, load_weights, save_checkpoint
from .diffusion import BETA_END, BETA_START, T_STEPS, Formulation, Schedule, diffusion_loss, predicted_x0
from .errors import CheckpointError, TrainingDataError
from .network import LiDPMNet, PresetName, net_config

PRESET_DEFAULTS: dict[str, dict[str, int]] = {
    "paper": {"batch_size": 2, "n_points": 180_000, "n_cond": 18_000},
    "tiny": {"batch_size": 1, "n_points": 20_000, "n_cond": 2_000},
}
# fields a resumed run may change; everything else comes from the checkpoint
RUN_CONTROL = ("epochs", "max_steps", "checkpoint_every", "preview_every", "device", "keep_checkpoints")


class TrainConfig(BaseModel):
    """Training settings (saved in every checkpoint and as ``config.yaml`` in the run folder)."""

    model_config = ConfigDict(extra="forbid")

    preset: PresetName = "tiny"
    """Network preset: ``paper`` (32.7 M parameters) or ``tiny`` (channel multiplier 0.25)."""
    formulation: Formulation = "lidpm"
    """``lidpm`` (DDPM, condition scaled by sqrt(ᾱ_t)) or ``lidiff`` (local noise + regularizer)."""
    epochs: int | None = None
    """Passes over the samples; with neither ``epochs`` nor ``max_steps``, one epoch."""
    max_steps: int | None = None
    """Optimizer steps in total (overrides ``epochs``)."""
    batch_size: int | None = None
    """Samples per step and process (default: paper 2, tiny 1)."""
    n_points: int | None = None
    """Ground-truth points per sample given to the network (default: paper 180000, tiny 20000)."""
    n_cond: int | None = None
    """Condition (scan) points per sample (default: paper 18000, tiny 2000)."""
    lr: float = 1e-4
    """Base learning rate (before the batch-size scaling)."""
    beta1: float = 0.9
    beta2: float = 0.999
    adam_eps: float = 1e-8
    batch_scaling: bool = True
    """Apply LiDPM's batch-size scaling rule to lr, betas and eps."""
    uncond_prob: float = 0.1
    """Probability that a batch is trained with the all-zero condition."""
    scale_condition: bool | None = None
    """Scale the condition by sqrt(ᾱ_t) (default: True for lidpm, False for lidiff)."""
    reg_weight: float = 5.0
    """Weight of LiDiff's ε̂ mean/std regularizer (lidiff only)."""
    beta_start: float = BETA_START
    beta_end: float = BETA_END
    t_steps: int = T_STEPS
    t_max: int | None = None
    """Train on t < t_max only (None: every step, the paper). Completion starts at t0 = 300, so a small CPU
    budget spent on t < 300 trains the only steps the sampler uses; such a model cannot generate from noise."""
    init_from: str | None = None
    """Start from the weights of this checkpoint (any lidpm checkpoint of the same preset, the bundled one
    included) with a fresh optimizer at step 0: fine-tuning, unlike ``resume``."""
    augment: bool = True
    perturb_sigma: float = 0.06
    perturb_clip: float = 0.18
    scale_low: float = 0.95
    scale_high: float = 1.05
    flip_prob: float = 0.5
    seed: int = 42
    device: str = "cpu"
    amp: bool = True
    """Mixed precision on CUDA (ignored on CPU)."""
    amp_dtype: Literal["bfloat16", "float16"] = "bfloat16"
    checkpoint_every: int = 500
    """Steps between checkpoints (one is always written at the end)."""
    keep_checkpoints: bool = False
    """Keep ``step_NNNNNNN.pt`` files besides ``last.pt``."""
    preview_every: int = 0
    """Steps between previews (x_t and the implied x̂_0 of sample 0) in the progress callback; 0 = never."""

    @model_validator(mode="after")
    def _check(self) -> TrainConfig:
        if self.epochs is not None and self.max_steps is not None:
            raise ValueError("give epochs or max_steps, not both")
        for name in ("epochs", "max_steps", "batch_size", "n_points", "n_cond", "t_max"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ValueError(f"{name} must be at least 1, got {v}")
        if not 0.0 <= self.uncond_prob <= 1.0:
            raise ValueError("uncond_prob must be in [0, 1]")
        if self.checkpoint_every < 1:
            raise ValueError("checkpoint_every must be at least 1")
        return self

    def resolved(self) -> TrainConfig:
        """A copy with the preset's defaults filled in (batch size, point counts, condition scaling)."""
        upd = {k: v for k, v in PRESET_DEFAULTS[self.preset].items() if getattr(self, k) is None}
        if self.scale_condition is None:
            upd["scale_condition"] = self.formulation == "lidpm"
        return self.model_copy(update=upd)

    @property
    def schedule(self) -> Schedule:
        return Schedule(self.beta_start, self.beta_end, self.t_steps)


def adam_hyperparameters(lr: float, beta1: float, beta2: float, eps: float, effective_batch: int,
                         scaling: bool = True) -> dict:
    """LiDPM's Adam settings for ``effective_batch`` = world size × per-process batch (see module doc)."""
    m = effective_batch / 2 if scaling else 1.0
    b1, b2 = 1.0 - m * (1.0 - beta1), 1.0 - m * (1.0 - beta2)
    if not (0.0 <= b1 < 1.0 and 0.0 <= b2 < 1.0):
        raise ValueError(f"effective batch {effective_batch} gives Adam betas ({b1:.3f}, {b2:.4f}) outside "
                         "[0, 1); use a smaller batch or batch_scaling=False")
    return {"lr": lr * math.sqrt(m), "betas": (b1, b2), "eps": eps / math.sqrt(m)}


# ----------------------------------------------------------------------------------------------- data
def _rotation_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def augment(points: np.ndarray, rng: np.random.Generator, cfg: TrainConfig) -> np.ndarray:
    """LiDiff's training augmentation of one cloud (apply to gt and scan stacked, so they move together)."""
    pc = points.astype(np.float64)
    pc = pc @ _rotation_z(rng.uniform() * 2 * np.pi)
    ax, ay, az = np.clip(cfg.perturb_sigma * rng.standard_normal(3), -cfg.perturb_clip, cfg.perturb_clip)
    rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    pc = pc @ (_rotation_z(az) @ ry @ rx)
    pc = pc * rng.uniform(cfg.scale_low, cfg.scale_high)
    if rng.random() < cfg.flip_prob:
        pc[:, 1] = -pc[:, 1]
    return pc.astype(np.float32)


def resize(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Exactly ``n`` points: a random subset without replacement, or random tiling (LiDiff's GT sampling)."""
    m = len(points)
    if m == n:
        return points
    if m > n:
        return points[np.sort(rng.choice(m, size=n, replace=False))]
    perm = rng.permutation(m)
    reps = int(math.ceil(n / m))
    return points[np.tile(perm, reps)[:n]]


def _check_sample(i: int, sample) -> tuple[np.ndarray, np.ndarray]:
    try:
        scan, gt = sample
    except (TypeError, ValueError):
        raise TrainingDataError(f"sample {i}: expected a (scan, gt) pair") from None
    out = []
    for name, a in (("scan", scan), ("gt", gt)):
        a = np.asarray(a)
        if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0 or not np.issubdtype(a.dtype, np.floating):
            raise TrainingDataError(f"sample {i}: {name} must be a non-empty float (N, 3) array, "
                                    f"got {a.dtype} {a.shape}")
        if not np.isfinite(a).all():
            raise TrainingDataError(f"sample {i}: {name} has NaN or infinite coordinates")
        out.append(a)
    return out[0], out[1]


def prepare_sample(sample, i: int, rng: np.random.Generator, cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """(scan (n_cond, 3), gt (n_points, 3)) float32 after resizing and augmentation."""
    scan, gt = _check_sample(i, sample)
    gt = resize(gt, cfg.n_points, rng)
    scan = resize(scan, cfg.n_cond, rng)
    if cfg.augment:
        both = augment(np.concatenate([gt, scan]), rng, cfg)
        gt, scan = both[: len(gt)], both[len(gt):]
    return scan.astype(np.float32), gt.astype(np.float32)


def epoch_order(seed: int, epoch: int, n: int) -> np.ndarray:
    """Sample order of ``epoch`` (a pure function of seed and epoch, so resuming needs no saved order)."""
    return np.random.default_rng([seed, epoch, 7]).permutation(n)


# ----------------------------------------------------------------------------------------------- loop
@dataclass
class TrainProgress:
    step: int
    total_steps: int
    epoch: int
    loss: float
    mse: float
    reg: float | None
    t: list[int]
    conditioned: bool
    lr: float
    seconds: float
    preview: dict | None = None
    """Every ``preview_every`` steps: numpy ``x_t``, ``x0_hat``, ``gt``, ``scan`` of sample 0 and its ``t``."""


@dataclass
class TrainResult:
    steps: int
    losses: list[float] = field(default_factory=list)
    checkpoint: Path | None = None
    config: TrainConfig | None = None


@dataclass
class _Dist:
    world: int = 1
    rank: int = 0
    local_rank: int = 0
    initialized_here: bool = False


def _dist_setup(device: torch.device) -> tuple[_Dist, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist(), device
    import torch.distributed as dist

    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    here = False
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        here = True
    return _Dist(dist.get_world_size(), dist.get_rank(), local_rank, here), device


def _rng_state(np_rng: np.random.Generator, gen: torch.Generator) -> dict:
    return {"torch": gen.get_state(), "numpy": np_rng.bit_generator.state}


def _gather_rng(state: dict, d: _Dist) -> list[dict]:
    if d.world == 1:
        return [state]
    import torch.distributed as dist

    out: list = [None] * d.world
    dist.all_gather_object(out, state)
    return out


def _run_dir_checkpoint(out_dir: Path) -> Path:
    return out_dir / "checkpoints" / "last.pt"


def _as_sequence(samples) -> Sequence:
    if isinstance(samples, Sequence) or (hasattr(samples, "__len__") and hasattr(samples, "__getitem__")):
        return samples
    if isinstance(samples, Iterable):
        return list(samples)
    raise TrainingDataError(f"training samples must be a sequence of (scan, gt) pairs, got {type(samples).__name__}")


def _write_config(out_dir: Path, cfg: BaseModel, kind: str = "lidpm-train") -> None:
    import yaml

    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / f".config.yaml.tmp{os.getpid()}"
    tmp.write_text(yaml.safe_dump({"kind": kind, **cfg.model_dump(mode="json")}, sort_keys=False))
    os.replace(tmp, out_dir / "config.yaml")


def train(
    config: TrainConfig,
    samples: Sequence | Iterable,
    out_dir: str | Path | None = None,
    resume: bool | str | Path = False,
    callback: Callable[[TrainProgress], None] | None = None,
) -> TrainResult:
    """Train a network; checkpoints go to ``out_dir/checkpoints/last.pt`` (none when ``out_dir`` is None).

    ``resume=True`` continues from ``out_dir/checkpoints/last.pt``; a path resumes from that file. The
    checkpoint's settings are used, except the run-control fields (epochs, max_steps, device, ...) of
    ``config``; a checkpoint of another preset or formulation raises :class:`CheckpointError`.
    """
    out = Path(out_dir) if out_dir is not None else None
    cfg = config.resolved()
    ckpt = None
    if resume:
        ck_path = Path(resume) if not isinstance(resume, bool) else (
            _run_dir_checkpoint(out) if out is not None else None)
        if ck_path is None:
            raise CheckpointError(None, "resume needs a run folder or a checkpoint path")
        explicit = config.model_fields_set
        ckpt = load_checkpoint(ck_path, preset=cfg.preset if "preset" in explicit else None)
        try:
            saved = TrainConfig(**ckpt["config"])
        except ValueError as exc:
            raise CheckpointError(ck_path, f"bad training config in checkpoint: {exc}") from None
        if "formulation" in explicit and saved.formulation != config.formulation:
            raise CheckpointError(ck_path, f"checkpoint was trained with formulation {saved.formulation!r}, "
                                           f"not {config.formulation!r}")
        upd = {k: getattr(config, k) for k in RUN_CONTROL if k in explicit and k not in ("epochs", "max_steps")}
        if config.epochs is not None or config.max_steps is not None:
            upd.update(epochs=config.epochs, max_steps=config.max_steps)
        cfg = TrainConfig(**{**saved.model_dump(), **upd}).resolved()

    data = _as_sequence(samples)
    device = torch.device(cfg.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise TrainingDataError("device 'cuda' requested but CUDA is not available")
    dist_info, device = _dist_setup(device)
    try:
        return _train_loop(cfg, data, out, ckpt, callback, device, dist_info)
    finally:
        if dist_info.initialized_here:
            import torch.distributed as dist

            dist.destroy_process_group()


def _train_loop(cfg, data, out, ckpt, callback, device, d: _Dist) -> TrainResult:
    n = len(data)
    global_batch = cfg.batch_size * d.world
    steps_per_epoch = n // global_batch
    if steps_per_epoch == 0:
        raise TrainingDataError(f"{n} samples are fewer than one batch of {global_batch} "
                                f"({d.world} process(es) x {cfg.batch_size})")
    total = cfg.max_steps if cfg.max_steps is not None else (cfg.epochs or 1) * steps_per_epoch

    torch.manual_seed(cfg.seed)
    net = LiDPMNet(net_config(cfg.preset)).to(device)
    hp = adam_hyperparameters(cfg.lr, cfg.beta1, cfg.beta2, cfg.adam_eps, global_batch, cfg.batch_scaling)
    opt = torch.optim.Adam(net.parameters(), **hp)
    use_amp = cfg.amp and device.type == "cuda"
    amp_dtype = torch.bfloat16 if cfg.amp_dtype == "bfloat16" else torch.float16
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp and amp_dtype == torch.float16)
    np_rng = np.random.default_rng([cfg.seed, d.rank, 11])
    gen = torch.Generator(device=device).manual_seed(cfg.seed * 1009 + d.rank)
    step = 0
    if ckpt is not None:
        load_weights(net, ckpt["model"])
        net.to(device)
        try:
            opt.load_state_dict(ckpt["optimizer"])
            if ckpt.get("scaler"):
                scaler.load_state_dict(ckpt["scaler"])
        except (ValueError, KeyError, RuntimeError) as exc:
            raise CheckpointError(None, f"optimizer state does not fit: {exc}") from None
        step = int(ckpt["step"])
        states = ckpt.get("rng") or []
        if d.rank < len(states) and int(ckpt.get("world_size", 1)) == d.world:
            np_rng.bit_generator.state = states[d.rank]["numpy"]
            gen.set_state(states[d.rank]["torch"])
        else:  # another world size: deterministic, but not the uninterrupted run's stream
            np_rng = np.random.default_rng([cfg.seed, d.rank, step])
            gen.manual_seed(cfg.seed * 1009 + d.rank + 7919 * step)
    elif cfg.init_from is not None:
        load_weights(net, load_checkpoint(cfg.init_from, preset=cfg.preset)["model"], cfg.init_from)
        net.to(device)
    if out is not None and d.rank == 0:
        _write_config(out, cfg)

    model = net
    if d.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        model = DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None)

    result = TrainResult(steps=step, config=cfg)
    schedule = cfg.schedule
    net.train()
    ck_path = _run_dir_checkpoint(out) if out is not None else None
    while step < total:
        epoch, pos = divmod(step, steps_per_epoch)
        order = epoch_order(cfg.seed, epoch, n)
        start = pos * global_batch + d.rank * cfg.batch_size
        idx = order[start:start + cfg.batch_size]
        t0 = time.perf_counter()
        pairs = [prepare_sample(data[int(i)], int(i), np_rng, cfg) for i in idx]
        scan = torch.from_numpy(np.stack([p[0] for p in pairs])).to(device)
        gt = torch.from_numpy(np.stack([p[1] for p in pairs])).to(device)
        with torch.autocast(device.type, dtype=amp_dtype, enabled=use_amp):
            terms = diffusion_loss(model, gt, scan, cfg.formulation, schedule, cfg.uncond_prob,
                                   cfg.scale_condition, cfg.reg_weight, generator=gen, t_max=cfg.t_max)
        opt.zero_grad(set_to_none=True)
        scaler.scale(terms.loss).backward()
        scaler.step(opt)
        scaler.update()
        step += 1
        loss = terms.loss.detach()
        if d.world > 1:
            import torch.distributed as dist

            dist.all_reduce(loss)
            loss = loss / d.world
        loss_v = float(loss)
        result.losses.append(loss_v)
        result.steps = step
        preview = None
        if cfg.preview_every and step % cfg.preview_every == 0:
            with torch.no_grad():
                x0 = predicted_x0(terms.x_t[:1].float(), terms.eps_hat[:1].float(), terms.t[:1], schedule,
                                  cfg.formulation)
            preview = {"x_t": terms.x_t[0].float().cpu().numpy(), "x0_hat": x0[0].cpu().numpy(),
                       "gt": gt[0].cpu().numpy(), "scan": scan[0].cpu().numpy(), "t": int(terms.t[0])}
        if ck_path is not None and (step % cfg.checkpoint_every == 0 or step == total):
            states = _gather_rng(_rng_state(np_rng, gen), d)
            if d.rank == 0:
                payload = {
                    "format": "lidpm-train-checkpoint", "version": 1,
                    "config": cfg.model_dump(mode="json"), "net_config": net.config.model_dump(mode="json"),
                    "model": net.state_dict(), "optimizer": opt.state_dict(),
                    "scaler": scaler.state_dict() if scaler.is_enabled() else {},
                    "step": step, "epoch": step // steps_per_epoch, "world_size": d.world, "rng": states,
                }
                save_checkpoint(ck_path, payload)
                if cfg.keep_checkpoints:
                    save_checkpoint(ck_path.with_name(f"step_{step:07d}.pt"), payload)
                result.checkpoint = ck_path
        if callback is not None and d.rank == 0:
            callback(TrainProgress(step=step, total_steps=total, epoch=epoch, loss=loss_v,
                                   mse=float(terms.mse.detach()),
                                   reg=None if terms.reg is None else float(terms.reg.detach()),
                                   t=terms.t.tolist(), conditioned=terms.conditioned,
                                   lr=opt.param_groups[0]["lr"], seconds=time.perf_counter() - t0,
                                   preview=preview))
    return result
