"""Per-sample instance normalization of sparse tensors (LiDPM's ``MinkIN``), batch normalization (LiDiff's
``MinkowskiBatchNorm``) and a sparse ReLU.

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
        return x.replace(instance_norm(x.feats, x.manager.batch_slices(x.stride), self.instance_norm.weight,
                                       self.instance_norm.bias, self.instance_norm.eps))


def instance_norm(feats: torch.Tensor, slices: list[tuple[int, int]], weight: torch.Tensor | None,
                  bias: torch.Tensor | None, eps: float = 1e-5) -> torch.Tensor:
    """Normalize rows ``feats [N, C]`` per sample; sample ``b`` owns rows ``slices[b] = (start, end)``.

    Without autograd (inference) every sample is written into one output in place: the same operations, so the
    same values, without the temporaries and the final concatenation."""
    dtype = feats.dtype
    with torch.autocast(feats.device.type, enabled=False):
        x = feats.float() if dtype in (torch.float16, torch.bfloat16) else feats
        w = None if weight is None else weight.to(x.dtype)
        b = None if bias is None else bias.to(x.dtype)
        in_place = not torch.is_grad_enabled() or not any(t is not None and t.requires_grad for t in (x, w, b))
        y = torch.empty_like(x) if in_place else None
        parts = []
        for start, end in slices:
            xs = x[start:end]
            if end - start <= 1:  # empty, or one voxel: passes through (MinkIN)
                if in_place:
                    y[start:end] = xs
                else:
                    parts.append(xs)
                continue
            mean = xs.mean(0)
            centred = torch.sub(xs, mean, out=y[start:end]) if in_place else xs - mean
            scale = torch.rsqrt((centred * centred).mean(0) + eps)  # biased variance, as InstanceNorm1d
            if w is not None:
                scale = scale * w
            if in_place:
                if b is not None:
                    torch.addcmul(b, centred, scale, out=centred)
                else:
                    centred.mul_(scale)
            else:
                parts.append(torch.addcmul(b, centred, scale) if b is not None else centred * scale)
        if not in_place:
            y = parts[0] if len(parts) == 1 else torch.cat(parts)
    return y.to(dtype)


class SparseBatchNorm(nn.Module):
    """``MinkowskiBatchNorm``: a ``torch.nn.BatchNorm1d`` (attribute ``bn``, so state-dict keys are
    ``...bn.weight|bias|running_mean|running_var|num_batches_tracked``) over the rows of the whole batch.
    Train mode normalizes with the batch's statistics and updates the running ones; eval mode uses the
    running statistics (LiDiff's refinement network)."""

    def __init__(self, num_features: int, eps: float = 1e-5, momentum: float = 0.1):
        super().__init__()
        self.num_features = num_features
        self.bn = nn.BatchNorm1d(num_features, eps=eps, momentum=momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(self.bn(x.feats))


class SparseReLU(nn.Module):
    """ReLU on the features (``MinkowskiReLU``)."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(torch.relu(x.feats))

