"""What a trained model is: its card, read from any checkpoint the project loads.

A :class:`ModelCard` says, for the diffusion network or the refinement network of a checkpoint:

* ``kind``: ``diffusion``, ``onepass`` (the diffusion network called once, :mod:`lidpm_model.onepass`) or
  ``refine``; ``formulation``: ``lidpm`` (DDPM over the whole scene) or ``lidiff`` (local noise), diffusion and
  one-pass only (a one-pass completer is always ``lidpm``: its start cloud is noised as LiDPM's);
* ``noise``: the β schedule it was trained on (linear β_start → β_end over T steps) and the ``t_max`` it was
  trained below, if any (a model trained on t < 300 cannot denoise from t = 1000);
* ``points``: its point budgets: condition points, the points it is given (start cloud / cloud to refine) and
  the points it returns;
* ``network``: the network config (:class:`~lidpm_model.network.NetConfig` or
  :class:`~lidpm_model.refine.RefineConfig`); ``training``: the whole training config, defaults filled in;
* ``provenance``: the file it was read from, its training steps, and for imported official weights the upstream
  file's name, sha256 and hyper-parameters (the bundled models carry a note instead).

The card is built from a checkpoint payload (:func:`lidpm_model.checkpoint.read_checkpoint`; an official
``.ckpt`` is converted in memory first), so every kind gives the same card. Nothing here reads files or builds
networks.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict

from .configs import OnePassTrainConfig, RefineTrainConfig, TrainConfig
from .diffusion import Formulation, Schedule
from .errors import CheckpointError
from .network import NetConfig
from .refine import RefineConfig

LIDPM_STEPS = 20  # LiDPM's DPM-Solver++ steps (from t0 = 300)
LIDIFF_STEPS = 50  # LiDiff's diff.s_steps (from t = T - 1)


class NoiseSchedule(BaseModel):
    """The β schedule a diffusion model was trained on, and the steps it saw."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    beta_start: float
    beta_end: float
    beta_schedule: Literal["linear"] = "linear"
    t_steps: int
    """T: the schedule's length."""
    t_max: int | None = None
    """Trained on t < t_max only (None: on every t < T)."""

    @property
    def schedule(self) -> Schedule:
        return Schedule(self.beta_start, self.beta_end, self.t_steps)

    @property
    def highest_trained_step(self) -> int:
        """The largest t the network was trained on."""
        return (self.t_steps if self.t_max is None else min(self.t_max, self.t_steps)) - 1


class PointBudget(BaseModel):
    """How many points the model was trained with."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    condition: int | None
    """Condition (scan) points (diffusion; None for the refinement network)."""
    start: int
    """Points the network is given: the start cloud it denoises, or the cloud it refines."""
    output: int
    """Points it returns: the denoised cloud (= start), or the refined cloud (k × start)."""


class Provenance(BaseModel):
    """Where the model comes from."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    file: str | None
    """The checkpoint file it was read from."""
    steps: int
    """Optimizer steps it was trained for."""
    epoch: int | None = None
    source: str | None = None
    """Imported official weights: the upstream file's name."""
    sha256: str | None = None
    """Imported official weights: the upstream file's SHA-256."""
    lightning_version: str | None = None
    upstream: dict | None = None
    """Imported official weights: the upstream hyper-parameters."""
    sampler: dict | None = None
    """Imported official weights: the upstream sampler settings (guidance, steps, description)."""
    note: str | None = None
    """A free-text note (the bundled models say what they were trained on)."""


class ModelCard(BaseModel):
    """What a trained model is (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["diffusion", "onepass", "refine"]
    preset: str
    formulation: Formulation | None
    noise: NoiseSchedule | None
    points: PointBudget
    network: NetConfig | RefineConfig
    training: dict
    provenance: Provenance

    onepass_step: int | None = None
    """One-pass completer: the step t* its start cloud is noised to (None for the other kinds)."""

    @classmethod
    def from_checkpoint(cls, ckpt: dict, path: str | Path | None = None) -> ModelCard:
        """The card of a validated checkpoint payload (:func:`lidpm_model.checkpoint.load_checkpoint`)."""
        if ckpt.get("task") == "onepass":
            return cls._onepass(ckpt, path)
        refine = ckpt.get("task") == "refine"
        try:
            net = RefineConfig(**ckpt["net_config"]) if refine else NetConfig(**ckpt["net_config"])
        except Exception as exc:
            raise CheckpointError(path, f"bad {'refinement ' if refine else ''}network config in checkpoint: "
                                        f"{exc}") from None
        try:
            cfg = (RefineTrainConfig if refine else TrainConfig)(**ckpt["config"]).resolved()
        except ValueError as exc:
            raise CheckpointError(path, f"bad {'refinement ' if refine else ''}training config in checkpoint: "
                                        f"{str(exc).splitlines()[0]}") from None
        if refine:
            k = net.up_factor
            fields = dict(kind="refine", formulation=None, noise=None,
                          points=PointBudget(condition=None, start=cfg.n_points, output=k * cfg.n_points))
        else:
            noise = NoiseSchedule(beta_start=cfg.beta_start, beta_end=cfg.beta_end, t_steps=cfg.t_steps,
                                  t_max=cfg.t_max)
            fields = dict(kind="diffusion", formulation=cfg.formulation, noise=noise,
                          points=PointBudget(condition=cfg.n_cond, start=cfg.n_points, output=cfg.n_points))
        return cls(preset=net.preset, network=net, training=cfg.model_dump(mode="json"),
                   provenance=_provenance(ckpt, path), **fields)

    @classmethod
    def _onepass(cls, ckpt: dict, path: str | Path | None) -> ModelCard:
        try:
            net = NetConfig(**ckpt["net_config"])
        except Exception as exc:
            raise CheckpointError(path, f"bad network config in checkpoint: {exc}") from None
        try:
            cfg = OnePassTrainConfig(**ckpt["config"]).resolved()
        except ValueError as exc:
            raise CheckpointError(path, f"bad one-pass training config in checkpoint: "
                                        f"{str(exc).splitlines()[0]}") from None
        noise = NoiseSchedule(beta_start=cfg.beta_start, beta_end=cfg.beta_end, t_steps=cfg.t_steps)
        start = cfg.n_cond * cfg.duplication
        return cls(kind="onepass", preset=net.preset, formulation="lidpm", noise=noise,
                   points=PointBudget(condition=cfg.n_cond, start=start, output=start), network=net,
                   training=cfg.model_dump(mode="json"), provenance=_provenance(ckpt, path),
                   onepass_step=cfg.t_start)

    # ------------------------------------------------------------------ what sampling asks
    @property
    def schedule(self) -> Schedule:
        """The training schedule (every sampler is given this one)."""
        if self.noise is None:
            raise ValueError("a refinement model has no noise schedule")
        return self.noise.schedule

    @property
    def n_cond(self) -> int | None:
        """Condition points the model was trained with (None for the refinement network)."""
        return self.points.condition

    @property
    def default_steps(self) -> int:
        """DPM-Solver steps when none are asked for: 50 for LiDiff's formulation (its ``s_steps``), else 20; a
        one-pass completer takes one network call."""
        if self.kind == "onepass":
            return 1
        return LIDIFF_STEPS if self.formulation == "lidiff" else LIDPM_STEPS

    def check_start_step(self, t0: int) -> None:
        """Refuse (one :class:`CheckpointError`) to start sampling at ``t0`` (the cloud noised to t0 − 1) beyond
        the steps the model was trained on, or beyond its schedule."""
        if self.noise is None:
            raise CheckpointError(self.provenance.file, "a refinement model does not sample")
        top = self.noise.highest_trained_step
        if not 1 <= t0 <= self.noise.t_steps:
            raise CheckpointError(self.provenance.file, f"t0 = {t0} is outside the model's schedule "
                                                        f"(1..{self.noise.t_steps})")
        if t0 - 1 > top:
            raise CheckpointError(self.provenance.file, f"t0 = {t0} starts at t = {t0 - 1}, but the model was "
                                                        f"trained on t < {top + 1} only (t-max {self.noise.t_max});"
                                                        f" use t0 ≤ {top + 1} or a model trained on every step")


def _provenance(ckpt: dict, path: str | Path | None) -> Provenance:
    prov = ckpt.get("provenance")
    base = dict(file=None if path is None else str(path), steps=int(ckpt["step"]), epoch=ckpt.get("epoch"))
    if isinstance(prov, dict):  # imported official weights
        return Provenance(**base, source=prov.get("source"), sha256=prov.get("sha256"),
                          lightning_version=prov.get("lightning_version"), upstream=prov.get("hyper_parameters"),
                          sampler=prov.get("sampler"))
    return Provenance(**base, note=prov if isinstance(prov, str) else None)
