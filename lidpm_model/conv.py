"""Sparse 3-D convolutions on :class:`~lidpm_model.sparse.SparseTensor` (no bias), MinkowskiEngine semantics.

Kernels are parameters named ``kernel`` of shape ``(K, C_in, C_out)`` (``(C_in, C_out)`` for 1x1), so that
MinkowskiEngine state dicts load unchanged. Kernel index ``k`` follows MinkowskiEngine: **x fastest**,
``k = ix + K*iy + K^2*iz`` with ``i = offset - min offset`` (see :func:`lidpm_model.sparse.kernel_offsets`).

* :class:`SubmanifoldConv3d` (k=3, s=1): ``out(p) = sum_k W[k]^T in(p + o_k*s)`` over the voxels present,
  output on the input coordinates: gather the neighbour rows of a group of offsets -> one mm per offset ->
  one ``index_add`` per group (a custom autograd function that keeps only the input and the kernel).
* :class:`StridedConv3d` (k=2, s=2): coarse voxel ``q = floor(c / 2s) * 2s`` reads its children
  ``q + o_k*s``, ``o_k`` in {0, 1}^3.
* :class:`TransposedConv3d` (k=2, s=2): fine voxel ``q + o_k*s`` receives ``W[k]^T f(q)``; the output is the
  finer coordinate set the manager already holds (the encoder's), as ``MinkowskiConvolutionTranspose``.

  Both stride-2 layers take one of two forms. With many children per coarse voxel: one dense GEMM over all 8
  child slots of every coarse voxel (missing children are zero rows, or computed and dropped). With few (fewer
  than :data:`CHILD_FILL` of 8 on average; a noised cloud has 1-4): one GEMM per child index k over the
  gathered rows of the children present, which does only the needed FLOPs (the dense form does 8 / fill times
  as many). The two give the same values up to float32 round-off.
* :class:`PointwiseConv` (k=1, s=1): a matrix product.

Under CUDA autocast the submanifold function computes in the autocast dtype; gradients come back in the
dtypes of the input and the kernel.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .sparse import CENTER_OFFSET, SparseTensor, StrideMap, SubmanifoldMap

CHILD_FILL = 4.0
"""Stride-2 layers use one GEMM per child index when the coarse voxels hold fewer children than this on average."""


def _autocast_dtype(t: torch.Tensor) -> torch.dtype | None:
    kind = t.device.type
    if kind in ("cuda", "cpu", "xpu") and torch.is_autocast_enabled(kind):
        return torch.get_autocast_dtype(kind)
    return None


def _match(w: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
    """The kernel in the features' dtype, unless autocast will cast both for the product."""
    return w if _autocast_dtype(feats) is not None else w.to(feats.dtype)


class _SubmanifoldFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, feats: torch.Tensor, kernel: torch.Tensor, kmap: SubmanifoldMap) -> torch.Tensor:
        dtype = _autocast_dtype(feats)
        ctx.in_dtype, ctx.k_dtype = feats.dtype, kernel.dtype
        with torch.autocast(feats.device.type, enabled=False):
            if dtype is not None:
                feats, kernel = feats.to(dtype), kernel.to(dtype)
            elif kernel.dtype != feats.dtype:
                kernel = kernel.to(feats.dtype)
            c_out = kernel.shape[2]
            out = feats @ kernel[CENTER_OFFSET]
            for lo, hi, segs in kmap.chunks(feats.shape[1] + c_out):
                gathered = feats.index_select(0, kmap.rows_in[lo:hi])
                prod = gathered.new_empty(hi - lo, c_out)
                for k, a, b in segs:
                    torch.mm(gathered[a:b], kernel[k], out=prod[a:b])
                out.index_add_(0, kmap.rows_out[lo:hi], prod)
        ctx.save_for_backward(feats, kernel)
        ctx.kmap = kmap
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):
        feats, kernel = ctx.saved_tensors
        kmap: SubmanifoldMap = ctx.kmap
        need_f, need_k = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_f = grad_k = None
        with torch.autocast(grad.device.type, enabled=False):
            grad = grad.to(feats.dtype).contiguous()
            if need_f:
                grad_f = grad @ kernel[CENTER_OFFSET].T
            if need_k:
                grad_k = torch.zeros_like(kernel)
                grad_k[CENTER_OFFSET] = feats.T @ grad
            c_in = feats.shape[1]
            for lo, hi, segs in kmap.chunks(c_in + grad.shape[1]):
                g = grad.index_select(0, kmap.rows_out[lo:hi])
                gathered = feats.index_select(0, kmap.rows_in[lo:hi]) if need_k else None
                back = g.new_empty(hi - lo, c_in) if need_f else None
                for k, a, b in segs:
                    if need_f:
                        torch.mm(g[a:b], kernel[k].T, out=back[a:b])
                    if need_k:
                        torch.mm(gathered[a:b].T, g[a:b], out=grad_k[k])
                if need_f:
                    grad_f.index_add_(0, kmap.rows_in[lo:hi], back)
        if grad_f is not None:
            grad_f = grad_f.to(ctx.in_dtype)
        if grad_k is not None:
            grad_k = grad_k.to(ctx.k_dtype)
        return grad_f, grad_k, None


def submanifold_conv(x: SparseTensor, kernel: torch.Tensor) -> SparseTensor:
    """3x3x3 submanifold convolution of ``x`` with ``kernel`` ``(27, C_in, C_out)``."""
    if kernel.shape[0] != 27 or kernel.shape[1] != x.feats.shape[1]:
        raise ValueError(f"kernel {tuple(kernel.shape)} does not fit {x!r}")
    kmap = x.manager.submanifold_map(x.stride)
    return x.replace(_SubmanifoldFn.apply(x.feats, kernel, kmap))


def _per_child(gathered: torch.Tensor, kernel: torch.Tensor, segments: list[tuple[int, int, int]]) -> torch.Tensor:
    """``gathered[a:b] @ kernel[k]`` for every child segment ``(k, a, b)``, stacked in segment order."""
    if not torch.is_grad_enabled() or not (gathered.requires_grad or kernel.requires_grad):
        if _autocast_dtype(gathered) is None:
            out = gathered.new_empty(gathered.shape[0], kernel.shape[2])
            for k, a, b in segments:
                torch.mm(gathered[a:b], kernel[k], out=out[a:b])
            return out
    return torch.cat([gathered[a:b] @ kernel[k] for k, a, b in segments])


def _sparse_children(m: StrideMap) -> bool:
    return m.n_fine < CHILD_FILL * m.n_coarse


def strided_conv(x: SparseTensor, kernel: torch.Tensor) -> SparseTensor:
    """k=2, s=2 convolution of ``x`` (stride s) onto the coarse set at stride 2s; ``kernel`` ``(8, C_in, C_out)``."""
    c_in = x.feats.shape[1]
    if kernel.shape[0] != 8 or kernel.shape[1] != c_in:
        raise ValueError(f"kernel {tuple(kernel.shape)} does not fit {x!r}")
    m = x.manager.down_map(x.stride)
    if _sparse_children(m):  # out(q) = sum over the children present of W[k]^T f(child)
        rows, parents, segments = m.children()
        prod = _per_child(x.feats.index_select(0, rows), _match(kernel, x.feats), segments)
        acc = torch.float32 if prod.dtype in (torch.float16, torch.bfloat16) else prod.dtype  # sum as a GEMM would
        out = prod.new_zeros(m.n_coarse, kernel.shape[2], dtype=acc).index_add_(0, parents, prod.to(acc))
        return SparseTensor(out.to(prod.dtype), 2 * x.stride, x.manager)
    buf = x.feats.new_zeros(m.n_coarse * 8, c_in).index_copy(0, m.slot, x.feats)
    w = _match(kernel.reshape(8 * c_in, kernel.shape[2]), buf)
    out = buf.reshape(m.n_coarse, 8 * c_in) @ w
    return SparseTensor(out, 2 * x.stride, x.manager)


def transposed_conv(x: SparseTensor, kernel: torch.Tensor) -> SparseTensor:
    """k=2, s=2 transposed convolution of ``x`` (stride 2s) onto the cached set at stride s."""
    if x.stride < 2 or not x.manager.has(x.stride // 2):
        raise ValueError(f"no finer coordinate set to transpose {x!r} onto")
    c_in, c_out = x.feats.shape[1], kernel.shape[2]
    if kernel.shape[0] != 8 or kernel.shape[1] != c_in:
        raise ValueError(f"kernel {tuple(kernel.shape)} does not fit {x!r}")
    m = x.manager.down_map(x.stride // 2)
    if _sparse_children(m):  # each fine voxel: W[k]^T f(parent), computed for the children present only
        rows, parents, segments = m.children()
        prod = _per_child(x.feats.index_select(0, parents), _match(kernel, x.feats), segments)
        out = prod.new_empty(m.n_fine, c_out).index_copy_(0, rows, prod)
        return SparseTensor(out, x.stride // 2, x.manager)
    w = _match(kernel.permute(1, 0, 2).reshape(c_in, 8 * c_out), x.feats)
    children = (x.feats @ w).reshape(m.n_coarse * 8, c_out)
    return SparseTensor(children.index_select(0, m.slot), x.stride // 2, x.manager)


def pointwise_conv(x: SparseTensor, kernel: torch.Tensor) -> SparseTensor:
    """1x1 convolution; ``kernel`` ``(C_in, C_out)``."""
    return x.replace(x.feats @ _match(kernel, x.feats))


class _SparseConvBase(nn.Module):
    kernel_volume = 27
    op = staticmethod(submanifold_conv)
    """The convolution function ``op(x, kernel)`` of the subclass."""

    def __init__(self, in_channels: int, out_channels: int, transposed: bool = False):
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        shape = (in_channels, out_channels) if self.kernel_volume == 1 else \
            (self.kernel_volume, in_channels, out_channels)
        self.kernel = nn.Parameter(torch.empty(shape))
        self._transposed = transposed
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Uniform in ±1/sqrt(fan), fan = channels feeding one output times the kernel volume."""
        fan = (self.out_channels if self._transposed else self.in_channels) * self.kernel_volume
        bound = 1.0 / math.sqrt(fan)
        with torch.no_grad():
            self.kernel.uniform_(-bound, bound)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel={tuple(self.kernel.shape)}"

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.op(x, self.kernel)


class SubmanifoldConv3d(_SparseConvBase):
    """3x3x3, stride 1, output on the input coordinates (``MinkowskiConvolution(k=3, s=1)``)."""

    kernel_volume = 27
    op = staticmethod(submanifold_conv)


class StridedConv3d(_SparseConvBase):
    """2x2x2, stride 2 (``MinkowskiConvolution(k=2, s=2)``)."""

    kernel_volume = 8
    op = staticmethod(strided_conv)


class TransposedConv3d(_SparseConvBase):
    """2x2x2, stride 2 transposed, onto the cached finer set (``MinkowskiConvolutionTranspose(k=2, s=2)``)."""

    kernel_volume = 8
    op = staticmethod(transposed_conv)

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__(in_channels, out_channels, transposed=True)


class PointwiseConv(_SparseConvBase):
    """1x1, stride 1 (``MinkowskiConvolution(k=1, s=1)``; kernel ``(C_in, C_out)``)."""

    kernel_volume = 1
    op = staticmethod(pointwise_conv)


def sparse_conv(in_channels: int, out_channels: int, kernel_size: int, stride: int = 1) -> _SparseConvBase:
    """The convolution module for ``(kernel_size, stride)`` in (3, 1), (2, 2), (1, 1)."""
    kinds = {(3, 1): SubmanifoldConv3d, (2, 2): StridedConv3d, (1, 1): PointwiseConv}
    if (kernel_size, stride) not in kinds:
        raise ValueError(f"unsupported sparse convolution kernel_size={kernel_size} stride={stride}; "
                         f"supported: {sorted(kinds)}")
    return kinds[kernel_size, stride](in_channels, out_channels)
