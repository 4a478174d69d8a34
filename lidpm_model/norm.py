"""Per-sample instance normalization of sparse tensors (LiDPM's ``MinkIN``) and a sparse ReLU.

:class:`SparseInstanceNorm` normalizes each channel of each sample over that sample's voxels (biased variance,
``eps`` and affine parameters of its ``instance_norm`` attribute, a ``torch.nn.InstanceNorm1d(c, affine=True)``,
so state-dict keys are ``...instance_norm.weight|bias`` as upstream). There are no running statistics; train and
eval behave the same.

A sample with a single voxel passes through unchanged (no normalization, no affine). Upstream ``MinkIN`` returns
the whole input unchanged when *every* sample has one voxel (the all-zero condition of classifier-free
guidance); doing it per sample gives the same result there and lets a conditional and an unconditional sample
share one batch. Statistics are computed in float32 at least (also under autocast).
"""

from __future__ import annotations

import torch
from torch import nn

from .sparse import SparseTensor


class SparseInstanceNorm(nn.Module):
    def __init__(self, num_features: int, eps: float = 1e-5):
        super().__init__()
        self.num_features = num_features
        self.instance_norm = nn.InstanceNorm1d(num_features, eps=eps, affine=True)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(instance_norm(x.feats, x.batch, x.manager.batch_counts(x.stride),
                                       self.instance_norm.weight, self.instance_norm.bias, self.instance_norm.eps))


def instance_norm(feats: torch.Tensor, batch: torch.Tensor, counts: torch.Tensor, weight: torch.Tensor | None,
                  bias: torch.Tensor | None, eps: float = 1e-5) -> torch.Tensor:
    """Normalize rows ``feats [N, C]`` per sample (``batch [N]``, ``counts [B]`` rows per sample)."""
    dtype = feats.dtype
    with torch.autocast(feats.device.type, enabled=False):
        x = feats.float() if dtype in (torch.float16, torch.bfloat16) else feats
        n_b = counts.clamp(min=1).to(x.dtype)[:, None]
        zeros = x.new_zeros(counts.shape[0], x.shape[1])
        mean = zeros.index_add(0, batch, x) / n_b
        centred = x - mean.index_select(0, batch)
        var = zeros.index_add(0, batch, centred * centred) / n_b
        y = centred * torch.rsqrt(var + eps).index_select(0, batch)
        if weight is not None:
            y = y * weight.to(x.dtype)
        if bias is not None:
            y = y + bias.to(x.dtype)
        single = (counts == 1).index_select(0, batch)
        y = torch.where(single[:, None], x, y)
    return y.to(dtype)


class SparseReLU(nn.Module):
    """ReLU on the features (``MinkowskiReLU``)."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(torch.relu(x.feats))

