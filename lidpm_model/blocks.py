"""The MinkUNet building blocks of LiDPM (reference.md §3.2), on :mod:`lidpm_model.sparse` tensors.

Submodule names and indices follow upstream (``net.0`` conv, ``net.1`` norm, ``net.2`` ReLU, ...;
``downsample.0``/``.1``), so state-dict keys line up with the official checkpoints. ``norm`` is the
normalization class: :class:`SparseInstanceNorm` (LiDPM's ``MinkIN``, the default) or :class:`SparseBatchNorm`
(LiDiff's ``MinkowskiBatchNorm``, used by the refinement network).
"""

from __future__ import annotations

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

    def __init__(self, in_channels: int, out_channels: int, norm: Norm = SparseInstanceNorm):
        super().__init__()
        self.net = nn.Sequential(StridedConv3d(in_channels, out_channels), norm(out_channels),
                                 SparseReLU())

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.net(x)


class DeconvBlock(nn.Module):
    """``BasicDeconvolutionBlock``: transposed Conv(i, o, k=2, s=2) -> Norm -> ReLU."""

    def __init__(self, in_channels: int, out_channels: int, norm: Norm = SparseInstanceNorm):
        super().__init__()
        self.net = nn.Sequential(TransposedConv3d(in_channels, out_channels), norm(out_channels),
                                 SparseReLU())

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.net(x)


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
