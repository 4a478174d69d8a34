"""LiDiff's refinement network: a BatchNorm ``MinkUNet`` that predicts k = 6 offsets per point (6x upsampling).

Topology as reference.md §5 (LiDiff ``minknet.MinkUNet(in_channels=3, out_channels=3k)``): the trunk of the
noise predictor (§3.4: stem, stage1..4, up1..4 with the same sparse convolutions and channel multiplier ``cr``)
with ``MinkowskiBatchNorm`` instead of instance norm, no condition and no time embedding, and the head
``last = Linear(cs[8], 20) LeakyReLU(0.1) Linear(20, 3k) Tanh`` (offsets bounded to ±1 m). The network reads
the points as a 5 cm voxelization (feature = mean xyz) and gives every input point, in input order, its k
offsets: ``refined = points[:, None, :] + offsets.reshape(-1, k, 3)``, so rows ``k·i .. k·i + k - 1`` of the
output belong to input point ``i``.

The modules sit under ``model_refine`` (:class:`RefineNet`), so state-dict keys are those of LiDiff's refine
checkpoint (``model_refine.stem.0.kernel``, ``model_refine.stem.1.bn.running_mean``,
``model_refine.last.2.weight`` of shape ``[3k, 20]``, ...). LiDiff's unused ``Dropout`` holds no state and is
left out. With ``k = 6`` the ``refine-paper`` preset has 21,722,926 parameters (BatchNorm buffers not counted).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
from pydantic import Field
from torch import nn

from .blocks import add_trunk, stem, up_step
from .network import TrunkConfig, preset_config
from .norm import SparseBatchNorm
from .sparse import voxelize

PAPER_REFINE_PARAMETERS = 21_722_926  # reference.md §3.5: LiDiff refine MinkUNet(out=18)


class RefineConfig(TrunkConfig):
    """Hyper-parameters of the refinement network (saved in its checkpoints)."""

    preset: str = "refine-paper"
    up_factor: int = Field(6, ge=1)
    """k: offsets (output points) per input point; the head has 3k outputs."""


REFINE_PRESETS: dict[str, RefineConfig] = {
    "refine-paper": RefineConfig(preset="refine-paper", cr=1.0),
    "refine-tiny": RefineConfig(preset="refine-tiny", cr=0.25),
}
RefinePresetName = Literal["refine-paper", "refine-tiny"]


def refine_config(preset: str | RefineConfig) -> RefineConfig:
    return preset_config(preset, REFINE_PRESETS, "refinement")


class MinkUNet(nn.Module):
    """LiDiff's ``MinkUNet`` (BatchNorm): per-point ``3k`` Tanh outputs for the points of a voxelization."""

    def __init__(self, config: RefineConfig):
        super().__init__()
        cs = config.channels
        bn = SparseBatchNorm
        self.config = config
        self.stem = stem(config.in_channels, cs[0], bn)
        add_trunk(self, cs, bn)
        self.last = nn.Sequential(nn.Linear(cs[8], 20), nn.LeakyReLU(0.1), nn.Linear(20, 3 * config.up_factor),
                                  nn.Tanh())
        for m in self.modules():  # upstream weight_initialization: BatchNorm weight 1, bias 0
            if isinstance(m, nn.BatchNorm1d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x, field) -> torch.Tensor:
        """``[P, 3k]`` for the points of ``field`` (input order); ``x`` is their stride-1 tensor."""
        x0 = self.stem(x)
        x1 = self.stage1(x0)
        x2 = self.stage2(x1)
        x3 = self.stage3(x2)
        y = self.stage4(x3)
        for name, skip in (("up1", x3), ("up2", x2), ("up3", x1), ("up4", x0)):
            y = up_step(getattr(self, name), y, skip)
        return self.last(field.slice(y))


class RefineNet(nn.Module):
    """The refinement network under ``model_refine`` (LiDiff's refine Lightning module layout).

    ``net.offsets(points)`` gives ``[B, N, k, 3]`` (``[N_i, k, 3]`` per cloud for a list) and ``net(points)``
    the refined clouds ``[B, k·N, 3]``. Points are in metres, lidar frame.
    """

    def __init__(self, config: str | RefineConfig = "refine-paper"):
        super().__init__()
        self.config = refine_config(config)
        self.model_refine = MinkUNet(self.config)

    @property
    def up_factor(self) -> int:
        return self.config.up_factor

    @property
    def device(self) -> torch.device:
        return self.model_refine.last[0].weight.device

    def zero_offsets(self) -> None:
        """Zero the head's last linear layer: every offset becomes tanh(0) = 0 (the identity upsampling)."""
        with torch.no_grad():
            self.model_refine.last[2].weight.zero_()
            self.model_refine.last[2].bias.zero_()

    def offsets(self, points: torch.Tensor | Sequence[torch.Tensor]):
        k = self.config.up_factor
        dtype = self.model_refine.last[0].weight.dtype
        x, field = voxelize(points, self.config.voxel_size)
        x = x.replace(x.feats.to(dtype))
        out = self.model_refine(x, field)
        if isinstance(points, torch.Tensor):
            return out.reshape(points.shape[0], points.shape[1], k, 3)
        return [o.reshape(-1, k, 3) for o in torch.split(out, field.sizes)]

    def forward(self, points: torch.Tensor | Sequence[torch.Tensor]):
        off = self.offsets(points)
        if isinstance(points, torch.Tensor):
            b, n, k, _ = off.shape
            return (points[:, :, None, :].to(off.dtype) + off).reshape(b, n * k, 3)
        return [(p[:, None, :].to(o.dtype) + o).reshape(-1, 3) for p, o in zip(points, off, strict=True)]
