"""A trained model loaded once per process: :class:`CompletionModel` (network, card, refiner) and its sampling.

``load_model(path, device, refine=None)`` (or ``CompletionModel.from_pretrained``) reads a checkpoint of any kind
(:func:`lidpm_model.checkpoint.read_checkpoint`: a training run's ``last.pt``, an imported one, an official
``.ckpt``) once per process and keeps it: a second call with the same file and device returns the same object,
so a dask worker process loads each model once, and the process that plans a run and samples it reads each file
once. A file replaced on disk (another size or modification time) is read again. The card
(:class:`~lidpm_model.card.ModelCard`) is there at once; the network is built on first use, so a process that
only plans (reads budgets and formulation) builds none.

Sampling always runs on the card's training schedule:

* ``lidpm`` models: DPM-Solver++ (``sampler="dpm-solver"``, ``steps``, default 20) or DDPM (``"ddpm"``, t0 steps)
  from the start cloud noised to t0 − 1 (:mod:`lidpm_model.samplers`);
* ``lidiff`` models: LiDiff's loop (50 DPM-Solver++ steps from t = T − 1 on the offsets from the start cloud);
* classifier-free guidance γ: ε = ε_u + γ(ε_c − ε_u) from one batched forward; γ = 1 is the conditional pass
  alone and γ = 0 the unconditional pass alone (one network pass per step, no condition needed).

Unconditional generation from a start cloud (``lidpm-data generate``)::

    model = load_model(path, device)
    model.card.check_start_step(t0)                      # refuses t0 = 1000 for a model trained on t < 300
    x0 = model.sample(x_init, guidance=0.0, t0=t0, generator=[torch.Generator().manual_seed(s) for s in seeds])
    refined = model.refine([x.numpy() for x in x0]) if model.refiner is not None else None
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .card import ModelCard
from .checkpoint import check_checkpoint, network_from_checkpoint, read_checkpoint
from .checkpoint_format import REQUIRED
from .errors import CheckpointError, SamplingError
from .samplers import (
    DEFAULT_SOLVER,
    Generators,
    StepCallback,
    noise_like,
    sample_ddpm,
    sample_dpm_solver,
    sample_lidiff,
)

SAMPLERS = ("dpm-solver", "ddpm")
COMPLETION_TASKS = ("diffusion", "onepass")  # the checkpoint tasks load_model completes with
MAX_REACH = 1e4  # metres: a sample beyond this has diverged (the network only ever saw points within 50 m)


class LoadedNetwork:
    """One checkpoint file read once: its card at once, its network (eval mode, on ``device``) on first use."""

    def __init__(self, ckpt: dict, path: str, device: torch.device):
        self.card = ModelCard.from_checkpoint(ckpt, path)
        self.task = ckpt.get("task", "diffusion")
        self.head = {k: None if k == "model" else ckpt[k] for k in REQUIRED}  # what check_checkpoint reads
        self.path = path
        self.device = device
        self._weights: dict | None = {k: ckpt.get(k) for k in ("task", "net_config", "model")}
        self._net: nn.Module | None = None
        self._lock = threading.Lock()

    @property
    def net(self) -> nn.Module:
        with self._lock:
            if self._net is None:
                self._net = network_from_checkpoint(self._weights, self.path).to(self.device).eval()
                self._weights = None  # the network holds them now
        return self._net


class Refiner:
    """The refinement network of a checkpoint (LiDiff's k× upsampling) with its card."""

    def __init__(self, loaded: LoadedNetwork):
        self.loaded = loaded
        self.card = loaded.card

    @property
    def net(self) -> nn.Module:
        return self.loaded.net

    def __call__(self, clouds: Sequence[np.ndarray]) -> list[np.ndarray]:
        """The k× clouds of ``clouds`` (one batched forward; float32, not post-processed). An empty cloud stays
        empty."""
        net, device = self.net, self.loaded.device
        todo = [k for k, c in enumerate(clouds) if len(c)]
        out = [np.zeros((0, 3), np.float32) for _ in clouds]
        if todo:
            with torch.no_grad():
                refined = net([torch.from_numpy(np.ascontiguousarray(clouds[k], np.float32)).to(device)
                               for k in todo])
            for k, r in zip(todo, refined, strict=True):
                out[k] = np.ascontiguousarray(r.float().cpu().numpy())
        return out


class CompletionModel:
    """A diffusion model ready to sample: ``net`` (:class:`~lidpm_model.network.LiDPMNet`, eval mode on
    ``device``), ``card`` and ``refiner`` (a :class:`Refiner`, or None). Get one with :func:`load_model`."""

    def __init__(self, loaded: LoadedNetwork, refiner: Refiner | None = None):
        self.loaded = loaded
        self.card = loaded.card
        self.refiner = refiner
        self.device = loaded.device
        self.path = loaded.path

    @classmethod
    def from_pretrained(cls, path: str | Path, device: torch.device | str = "cpu",
                        refine: str | Path | None = None) -> CompletionModel:
        """:func:`load_model` (cached per process)."""
        return load_model(path, device, refine)

    @property
    def net(self) -> nn.Module:
        return self.loaded.net

    # ------------------------------------------------------------------ checks before any work
    def check_sampler(self, sampler: str) -> None:
        """Refuse a sampler the model cannot use (LiDiff's weights run LiDiff's DPM-Solver loop only)."""
        if sampler not in SAMPLERS:
            raise CheckpointError(None, f"unknown sampler {sampler!r}; use {' or '.join(SAMPLERS)}")
        if self.card.formulation == "lidiff" and sampler != "dpm-solver":
            raise CheckpointError(self.path, "LiDiff weights sample with LiDiff's DPM-Solver loop only "
                                             "(use --sampler dpm-solver)")

    def steps_for(self, sampler: str, t0: int, steps: int | None = None) -> int:
        """Network calls of a run: DDPM takes t0 steps; DPM-Solver ``steps`` (default: the card's); a one-pass
        completer one."""
        if self.card.kind == "onepass":
            return 1
        if sampler == "ddpm" and self.card.formulation != "lidiff":
            return t0
        return self.card.default_steps if steps is None else steps

    # ------------------------------------------------------------------ sampling
    def predictor(self, cond: torch.Tensor | None, guidance: float, max_reach: float = MAX_REACH
                  ) -> Callable[[torch.Tensor, int], torch.Tensor]:
        """ε̂(x_t, t) for a batch: the condition ``cond [B, M, 3]`` encoded once (not needed for γ = 0), guided
        by γ = ``guidance``. A cloud reaching beyond ``max_reach`` metres (or NaN) raises :class:`SamplingError`."""
        net = self.net
        with torch.no_grad():
            if guidance == 0.0:  # unconditional: the null condition only
                if cond is None:
                    raise ValueError("predictor(None, 0.0) needs the batch size: use sample()")
                feats, scale = net.null_condition(cond.shape[0]), None
            else:
                if cond is None:
                    raise ValueError(f"guidance {guidance:g} needs a condition (only γ = 0 samples without one)")
                feats = net.encode_condition(cond, with_null=guidance != 1.0)
                scale = None if guidance == 1.0 else guidance

        def eps_fn(x: torch.Tensor, t: int) -> torch.Tensor:
            # also NaN: diverged (random or unsuited weights); nothing to voxelize
            _check_reach(x, max_reach, self.path, f"sampling diverged before t = {t}: points reach")
            return net.predict_eps(x, t, feats, guidance=scale)

        return eps_fn

    def sample(self, x_init: torch.Tensor, cond: torch.Tensor | None = None, *, guidance: float = 6.0,
               sampler: str = "dpm-solver", t0: int = 300, steps: int | None = None, solver: str = DEFAULT_SOLVER,
               generator: Generators = None, callback: StepCallback | None = None,
               max_reach: float = MAX_REACH) -> torch.Tensor:
        """Denoise the start clouds ``x_init [B, N, 3]`` (on the model's device) on the card's schedule.

        ``cond [B, M, 3]``: the condition scans (None with ``guidance=0.0``: unconditional generation). LiDPM
        models start from ``x_init`` noised to t0 − 1 (DPM-Solver with ``steps``, default 20, or DDPM's t0
        steps); LiDiff models run LiDiff's loop (``steps``, default 50, from t = T − 1; t0 unused). ``solver``: the
        multistep solver of both (:data:`lidpm_model.samplers.SOLVERS`; default the paper's). ``generator``:
        one per cloud makes each result independent of the batch. ``callback(info)`` after every step (see
        :mod:`lidpm_model.samplers`). :meth:`~lidpm_model.card.ModelCard.check_start_step` is the caller's."""
        if self.card.kind == "onepass":
            return self.complete_once(x_init, cond, generator=generator, callback=callback, max_reach=max_reach)
        self.check_sampler(sampler)
        if cond is None and guidance == 0.0:
            cond = x_init[:, :1]  # only its batch size is used
        eps_fn = self.predictor(cond, guidance, max_reach)
        schedule = self.card.schedule
        n = self.steps_for(sampler, t0, steps)
        if self.card.formulation == "lidiff":  # LiDiff's own loop, on the schedule of its hyper-parameters
            return sample_lidiff(eps_fn, x_init, n, schedule, generator=generator, callback=callback, solver=solver)
        if sampler == "ddpm":
            return sample_ddpm(eps_fn, x_init, t0, schedule, generator=generator, callback=callback)
        return sample_dpm_solver(eps_fn, x_init, t0, n, schedule, generator=generator, callback=callback,
                                 solver=solver)

    def complete_once(self, x_init: torch.Tensor, cond: torch.Tensor | None, *, generator: Generators = None,
                      callback: StepCallback | None = None, max_reach: float = MAX_REACH) -> torch.Tensor:
        """A one-pass completer's clouds ``[B, N, 3]``: the start clouds noised to the card's t* (noise from
        ``generator``, one per cloud for batch independence), one conditional network call, ε̂ read as x̂0
        (:mod:`lidpm_model.onepass`). ``callback`` once (``i`` 0, ``t`` t*, ``x`` and ``x0_pred`` the result)."""
        from .onepass import onepass_x0

        if self.card.kind != "onepass":
            raise CheckpointError(self.path, f"complete_once needs a one-pass completer, not a {self.card.kind} model")
        if cond is None:
            raise SamplingError(self.path, "the one-pass completer completes a scan: it needs a condition and "
                                           "cannot generate unconditionally")
        _check_reach(x_init, max_reach, self.path, "the start cloud reaches")
        t = int(self.card.onepass_step)
        with torch.no_grad():
            x0 = onepass_x0(self.net, x_init, cond, noise_like(x_init, generator), t, self.card.schedule)
        _check_reach(x0, max_reach, self.path, "the one-pass completion reaches")
        if callback is not None:
            callback({"i": 0, "t": t, "x": x0, "x0_pred": x0, "n_steps": 1})
        return x0

    def refine(self, clouds: Sequence[np.ndarray]) -> list[np.ndarray]:
        """The refiner's k× clouds (see :class:`Refiner`); an error without a refiner."""
        if self.refiner is None:
            raise CheckpointError(self.path, "this model was loaded without a refinement network")
        return self.refiner(clouds)


def _check_reach(x: torch.Tensor, max_reach: float, path: str, what: str) -> None:
    """A :class:`SamplingError` "``what`` R m (more than ``max_reach`` m from the sensor)" when a coordinate of
    ``x`` is farther than ``max_reach`` (or NaN)."""
    reach = float(x.abs().amax()) if x.numel() else 0.0
    if not reach <= max_reach:
        raise SamplingError(path, f"{what} {reach:.3g} m (more than {max_reach:g} m from the sensor)")


# ----------------------------------------------------------------------------- the per-process cache
_CACHE: dict[tuple, LoadedNetwork] = {}
_CACHE_LOCK = threading.Lock()
CACHE_SIZE = 4


def _stamp(path: str | Path) -> tuple[str, int, int]:
    p = Path(path).absolute()
    if not p.is_file():
        raise CheckpointError(p, "no such checkpoint file")
    st = os.stat(p)
    return str(p), st.st_mtime_ns, st.st_size


def load_network(path: str | Path, device: torch.device | str = "cpu", task: str | tuple[str, ...] = "diffusion"
                 ) -> LoadedNetwork:
    """The checkpoint ``path`` of ``task`` (``diffusion``, ``refine`` or ``onepass``; a tuple: any of them) read
    once per process and device (a replaced file is read again); its network is built on first use."""
    key = (*_stamp(path), str(torch.device(device)))
    with _CACHE_LOCK:
        hit = _CACHE.get(key)
        if hit is None:
            ckpt = check_checkpoint(read_checkpoint(key[0]), key[0], task=task)
            hit = _CACHE[key] = LoadedNetwork(ckpt, key[0], torch.device(device))
            while len(_CACHE) > CACHE_SIZE:
                del _CACHE[next(iter(_CACHE))]
        else:  # the same file asked for as another task: the same refusal as a first read
            check_checkpoint({**hit.head, "task": hit.task}, key[0], task=task)
    return hit


def load_refiner(path: str | Path, device: torch.device | str = "cpu") -> Refiner:
    """The refinement network of ``path`` (cached as :func:`load_network`)."""
    return Refiner(load_network(path, device, task="refine"))


def load_model(path: str | Path, device: torch.device | str = "cpu", refine: str | Path | None = None
               ) -> CompletionModel:
    """The completion model of ``path`` (a diffusion model or a one-pass completer) on ``device`` with the
    refinement network of ``refine`` (a checkpoint, or None), each file read once per process (see the module
    docstring)."""
    refiner = None if refine is None else load_refiner(refine, device)
    return CompletionModel(load_network(path, device, task=COMPLETION_TASKS), refiner)


def clear_cache() -> None:
    """Forget every loaded model (the next load reads its file again)."""
    with _CACHE_LOCK:
        _CACHE.clear()
