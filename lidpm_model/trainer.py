"""The one training loop; what is trained is a :class:`Task` (the diffusion network, the refinement network, the
one-pass completer).

``Task.train(config, samples, out_dir, resume, callback)`` runs the loop over any sequence of ``(scan, gt)``
numpy pairs (other iterables are read into a list); the task says how a sample becomes tensors, what the loss
is, which network and optimizer settings it uses and what a preview shows. The loop does the rest, the same for
every task:

* seeding: ``torch.manual_seed(seed)`` before the network is built; per rank a numpy generator (augmentation,
  subsampling; stream ``Task.rng_stream``) and a torch generator (the task's draws: t, ε, condition dropout);
* the epoch order is a function of (seed, epoch); each rank takes its slice of every global batch;
* AMP (autocast, bfloat16 by default, float16 with a GradScaler) on CUDA when the config's ``amp`` says so;
* DDP when ``WORLD_SIZE`` > 1 (``torchrun``): ``init_process_group`` with nccl on CUDA, gloo on CPU; the loss is
  all-reduced; rank 0 writes checkpoints and calls the callback;
* a non-finite loss stops the run (:class:`TrainingDataError`) before anything is written for that step;
* checkpoints (:mod:`lidpm_model.checkpoint_format`) every ``checkpoint_every`` steps and at the end, atomically,
  to ``out_dir/checkpoints/last.pt``, with the optimizer, the GradScaler and every rank's generator states;
* exact resume: a resumed run gives the same next loss as an uninterrupted one (same world size and device);
  ``init_from`` starts from a checkpoint's weights with a fresh optimizer at step 0.

Progress goes to ``callback(TrainProgress)`` after every step; nothing here prints.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel
from torch import nn

from .checkpoint import load_checkpoint, load_weights
from .checkpoint_format import FORMAT, VERSION, save_checkpoint
from .configs import RUN_CONTROL, LoopConfig
from .errors import CheckpointError, TrainingDataError
from .samples import as_sequence, epoch_order


@dataclass
class TrainProgress:
    step: int
    total_steps: int
    epoch: int
    loss: float
    lr: float
    seconds: float
    task: str = "diffusion"
    mse: float | None = None
    """Diffusion: MSE(ε̂, ε) (the loss without LiDiff's regularizer)."""
    reg: float | None = None
    t: list[int] | None = None
    conditioned: bool | None = None
    preview: dict | None = None
    """Every ``preview_every`` steps, numpy clouds of sample 0: diffusion ``x_t``, ``x0_hat``, ``gt``, ``scan``
    and its ``t``; refinement ``input``, ``refined``, ``target``."""


@dataclass
class TrainResult:
    steps: int
    losses: list[float] = field(default_factory=list)
    checkpoint: Path | None = None
    config: LoopConfig | None = None


@dataclass
class StepOutput:
    """What a task's forward gives the loop: the loss to minimize, the scalars for :class:`TrainProgress`
    and what :meth:`Task.preview` needs."""

    loss: torch.Tensor
    report: dict = field(default_factory=dict)
    state: object = None


class Task:
    """A kind of network to train (subclasses: :class:`lidpm_model.training.DiffusionTask`,
    :class:`lidpm_model.refine_training.RefineTask`)."""

    name: str = ""
    """The checkpoint's ``task`` (``diffusion``, ``refine`` or ``onepass``)."""
    config_type: type[LoopConfig] = LoopConfig
    config_kind: str = ""
    """``kind`` of the run folder's ``config.yaml``."""
    label: str = "training config"
    """What the config is called in errors."""
    rng_stream: int = 0
    """Stream of the per-rank numpy generator ``default_rng([seed, rank, rng_stream])``."""
    init_tasks: tuple[str, ...] = ()
    """Checkpoint tasks ``init_from`` accepts (default: this task's own; the one-pass completer also starts from
    a diffusion checkpoint: the same network)."""

    def check_resume(self, saved: LoopConfig, given: LoopConfig, path: Path) -> None:
        """Refuse to resume ``saved`` with an incompatible explicit setting of ``given``."""

    def build(self, cfg: LoopConfig) -> nn.Module:
        raise NotImplementedError

    def adam(self, cfg: LoopConfig, global_batch: int) -> dict:
        """Adam's keyword arguments (lr, betas, eps) for ``global_batch`` samples per step over all ranks."""
        return {"lr": cfg.lr, "betas": (cfg.beta1, cfg.beta2), "eps": cfg.adam_eps}

    def prepare(self, sample, i: int, rng: np.random.Generator, cfg: LoopConfig) -> tuple[np.ndarray, ...]:
        """The arrays of sample ``i`` (each stacked over the batch into one tensor)."""
        raise NotImplementedError

    def forward(self, model: nn.Module, batch: list[torch.Tensor], gen: torch.Generator, cfg: LoopConfig
                ) -> StepOutput:
        raise NotImplementedError

    def preview(self, batch: list[torch.Tensor], out: StepOutput, cfg: LoopConfig) -> dict:
        raise NotImplementedError

    def train(self, config: LoopConfig, samples: Sequence | Iterable, out_dir: str | Path | None = None,
              resume: bool | str | Path = False, callback: Callable[[TrainProgress], None] | None = None
              ) -> TrainResult:
        """Train; checkpoints go to ``out_dir/checkpoints/last.pt`` (none when ``out_dir`` is None).

        ``resume=True`` continues from ``out_dir/checkpoints/last.pt``; a path resumes from that file. The
        checkpoint's settings are used, except the run-control fields (epochs, max_steps, device, ...) of
        ``config``; a checkpoint of another task or (given explicitly) preset raises :class:`CheckpointError`.
        """
        if not isinstance(config, self.config_type):
            raise TypeError(f"the {self.name} task trains with a {self.config_type.__name__}, "
                            f"not a {type(config).__name__}")
        out = Path(out_dir) if out_dir is not None else None
        cfg, ckpt = self._resumed(config, out, resume) if resume else (config.resolved(), None)
        data = as_sequence(samples)
        device = torch.device(cfg.device)
        if device.type == "cuda" and not torch.cuda.is_available():
            raise TrainingDataError("device 'cuda' requested but CUDA is not available")
        dist_info, device = _dist_setup(device)
        try:
            return _Loop(self, cfg, data, out, device, dist_info).run(ckpt, callback)
        finally:
            if dist_info.initialized_here:
                import torch.distributed as dist

                dist.destroy_process_group()

    def _resumed(self, config: LoopConfig, out: Path | None, resume: bool | str | Path) -> tuple[LoopConfig, dict]:
        ck_path = Path(resume) if not isinstance(resume, bool) else (
            run_checkpoint(out) if out is not None else None)
        if ck_path is None:
            raise CheckpointError(None, "resume needs a run folder or a checkpoint path")
        explicit = config.model_fields_set
        preset = config.resolved().preset if "preset" in explicit else None
        ckpt = load_checkpoint(ck_path, preset=preset, task=self.name)
        try:
            saved = self.config_type(**ckpt["config"])
        except ValueError as exc:
            raise CheckpointError(ck_path, f"bad {self.label} in checkpoint: {exc}") from None
        self.check_resume(saved, config, ck_path)
        upd = {k: getattr(config, k) for k in RUN_CONTROL if k in explicit and k not in ("epochs", "max_steps")}
        if config.epochs is not None or config.max_steps is not None:
            upd.update(epochs=config.epochs, max_steps=config.max_steps)
        return self.config_type(**{**saved.model_dump(), **upd}).resolved(), ckpt


def run_checkpoint(out_dir: Path) -> Path:
    """Where a run folder's checkpoint is."""
    return out_dir / "checkpoints" / "last.pt"


def write_config(out_dir: Path, cfg: BaseModel, kind: str) -> None:
    """``out_dir/config.yaml``: ``kind`` and the config (written atomically)."""
    import yaml

    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / f".config.yaml.tmp{os.getpid()}"
    tmp.write_text(yaml.safe_dump({"kind": kind, **cfg.model_dump(mode="json")}, sort_keys=False))
    os.replace(tmp, out_dir / "config.yaml")


# ----------------------------------------------------------------------------------------------- processes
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


def _gather_rng(state: dict, d: _Dist) -> list[dict]:
    if d.world == 1:
        return [state]
    import torch.distributed as dist

    out: list = [None] * d.world
    dist.all_gather_object(out, state)
    return out


# ----------------------------------------------------------------------------------------------- the loop
class _Loop:
    """One run of a task: the network, optimizer, scaler and generators, and the step loop."""

    def __init__(self, task: Task, cfg: LoopConfig, data: Sequence, out: Path | None, device: torch.device,
                 d: _Dist):
        self.task, self.cfg, self.data, self.out, self.device, self.d = task, cfg, data, out, device, d
        n = len(data)
        self.global_batch = cfg.batch_size * d.world
        self.steps_per_epoch = n // self.global_batch
        if self.steps_per_epoch == 0:
            raise TrainingDataError(f"{n} samples are fewer than one batch of {self.global_batch} "
                                    f"({d.world} process(es) x {cfg.batch_size})")
        self.total = cfg.max_steps if cfg.max_steps is not None else (cfg.epochs or 1) * self.steps_per_epoch
        torch.manual_seed(cfg.seed)
        self.net = task.build(cfg).to(device)
        self.opt = torch.optim.Adam(self.net.parameters(), **task.adam(cfg, self.global_batch))
        self.use_amp = cfg.amp and device.type == "cuda"
        self.amp_dtype = torch.bfloat16 if cfg.amp_dtype == "bfloat16" else torch.float16
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp and self.amp_dtype == torch.float16)
        self.np_rng = np.random.default_rng([cfg.seed, d.rank, task.rng_stream])
        self.gen = torch.Generator(device=device).manual_seed(cfg.seed * 1009 + d.rank)

    def restore(self, ckpt: dict) -> int:
        """Weights, optimizer, scaler and generators of a resumed run; its step."""
        cfg, d = self.cfg, self.d
        load_weights(self.net, ckpt["model"])
        self.net.to(self.device)
        try:
            self.opt.load_state_dict(ckpt["optimizer"])
            if ckpt.get("scaler"):
                self.scaler.load_state_dict(ckpt["scaler"])
        except (ValueError, KeyError, RuntimeError) as exc:
            raise CheckpointError(None, f"optimizer state does not fit: {exc}") from None
        step = int(ckpt["step"])
        states = ckpt.get("rng") or []
        if d.rank < len(states) and int(ckpt.get("world_size", 1)) == d.world:
            self.np_rng.bit_generator.state = states[d.rank]["numpy"]
            if "torch" in states[d.rank]:  # refinement checkpoints of before the one loop saved numpy only
                self.gen.set_state(states[d.rank]["torch"])
        else:  # another world size: deterministic, but not the uninterrupted run's stream
            self.np_rng = np.random.default_rng([cfg.seed, d.rank, step])
            self.gen.manual_seed(cfg.seed * 1009 + d.rank + 7919 * step)
        return step

    def payload(self, step: int, states: list[dict]) -> dict:
        head: dict = {"format": FORMAT, "version": VERSION}
        if self.task.name != "diffusion":
            head["task"] = self.task.name
        return {
            **head, "config": self.cfg.model_dump(mode="json"),
            "net_config": self.net.config.model_dump(mode="json"),
            "model": self.net.state_dict(), "optimizer": self.opt.state_dict(),
            "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else {},
            "step": step, "epoch": step // self.steps_per_epoch, "world_size": self.d.world, "rng": states,
        }

    def run(self, ckpt: dict | None, callback: Callable[[TrainProgress], None] | None) -> TrainResult:
        task, cfg, d, device = self.task, self.cfg, self.d, self.device
        step = 0
        if ckpt is not None:
            step = self.restore(ckpt)
        elif cfg.init_from is not None:
            init = load_checkpoint(cfg.init_from, preset=cfg.preset, task=task.init_tasks or task.name)
            load_weights(self.net, init["model"], cfg.init_from)
            self.net.to(device)
        if self.out is not None and d.rank == 0:
            write_config(self.out, cfg, task.config_kind)
        model = self.net
        if d.world > 1:
            from torch.nn.parallel import DistributedDataParallel

            model = DistributedDataParallel(self.net, device_ids=[device.index] if device.type == "cuda" else None)

        result = TrainResult(steps=step, config=cfg)
        self.net.train()
        ck_path = run_checkpoint(self.out) if self.out is not None else None
        n = len(self.data)
        while step < self.total:
            epoch, pos = divmod(step, self.steps_per_epoch)
            order = epoch_order(cfg.seed, epoch, n)
            start = pos * self.global_batch + d.rank * cfg.batch_size
            t0 = time.perf_counter()
            arrays = [task.prepare(self.data[int(i)], int(i), self.np_rng, cfg)
                      for i in order[start:start + cfg.batch_size]]
            batch = [torch.from_numpy(np.stack(column)).to(device) for column in zip(*arrays, strict=True)]
            with torch.autocast(device.type, dtype=self.amp_dtype, enabled=self.use_amp):
                out = task.forward(model, batch, self.gen, cfg)
            self.opt.zero_grad(set_to_none=True)
            self.scaler.scale(out.loss).backward()
            self.scaler.step(self.opt)
            self.scaler.update()
            step += 1
            loss = out.loss.detach()
            if d.world > 1:
                import torch.distributed as dist

                dist.all_reduce(loss)
                loss = loss / d.world
            loss_v = float(loss)
            if not math.isfinite(loss_v):
                raise TrainingDataError(f"step {step}: the loss is {loss_v} (diverged)")
            result.losses.append(loss_v)
            result.steps = step
            preview = None
            if cfg.preview_every and step % cfg.preview_every == 0:
                with torch.no_grad():
                    preview = task.preview(batch, out, cfg)
            if ck_path is not None and (step % cfg.checkpoint_every == 0 or step == self.total):
                states = _gather_rng({"torch": self.gen.get_state(), "numpy": self.np_rng.bit_generator.state}, d)
                if d.rank == 0:
                    payload = self.payload(step, states)
                    save_checkpoint(ck_path, payload)
                    if cfg.keep_checkpoints:
                        save_checkpoint(ck_path.with_name(f"step_{step:07d}.pt"), payload)
                    result.checkpoint = ck_path
            if callback is not None and d.rank == 0:
                callback(TrainProgress(step=step, total_steps=self.total, epoch=epoch, loss=loss_v,
                                       lr=self.opt.param_groups[0]["lr"], seconds=time.perf_counter() - t0,
                                       task=task.name, preview=preview, **out.report))
        return result
