"""The MinkUNet building blocks of LiDPM (reference.md §3.2), on :mod:`lidpm_model.sparse` tensors.

Submodule names and indices follow upstream (``net.0`` conv, ``net.1`` norm, ``net.2`` ReLU, ...;
``downsample.0``/``.1``), so state-dict keys line up with the official checkpoints. ``norm`` is the
normalization class: :class:`SparseInstanceNorm` (LiDPM's ``MinkIN``, the default) or :class:`SparseBatchNorm`
(LiDiff's ``MinkowskiBatchNorm``, used by the refinement network).
"""

from __future__ import annotations

import torch
from torch import nn

from .conv import PointwiseConv, StridedConv3d, SubmanifoldConv3d, TransposedConv3d
from .norm import SparseInstanceNorm, SparseReLU
from .sparse import SparseTensor

Norm = type[nn.Module]


def stem(in_channels: int, channels: int, norm: Norm = SparseInstanceNorm) -> nn.Sequential:
    """Conv(in, c, 3) Norm ReLU Conv(c, c, 3) Norm ReLU at stride 1."""
    return nn.Sequential(
        SubmanifoldConv3d(in_channels, channels), norm(channels), SparseReLU(),
        SubmanifoldConv3d(channels, channels), norm(channels), SparseReLU(),
    )


class ConvBlock(nn.Module):
    """``BasicConvolutionBlock``: Conv(i, o, k=2, s=2) -> Norm -> ReLU."""

    conv_type: type[nn.Module] = StridedConv3d

    def __init__(self, in_channels: int, out_channels: int, norm: Norm = SparseInstanceNorm):
        super().__init__()
        self.net = nn.Sequential(self.conv_type(in_channels, out_channels), norm(out_channels), SparseReLU())

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.net(x)


class DeconvBlock(ConvBlock):
    """``BasicDeconvolutionBlock``: transposed Conv(i, o, k=2, s=2) -> Norm -> ReLU."""

    conv_type = TransposedConv3d


class ResidualBlock(nn.Module):
    """ReLU(net(x) + downsample(x)); net = Conv3 Norm ReLU Conv3 Norm; downsample = identity or Conv1 Norm."""

    def __init__(self, in_channels: int, out_channels: int, norm: Norm = SparseInstanceNorm):
        super().__init__()
        self.net = nn.Sequential(
            SubmanifoldConv3d(in_channels, out_channels), norm(out_channels), SparseReLU(),
            SubmanifoldConv3d(out_channels, out_channels), norm(out_channels),
        )
        if in_channels == out_channels:
            self.downsample = nn.Sequential()
        else:
            self.downsample = nn.Sequential(PointwiseConv(in_channels, out_channels),
                                            norm(out_channels))
        self.relu = SparseReLU()

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.relu(self.net(x) + self.downsample(x))


def down_stage(in_channels: int, out_channels: int, norm: Norm = SparseInstanceNorm) -> nn.Sequential:
    """Encoder stage: ConvBlock(in, in) to stride 2s, Res(in, out), Res(out, out)."""
    return nn.Sequential(ConvBlock(in_channels, in_channels, norm), ResidualBlock(in_channels, out_channels, norm),
                         ResidualBlock(out_channels, out_channels, norm))


def up_stage(in_channels: int, out_channels: int, skip_channels: int,
             norm: Norm = SparseInstanceNorm) -> nn.ModuleList:
    """Decoder stage: [DeconvBlock(in, out), Sequential(Res(out + skip, out), Res(out, out))]."""
    return nn.ModuleList([
        DeconvBlock(in_channels, out_channels, norm),
        nn.Sequential(ResidualBlock(out_channels + skip_channels, out_channels, norm),
                      ResidualBlock(out_channels, out_channels, norm)),
    ])


def add_trunk(module: nn.Module, channels: list[int], norm: Norm) -> None:
    """Register the MinkUNet trunk both networks share on ``module``: ``stage1..4`` (down, ``channels[0..4]``)
    and ``up1..4`` (up, skip from the encoder stage of the same stride), in upstream's order."""
    cs = channels
    for k in range(4):
        setattr(module, f"stage{k + 1}", down_stage(cs[k], cs[k + 1], norm))
    for k in range(4):
        setattr(module, f"up{k + 1}", up_stage(cs[4 + k], cs[5 + k], cs[3 - k], norm))


def up_step(stage: nn.ModuleList, y: SparseTensor, skip: SparseTensor) -> SparseTensor:
    """One decoder stage (:func:`up_stage`): deconvolve ``y``, concatenate the encoder's ``skip`` features, the
    two residual blocks."""
    deconv, blocks = stage
    up = deconv(y)
    return blocks(up.replace(torch.cat([up.feats, skip.feats.to(up.feats.dtype)], dim=1)))
