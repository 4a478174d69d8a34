"""Training settings of the three tasks: :class:`TrainConfig` (the diffusion network),
:class:`RefineTrainConfig` (LiDiff's refinement network) and :class:`OnePassTrainConfig` (the one-pass completer:
the diffusion network called once), on a shared :class:`LoopConfig`.

They are plain pydantic models (no torch): every checkpoint stores one as ``config``, ``config.yaml`` beside a
run holds one, the importer (:mod:`lidpm_model.upstream`) fills one from upstream hyper-parameters, and the
model card (:mod:`lidpm_model.card`) reads the formulation, schedule and point budgets from it.
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict, model_validator

from .diffusion import BETA_END, BETA_START, T_STEPS, Formulation, Schedule
from .network import PresetName
from .refine import RefinePresetName

PRESET_DEFAULTS: dict[str, dict[str, int]] = {
    "paper": {"batch_size": 2, "n_points": 180_000, "n_cond": 18_000},
    "tiny": {"batch_size": 1, "n_points": 20_000, "n_cond": 2_000},
}
REFINE_DEFAULTS: dict[str, dict[str, int]] = {
    "refine-paper": {"batch_size": 8, "n_points": 180_000},
    "refine-tiny": {"batch_size": 1, "n_points": 20_000},
}
# fields a resumed run may change; everything else comes from the checkpoint
RUN_CONTROL = ("epochs", "max_steps", "checkpoint_every", "preview_every", "device", "keep_checkpoints")


class LoopConfig(BaseModel):
    """What every training run has: its length, batch, optimizer, augmentation, seed, device and checkpoints."""

    model_config = ConfigDict(extra="forbid")

    task: ClassVar[str] = ""
    """The checkpoint's ``task`` (``diffusion``, ``refine`` or ``onepass``)."""
    DEFAULTS: ClassVar[dict[str, dict[str, int]]] = {}
    POSITIVE: ClassVar[tuple[str, ...]] = ("epochs", "max_steps", "batch_size", "n_points")

    preset: str = ""
    """Network preset (see the subclasses)."""
    epochs: int | None = None
    """Passes over the samples; with neither ``epochs`` nor ``max_steps``, one epoch."""
    max_steps: int | None = None
    """Optimizer steps in total (overrides ``epochs``)."""
    batch_size: int | None = None
    """Samples per step and process (default: the preset's)."""
    n_points: int | None = None
    """Points per sample given to the network (default: the preset's)."""
    lr: float = 1e-4
    beta1: float = 0.9
    beta2: float = 0.999
    adam_eps: float = 1e-8
    init_from: str | None = None
    """Start from the weights of this checkpoint (any lidpm checkpoint of the same task and preset, the bundled
    one included) with a fresh optimizer at step 0: fine-tuning, unlike ``resume``."""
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
    """Steps between previews of sample 0 in the progress callback; 0 = never."""

    @model_validator(mode="after")
    def _check(self) -> LoopConfig:
        if self.epochs is not None and self.max_steps is not None:
            raise ValueError("give epochs or max_steps, not both")
        for name in self.POSITIVE:
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ValueError(f"{name} must be at least 1, got {v}")
        if self.checkpoint_every < 1:
            raise ValueError("checkpoint_every must be at least 1")
        self.check_task()
        return self

    def check_task(self) -> None:
        """The subclass's own checks (raise ValueError)."""

    def resolved(self) -> LoopConfig:
        """A copy with the preset's defaults filled in (batch size, point counts, ...)."""
        upd = {k: v for k, v in self.DEFAULTS[self.preset].items() if getattr(self, k) is None}
        return self.model_copy(update={**upd, **self.task_defaults()})

    def task_defaults(self) -> dict:
        """Further fields ``resolved`` fills in (the subclass's)."""
        return {}


class TrainConfig(LoopConfig):
    """Diffusion training settings (saved in every checkpoint and as ``config.yaml`` in the run folder)."""

    task: ClassVar[str] = "diffusion"
    DEFAULTS: ClassVar[dict[str, dict[str, int]]] = PRESET_DEFAULTS
    POSITIVE: ClassVar[tuple[str, ...]] = ("epochs", "max_steps", "batch_size", "n_points", "n_cond", "t_max")

    preset: PresetName = "tiny"
    """Network preset: ``paper`` (32.7 M parameters) or ``tiny`` (channel multiplier 0.25)."""
    formulation: Formulation = "lidpm"
    """``lidpm`` (DDPM, condition scaled by sqrt(ᾱ_t)) or ``lidiff`` (local noise + regularizer)."""
    n_cond: int | None = None
    """Condition (scan) points per sample (default: paper 18000, tiny 2000); ``n_points`` are ground-truth points
    (default: paper 180000, tiny 20000)."""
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

    def check_task(self) -> None:
        if not 0.0 <= self.uncond_prob <= 1.0:
            raise ValueError("uncond_prob must be in [0, 1]")

    def task_defaults(self) -> dict:
        return {"scale_condition": self.formulation == "lidpm"} if self.scale_condition is None else {}

    @property
    def schedule(self) -> Schedule:
        return Schedule(self.beta_start, self.beta_end, self.t_steps)


class RefineTrainConfig(LoopConfig):
    """Refinement training settings (saved in every checkpoint and as ``config.yaml`` in the run folder)."""

    task: ClassVar[str] = "refine"
    DEFAULTS: ClassVar[dict[str, dict[str, int]]] = REFINE_DEFAULTS
    POSITIVE: ClassVar[tuple[str, ...]] = ("epochs", "max_steps", "batch_size", "n_points", "target_factor")

    preset: RefinePresetName = "refine-tiny"
    """``refine-paper`` (21.7 M parameters, LiDiff's) or ``refine-tiny`` (channel multiplier 0.25); ``n_points``
    input points per sample (default: refine-paper 180000, refine-tiny 20000), batch 8 (LiDiff) or 1."""
    target_factor: int = 2
    """Target size = target_factor × n_points (LiDiff: 2)."""
    jitter_sigma: float = 0.2
    jitter_clip: float = 0.3
    dedup_voxel: float = 0.1
    """The target keeps one point per cell of this edge (m)."""
    max_range: float = 50.0
    amp: bool = False
    """Mixed precision on CUDA; off by default: the network outputs coordinates in metres, which bfloat16 would
    round to ~0.2 m at 50 m."""
    input_run: str | None = None
    """Train on what the network refines at inference: each sample's input is the stored completion of this run
    (its diffusion output) of the training store, augmented with the pair and sampled to ``n_points``, instead of
    LiDiff's jittered ``gt ∪ scan`` (samples are then (scan, gt, completion) triples)."""

    def check_task(self) -> None:
        if self.jitter_sigma < 0 or self.jitter_clip < 0 or self.dedup_voxel <= 0:
            raise ValueError("jitter_sigma, jitter_clip must be >= 0 and dedup_voxel > 0")


ONEPASS_T = 299
"""The one-pass completer's step: the start cloud noised to t0 − 1 = 299, where LiDPM's sampler starts."""


class OnePassTrainConfig(LoopConfig):
    """One-pass completer training settings (:mod:`lidpm_model.onepass`; saved in every checkpoint and as
    ``config.yaml`` in the run folder). The network is the diffusion network of the same preset."""

    task: ClassVar[str] = "onepass"
    DEFAULTS: ClassVar[dict[str, dict[str, int]]] = PRESET_DEFAULTS
    POSITIVE: ClassVar[tuple[str, ...]] = ("epochs", "max_steps", "batch_size", "n_points", "n_cond",
                                           "duplication")

    preset: PresetName = "tiny"
    """Network preset (the diffusion network's: ``tiny`` or ``paper``)."""
    n_cond: int | None = None
    """Condition points (FPS of the scan; default: paper 18000, tiny 2000); the start cloud is FPS(scan ∪ ground
    disc, n_cond) × ``duplication`` and ``n_points`` ground-truth points are the Chamfer target."""
    duplication: int = 10
    t_start: int = ONEPASS_T
    """The step the start cloud is noised to and the network is told (LiDPM's sampler starts at t0 − 1 = 299)."""
    disc_points: int = 1000
    disc_radius: float = 3.5
    lidar_height: float = 1.73
    beta_start: float = BETA_START
    beta_end: float = BETA_END
    t_steps: int = T_STEPS
    lr: float = 1e-4

    def check_task(self) -> None:
        if not 0 <= self.t_start < self.t_steps:
            raise ValueError(f"t_start must be in 0..{self.t_steps - 1}, got {self.t_start}")
        if self.disc_points < 0 or self.disc_radius <= 0:
            raise ValueError("disc_points must be >= 0 and disc_radius > 0")

    @property
    def schedule(self) -> Schedule:
        return Schedule(self.beta_start, self.beta_end, self.t_steps)
