"""The LiDPM network: condition encoder (``MinkGlobalEncIN``) and noise predictor (``MinkUNetDiffIN``).

With ``NetConfig.norm = "batch"`` the same topology is LiDiff's ``MinkGlobalEnc`` / ``MinkUNetDiff`` (BatchNorm,
``...bn.*`` keys with running statistics, used in eval mode), which official LiDiff weights load into.

Topology as reference.md §3.3–3.4, with the upstream module names (``partial_enc.stem.0.kernel``,
``model.up1.1.0.net.0.kernel``, ``model.latemp_up1.0.weight``, ...), so official weights can be mapped:

* channels ``cs = [32, 32, 64, 128, 256, 256, 128, 96, 96]`` times the preset's channel multiplier ``cr``;
* 5 cm voxels, features = mean xyz of the voxel's points; stride 16 at the bottom (0.8 m);
* before each of the 8 stages (stage1..4, up1..4) the current tensor ``h`` is multiplied by
  ``w = latemp_k(cat(latent_k(c), k_temp(temb)))``, where ``c`` is the stride-16 condition feature of the voxel
  nearest to each voxel of ``h`` (same sample) and ``temb`` the 96-d sinusoidal embedding of t. For up1 the
  concatenation order is ``(tau, p)`` (an upstream quirk kept for weight compatibility).

The MLPs act row-wise, so ``w`` is computed on the M condition voxels and then gathered for the N voxels of
``h`` (the same numbers as evaluating them per voxel, much cheaper at N = 180K).

Sampling-time API (see :class:`LiDPMNet`): ``cond = net.encode_condition(scans)`` once per scan, then
``net.predict_eps(x_t, t, cond, guidance=w)`` per step, conditional and unconditional in one batched pass.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict
from torch import nn

from .blocks import add_trunk, down_stage, stem, up_step
from .nearest import nearest_rows
from .norm import SparseBatchNorm, SparseInstanceNorm
from .sparse import VOXEL_SIZE, PointField, ReplicatedManager, SparseTensor, replicate, voxelize

BASE_CHANNELS = (32, 32, 64, 128, 256, 256, 128, 96, 96)
PAPER_PARAMETERS = 32_672_467  # reference.md §3.5: 8,497,952 encoder + 24,174,515 noise predictor
NORMS = {"instance": SparseInstanceNorm, "batch": SparseBatchNorm}  # NetConfig.norm -> normalization layer
STAGES = ("stage1", "stage2", "stage3", "stage4", "up1", "up2", "up3", "up4")


class TrunkConfig(BaseModel):
    """What both MinkUNets (this network, the refinement network) are: ``cr`` multiplies every channel count
    (upstream's ``cr`` argument) of the trunk on 5 cm voxels."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    preset: str = ""
    """Name of the preset these values came from (checked when a checkpoint is loaded)."""
    cr: float = 1.0
    """Channel multiplier: channels = int(cr * [32, 32, 64, 128, 256, 256, 128, 96, 96])."""
    in_channels: int = 3
    """Input feature channels (the voxel's mean xyz)."""
    voxel_size: float = VOXEL_SIZE
    """Voxel edge in metres (``round(xyz / voxel_size)``)."""

    @property
    def channels(self) -> list[int]:
        return [int(self.cr * c) for c in BASE_CHANNELS]


class NetConfig(TrunkConfig):
    """Network hyper-parameters (saved in its checkpoints)."""

    preset: str = "paper"
    norm: Literal["instance", "batch"] = "instance"
    """``instance``: LiDPM's per-sample InstanceNorm; ``batch``: LiDiff's BatchNorm (running statistics in eval)."""


PRESETS: dict[str, NetConfig] = {
    "paper": NetConfig(preset="paper", cr=1.0),
    "tiny": NetConfig(preset="tiny", cr=0.25),
}
PresetName = Literal["paper", "tiny"]


def preset_config(preset: str | TrunkConfig, presets: dict, what: str = "network"):
    """``preset`` itself when it is a config, else the config of that name in ``presets`` (ValueError naming
    the choices)."""
    if isinstance(preset, TrunkConfig):
        return preset
    if preset not in presets:
        raise ValueError(f"unknown {what} preset {preset!r}; choose one of {sorted(presets)}")
    return presets[preset]


def net_config(preset: str | NetConfig) -> NetConfig:
    return preset_config(preset, PRESETS)


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding ``[B, dim]`` of integer steps: ``[sin(t f_k), cos(t f_k)]``,
    ``f_k = exp(-k ln(10000) / (dim/2 - 1))``, k = 0..dim/2-1 (zero-padded when dim is odd)."""
    half = dim // 2
    scale = math.log(10000) / (half - 1)
    freqs = torch.exp(torch.arange(half, dtype=torch.float64) * -scale).float().to(t.device)
    arg = t.reshape(-1, 1).float() * freqs[None, :]
    emb = torch.cat([torch.sin(arg), torch.cos(arg)], dim=1)
    if dim % 2:
        emb = nn.functional.pad(emb, (0, 1))
    return emb


def _mlp(i: int, hidden: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, hidden), nn.LeakyReLU(0.1), nn.Linear(hidden, o))


@dataclass
class ConditionFeatures:
    """Output of the condition encoder for a batch: stride-16 voxels ``coords [M, 4]`` (stride-1 units, sorted
    by sample) and their features ``feats [M, C]``. ``null`` optionally holds the encoding of the all-zero
    condition for the same batch size (used by classifier-free guidance). ``order`` optionally gives each
    row's priority when several condition voxels are equally near a voxel (lowest wins; default: row index,
    see :mod:`lidpm_model.nearest`)."""

    coords: torch.Tensor
    feats: torch.Tensor
    batch_size: int
    null: ConditionFeatures | None = None
    order: torch.Tensor | None = None

    @property
    def batch(self) -> torch.Tensor:
        return self.coords[:, 0]

    def priority(self) -> torch.Tensor:
        """Tie priority of every row (``order``, or the row index)."""
        if self.order is not None:
            return self.order
        return torch.arange(self.coords.shape[0], device=self.coords.device)

    def concat(self, other: ConditionFeatures) -> ConditionFeatures:
        """The batch of ``self``'s samples followed by ``other``'s."""
        shifted = other.coords.clone()
        shifted[:, 0] += self.batch_size
        order = None
        if self.order is not None or other.order is not None:  # priorities only compare within a sample
            order = torch.cat([self.priority(), other.priority().to(self.coords.device)])
        return ConditionFeatures(torch.cat([self.coords, shifted]), torch.cat([self.feats, other.feats]),
                                 self.batch_size + other.batch_size, order=order)

    def detach(self) -> ConditionFeatures:
        return ConditionFeatures(self.coords, self.feats.detach(), self.batch_size,
                                 None if self.null is None else self.null.detach(), self.order)

    def with_row_order(self, ordered_coords: torch.Tensor) -> ConditionFeatures:
        """The same features with ties broken in the row order of ``ordered_coords`` ``[M, 4]`` (the same voxels
        in another order, e.g. MinkowskiEngine's internal order of upstream's encoder output): the voxel that
        comes first there wins. Raises ``ValueError`` if the two sets of voxels differ."""
        ordered = torch.as_tensor(ordered_coords).to(self.coords.device).long()
        if ordered.shape != self.coords.shape:
            raise ValueError(f"row order has {tuple(ordered.shape)} coordinates, the condition "
                             f"{tuple(self.coords.shape)}")
        lo = torch.minimum(self.coords.amin(0), ordered.amin(0))
        span = torch.maximum(self.coords.amax(0), ordered.amax(0)) - lo + 1

        def key(c: torch.Tensor) -> torch.Tensor:
            k = torch.zeros(c.shape[0], dtype=torch.long, device=c.device)
            for d in range(4):
                k = k * span[d] + (c[:, d] - lo[d])
            return k

        mine, theirs = key(self.coords), key(ordered)
        sorted_theirs, pos = torch.sort(theirs)
        at = torch.searchsorted(sorted_theirs, mine).clamp_(max=len(theirs) - 1)
        if not bool((sorted_theirs[at] == mine).all()) or bool((sorted_theirs[1:] == sorted_theirs[:-1]).any()):
            raise ValueError("the row order does not hold the same condition voxels")
        return ConditionFeatures(self.coords, self.feats, self.batch_size, self.null, order=pos[at])


class ConditionEncoder(nn.Module):
    """``MinkGlobalEncIN``: stem and four stride-2 stages; output the stride-16 tensor (cs[4] channels)."""

    def __init__(self, config: NetConfig):
        super().__init__()
        cs = config.channels
        self.config = config
        n = NORMS[config.norm]
        self.stem = stem(config.in_channels, cs[0], n)
        self.stage1 = down_stage(cs[0], cs[1], n)
        self.stage2 = down_stage(cs[1], cs[2], n)
        self.stage3 = down_stage(cs[2], cs[3], n)
        self.stage4 = down_stage(cs[3], cs[4], n)
        _init_norms(self)

    def forward(self, points: torch.Tensor | Sequence[torch.Tensor]) -> ConditionFeatures:
        x, _ = voxelize(points, self.config.voxel_size)
        x = x.replace(x.feats.to(self.stem[0].kernel.dtype))
        x4 = self.stage4(self.stage3(self.stage2(self.stage1(self.stem(x)))))
        return ConditionFeatures(x4.coords, x4.feats, x4.batch_size)


class NoisePredictor(nn.Module):
    """``MinkUNetDiffIN``: U-Net over the noisy points, gated by the condition and t; ε̂ per point."""

    def __init__(self, config: NetConfig):
        super().__init__()
        cs = config.channels
        self.config = config
        self.embed_dim = cs[-1]
        latent = cs[4]
        gate_hidden = {"stage1": cs[4], "stage2": cs[4], "stage3": cs[4], "stage4": cs[4],
                       "up1": cs[4], "up2": cs[5], "up3": cs[6], "up4": cs[7]}
        gate_out = {"stage1": cs[0], "stage2": cs[1], "stage3": cs[2], "stage4": cs[3],
                    "up1": cs[4], "up2": cs[5], "up3": cs[6], "up4": cs[7]}
        n = NORMS[config.norm]
        self.stem = stem(config.in_channels, cs[0], n)
        for name in STAGES:
            setattr(self, f"latent_{name}", _mlp(latent, latent, latent))
            setattr(self, f"latemp_{name}", _mlp(2 * latent, gate_hidden[name], gate_out[name]))
            setattr(self, f"{name}_temp", _mlp(self.embed_dim, self.embed_dim, latent))
        add_trunk(self, cs, n)
        self.last = nn.Sequential(nn.Linear(cs[8], 20), nn.LeakyReLU(0.1), nn.Linear(20, 3))
        _init_norms(self)

    def _gate(self, name: str, h: SparseTensor, cond: ConditionFeatures, temb: torch.Tensor) -> SparseTensor:
        key = ("cond_match", id(cond), h.stride)
        cached = h.manager.cache.get(key)
        if cached is None or cached[0] is not cond:
            idx = nearest_rows(h.coords, cond.coords, h.batch_size, cond.order)
            h.manager.cache[key] = (cond, idx)
        else:
            idx = cached[1]
        p = getattr(self, f"latent_{name}")(cond.feats)
        tau = getattr(self, f"{name}_temp")(temb).index_select(0, cond.batch)
        pair = (tau, p) if name == "up1" else (p, tau)  # upstream quirk: up1 concatenates (tau, p)
        w = getattr(self, f"latemp_{name}")(torch.cat(pair, dim=-1))
        return h * w.index_select(0, idx.to(w.device))

    def forward(self, x: SparseTensor, field: PointField, cond: ConditionFeatures, t: torch.Tensor) -> torch.Tensor:
        """ε̂ for every point of ``field`` (``[P, 3]``, points in input order); ``x`` its stride-1 tensor."""
        if cond.batch_size != x.batch_size:
            raise ValueError(f"{cond.batch_size} conditions for {x.batch_size} samples")
        temb = timestep_embedding(t, self.embed_dim).to(self.last[0].weight.dtype)
        m = x.manager
        if isinstance(m, ReplicatedManager):  # copies of one batch (CFG): the stem sees no condition, run it once
            base = self.stem(SparseTensor(x.feats[:m.base.count(1)], 1, m.base))
            x0 = x.replace(base.feats.repeat(m.times, 1))
        else:
            x0 = self.stem(x)
        x1 = self.stage1(self._gate("stage1", x0, cond, temb))
        x2 = self.stage2(self._gate("stage2", x1, cond, temb))
        x3 = self.stage3(self._gate("stage3", x2, cond, temb))
        x4 = self.stage4(self._gate("stage4", x3, cond, temb))
        y = x4
        for name, skip in (("up1", x3), ("up2", x2), ("up3", x1), ("up4", x0)):
            y = up_step(getattr(self, name), self._gate(name, y, cond, temb), skip)
        return self.last(field.slice(y))


def _init_norms(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.InstanceNorm1d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def _as_steps(t: int | torch.Tensor, batch_size: int, device: torch.device) -> torch.Tensor:
    t = torch.as_tensor(t, device=device)
    if t.ndim == 0:
        t = t.expand(batch_size)
    if t.shape != (batch_size,):
        raise ValueError(f"t must be a scalar or [{batch_size}], got {tuple(t.shape)}")
    return t.long()


def _batch_len(points: torch.Tensor | Sequence[torch.Tensor]) -> int:
    return points.shape[0] if isinstance(points, torch.Tensor) else len(points)


class LiDPMNet(nn.Module):
    """Condition encoder ``partial_enc`` + noise predictor ``model`` (state-dict keys ``partial_enc.*``,
    ``model.*`` as in the LiDPM Lightning checkpoints).

    Points are ``[B, N, 3]`` tensors (or lists of ``[N_i, 3]``) in metres in the lidar frame. Training calls
    ``net(x_t, t, cond_points)``; sampling encodes the scan once with :meth:`encode_condition` and calls
    :meth:`predict_eps` at every step.
    """

    def __init__(self, config: str | NetConfig = "paper"):
        super().__init__()
        self.config = net_config(config)
        self.partial_enc = ConditionEncoder(self.config)
        self.model = NoisePredictor(self.config)

    @property
    def device(self) -> torch.device:
        return self.model.last[0].weight.device

    def encode_condition(self, cond_points: torch.Tensor | Sequence[torch.Tensor],
                         with_null: bool = True) -> ConditionFeatures:
        """Encode the conditioning scans (``[B, M, 3]``); ``with_null`` also encodes the all-zero condition
        (attached as ``.null``) for guided sampling. Run it once per scan and reuse the result every step."""
        cond = self.partial_enc(cond_points)
        if with_null:
            cond.null = self.null_condition(cond.batch_size)
        return cond

    def null_condition(self, batch_size: int) -> ConditionFeatures:
        """Encoding of the all-zero condition (every point at the origin: one voxel per sample)."""
        dtype = self.model.last[0].weight.dtype
        return self.partial_enc(torch.zeros(batch_size, 1, 3, device=self.device, dtype=dtype))

    def _eps(self, x_points, t: torch.Tensor, cond: ConditionFeatures):
        x, field = voxelize(x_points, self.config.voxel_size)
        x = x.replace(x.feats.to(self.model.last[0].weight.dtype))
        return field.split(self.model(x, field, cond, t))

    def predict_eps(self, x_points: torch.Tensor | Sequence[torch.Tensor], t: int | torch.Tensor,
                    cond: ConditionFeatures, guidance: float | None = None):
        """ε̂ for the noisy points ``x_points`` (``[B, N, 3]`` -> ``[B, N, 3]``; a list gives a list).

        ``guidance=None``: one conditional pass with ``cond``. ``guidance=w``: the conditional and the
        unconditional pass (``cond.null``, or the zero condition encoded now) go through one batched forward
        and ε = ε_u + w·(ε_c − ε_u). Call under ``torch.no_grad()`` when sampling.
        """
        if guidance is None:
            b = _batch_len(x_points)
            return self._eps(x_points, _as_steps(t, b, self.device), cond)
        eps_c, eps_u = self.predict_eps_pair(x_points, t, cond)
        if isinstance(eps_c, torch.Tensor):
            return eps_u + guidance * (eps_c - eps_u)
        return [u + guidance * (c - u) for c, u in zip(eps_c, eps_u, strict=True)]

    def predict_eps_pair(self, x_points: torch.Tensor | Sequence[torch.Tensor], t: int | torch.Tensor,
                         cond: ConditionFeatures):
        """(ε_cond, ε_uncond) from one forward over the doubled batch ``[x; x]``."""
        b = _batch_len(x_points)
        if cond.batch_size != b:
            raise ValueError(f"{cond.batch_size} conditions for {b} samples")
        null = cond.null if cond.null is not None else self.null_condition(b)
        steps = _as_steps(t, b, self.device)
        x, field = voxelize(x_points, self.config.voxel_size)
        x = x.replace(x.feats.to(self.model.last[0].weight.dtype))
        x, field = replicate(x, field, 2)  # [x; x] sharing one voxelization and its kernel maps
        eps = field.split(self.model(x, field, cond.concat(null), torch.cat([steps, steps])))
        return eps[:b], eps[b:]

    def forward(self, x_points: torch.Tensor | Sequence[torch.Tensor], t: int | torch.Tensor,
                cond_points: torch.Tensor | Sequence[torch.Tensor]):
        """Training forward: encode ``cond_points`` (all zeros = the null condition) and predict ε̂."""
        b = _batch_len(x_points)
        cond = self.partial_enc(cond_points)
        return self._eps(x_points, _as_steps(t, b, self.device), cond)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def module_table(net: nn.Module, max_depth: int = 2) -> list[tuple[str, str, int]]:
    """(dotted name, class name, parameter count) of the modules down to ``max_depth`` levels."""
    rows = []
    for name, mod in net.named_modules():
        depth = 0 if not name else name.count(".") + 1
        if depth <= max_depth:
            rows.append((name or "(root)", type(mod).__name__, count_parameters(mod)))
    return rows
