"""Sparse tensor, convolutions and instance norm against dense conv3d / conv_transpose3d / InstanceNorm1d."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from lidpm_model.conv import (
    PointwiseConv,
    StridedConv3d,
    SubmanifoldConv3d,
    TransposedConv3d,
    sparse_conv,
    submanifold_conv,
)
from lidpm_model.norm import SparseInstanceNorm
from lidpm_model.sparse import SparseTensor, kernel_offsets, replicate, voxelize

DT = torch.float64


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def random_coords(seed: int, batch: int = 2, lo: int = -7, hi: int = 7, density: float = 0.25) -> torch.Tensor:
    """Unique random voxel coordinates [N, 4] (batch, x, y, z) in lo..hi-1, including negatives."""
    g = torch.Generator().manual_seed(seed)
    r = torch.arange(lo, hi)
    gx, gy, gz = torch.meshgrid(r, r, r, indexing="ij")
    cells = torch.stack([gx.reshape(-1), gy.reshape(-1), gz.reshape(-1)], 1)
    rows = []
    for b in range(batch):
        keep = torch.rand(len(cells), generator=g) < density
        rows.append(torch.cat([torch.full((int(keep.sum()), 1), b), cells[keep]], 1))
    return torch.cat(rows)


def to_dense(coords: torch.Tensor, feats: torch.Tensor, batch: int, origin: int, unit: int, size: int):
    """Dense [B, C, S, S, S] with voxel c at index (c - origin) / unit."""
    dense = torch.zeros(batch, feats.shape[1], size, size, size, dtype=feats.dtype)
    idx = (coords[:, 1:] - origin) // unit
    assert bool(((coords[:, 1:] - origin) % unit == 0).all()) and bool((idx >= 0).all()) and bool((idx < size).all())
    dense[coords[:, 0], :, idx[:, 0], idx[:, 1], idx[:, 2]] = feats
    return dense


def from_dense(dense: torch.Tensor, coords: torch.Tensor, origin: int, unit: int) -> torch.Tensor:
    idx = (coords[:, 1:] - origin) // unit
    return dense[coords[:, 0], :, idx[:, 0], idx[:, 1], idx[:, 2]]


def dense_kernel(kernel: torch.Tensor, k: int) -> torch.Tensor:
    """(K^3, C_in, C_out) in ME order (x fastest) -> [C_in, C_out, k, k, k] indexed [.., ix, iy, iz]."""
    c_in, c_out = kernel.shape[1:]
    return kernel.reshape(k, k, k, c_in, c_out).permute(3, 4, 2, 1, 0)  # k index = ix + k*iy + k²*iz


def assert_same_grads(sparse_out: torch.Tensor, dense_ref: torch.Tensor, inputs: list[torch.Tensor]) -> None:
    """Gradients of both outputs w.r.t. ``inputs`` agree for one random upstream gradient."""
    upstream = torch.randn_like(dense_ref)
    g_sparse = torch.autograd.grad((sparse_out * upstream).sum(), inputs)
    g_dense = torch.autograd.grad((dense_ref * upstream).sum(), inputs)
    for a, b in zip(g_sparse, g_dense, strict=True):
        torch.testing.assert_close(a, b)


def make_input(seed: int, c_in: int, stride: int = 1, **kw):
    coords = random_coords(seed, **kw)
    g = torch.Generator().manual_seed(seed + 100)
    base, _ = SparseTensor.from_coords(coords, torch.zeros(len(coords), 1, dtype=DT))
    m = base.manager
    n = m.count(stride)
    feats = torch.randn(n, c_in, generator=g, dtype=DT, requires_grad=True)
    return SparseTensor(feats, stride, m), feats


def test_kernel_offset_order_is_x_fastest():
    offs = kernel_offsets(3)
    assert offs[0].tolist() == [-1, -1, -1] and offs[1].tolist() == [0, -1, -1] and offs[3].tolist() == [-1, 0, -1]
    assert offs[13].tolist() == [0, 0, 0] and offs[14].tolist() == [1, 0, 0] and offs[9].tolist() == [-1, -1, 0]
    assert kernel_offsets(2)[1].tolist() == [1, 0, 0] and kernel_offsets(2)[4].tolist() == [0, 0, 1]
    # a one-hot kernel at offset (+1, 0, 0) makes out(p) = in(p + x̂)
    coords = torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]])
    x, order = SparseTensor.from_coords(coords, torch.tensor([[1.0], [2.0], [3.0]], dtype=DT))
    kernel = torch.zeros(27, 1, 1, dtype=DT)
    kernel[14] = 1.0
    out = submanifold_conv(x, kernel)
    by_coord = {tuple(c.tolist()): float(v) for c, v in zip(x.coords[:, 1:], out.feats[:, 0], strict=True)}
    assert by_coord == {(0, 0, 0): 2.0, (1, 0, 0): 0.0, (0, 0, 1): 0.0}


def test_coarse_coordinates_floor_like_minkowski():
    coords = torch.tensor([[0, -1, 5, 0], [0, -2, 4, 1], [0, 3, -3, -4], [1, -1, 5, 0]])
    x, _ = SparseTensor.from_coords(coords, torch.zeros(4, 1))
    c2 = x.manager.coords(2)
    assert sorted(map(tuple, c2.tolist())) == [(0, -2, 4, 0), (0, 2, -4, -4), (1, -2, 4, 0)]
    c4 = x.manager.coords(4)
    ref = {(int(b), *(int(v) for v in np.floor(np.array(c) / 4) * 4)) for b, *c in coords.tolist()}
    assert set(map(tuple, c4.tolist())) == ref
    # rows sorted by batch then x, y, z
    assert c2[:, 0].tolist() == sorted(c2[:, 0].tolist())


@pytest.mark.parametrize("stride,chunk", [(1, None), (2, None), (1, 64)])
def test_submanifold_matches_dense_conv3d(stride, chunk, monkeypatch):
    if chunk is not None:  # many small offset groups instead of one
        monkeypatch.setattr("lidpm_model.sparse.CHUNK_ELEMENTS", chunk)
    x, feats = make_input(1 + stride, 4, stride)
    conv = SubmanifoldConv3d(4, 5).double()
    out = conv(x)
    origin, size = -8, 16 // stride + 1
    dense_in = to_dense(x.coords, feats, 2, origin, stride, size)
    w = dense_kernel(conv.kernel, 3).permute(1, 0, 2, 3, 4)  # [C_out, C_in, ...]
    ref_dense = F.conv3d(dense_in, w, padding=1)
    ref = from_dense(ref_dense, x.coords, origin, stride)
    torch.testing.assert_close(out.feats, ref)
    assert_same_grads(out.feats, ref, [feats, conv.kernel])


@pytest.fixture(params=["dense", "per-child"])
def child_form(request, monkeypatch):
    """Both forms of the stride-2 layers: one GEMM over all 8 child slots, or one GEMM per child index."""
    import lidpm_model.conv as conv

    monkeypatch.setattr(conv, "CHILD_FILL", 0.0 if request.param == "dense" else 9.0)
    return request.param


@pytest.mark.parametrize("stride", [1, 2])
def test_strided_matches_dense_conv3d(stride, child_form):
    x, feats = make_input(3 + stride, 3, stride)
    conv = StridedConv3d(3, 6).double()
    out = conv(x)
    assert out.stride == 2 * stride
    # the coarse set is exactly floor(c / 2s) * 2s of the input voxels
    expect = torch.cat([x.coords[:, :1], torch.div(x.coords[:, 1:], 2 * stride, rounding_mode="floor") * 2 * stride], 1)
    assert set(map(tuple, expect.tolist())) == set(map(tuple, out.coords.tolist()))
    origin = -8  # a multiple of 2s, so dense k2s2 windows coincide with the coarse cells
    size = 16 // stride
    dense_in = to_dense(x.coords, feats, 2, origin, stride, size)
    w = dense_kernel(conv.kernel, 2).permute(1, 0, 2, 3, 4)
    ref_dense = F.conv3d(dense_in, w, stride=2)
    ref = from_dense(ref_dense, out.coords, origin, 2 * stride)
    torch.testing.assert_close(out.feats, ref)
    assert_same_grads(out.feats, ref, [feats, conv.kernel])


@pytest.mark.parametrize("stride", [2, 4])
def test_transposed_matches_dense_conv_transpose3d(stride, child_form):
    x, feats = make_input(5 + stride, 4, stride)
    conv = TransposedConv3d(4, 3).double()
    out = conv(x)
    fine = stride // 2
    assert out.stride == fine and torch.equal(out.coords, x.manager.coords(fine))
    origin = -8
    size = 16 // stride
    dense_in = to_dense(x.coords, feats, 2, origin, stride, size)
    w = dense_kernel(conv.kernel, 2)  # [C_in, C_out, ...] as conv_transpose3d wants
    ref_dense = F.conv_transpose3d(dense_in, w, stride=2)
    ref = from_dense(ref_dense, out.coords, origin, fine)
    torch.testing.assert_close(out.feats, ref)
    assert_same_grads(out.feats, ref, [feats, conv.kernel])


def test_pointwise_and_factory():
    x, feats = make_input(9, 4)
    conv = PointwiseConv(4, 2).double()
    assert conv.kernel.shape == (4, 2)
    torch.testing.assert_close(conv(x).feats, feats @ conv.kernel)
    assert isinstance(sparse_conv(3, 4, 3, 1), SubmanifoldConv3d)
    assert sparse_conv(3, 4, 2, 2).kernel.shape == (8, 3, 4)
    with pytest.raises(ValueError, match="unsupported"):
        sparse_conv(3, 4, 3, 2)


def test_submanifold_gradcheck():
    x, feats = make_input(11, 2, batch=1, lo=-2, hi=2, density=0.5)
    kernel = torch.randn(27, 2, 2, dtype=DT, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f, k: submanifold_conv(x.replace(f), k).feats, (feats, kernel))


def test_voxelize_averages_and_slices_in_point_order():
    g = torch.Generator().manual_seed(0)
    pts = [torch.rand(300, 3, generator=g, dtype=DT) * 0.4 - 0.2, torch.rand(200, 3, generator=g, dtype=DT) * 0.3]
    st, field = voxelize(pts, voxel_size=0.05)
    sliced = field.slice(st)
    assert sliced.shape == (500, 3)
    # reference with numpy: round half to even, unweighted mean per (batch, voxel)
    allp = torch.cat(pts).numpy()
    b = np.repeat([0, 1], [300, 200])
    keys = np.concatenate([b[:, None], np.round(allp / 0.05).astype(np.int64)], 1)
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    means = np.zeros((len(uniq), 3))
    np.add.at(means, inv, allp)
    means /= np.bincount(inv)[:, None]
    np.testing.assert_allclose(sliced.numpy(), means[inv], rtol=0, atol=1e-12)
    assert len(uniq) == st.feats.shape[0]
    assert set(map(tuple, uniq.tolist())) == set(map(tuple, st.coords.tolist()))
    # round half to even as torch.round / LiDiff's torch.round(xyz / 0.05)
    st2, _ = voxelize(torch.tensor([[[0.25, 0.75, -0.25]]], dtype=DT), voxel_size=0.5)
    assert st2.coords.tolist() == [[0, 0, 2, 0]]
    split = field.split(sliced)
    assert isinstance(split, list) and split[1].shape == (200, 3)


def test_instance_norm_matches_per_sample_loop():
    coords = random_coords(13, batch=3)
    coords = torch.cat([coords, torch.tensor([[3, 0, 0, 0]])])  # sample 3: a single voxel
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(len(coords), 6, generator=g, dtype=DT) * 3 + 1
    x, _ = SparseTensor.from_coords(coords, feats)
    norm = SparseInstanceNorm(6).double()
    with torch.no_grad():
        norm.instance_norm.weight.uniform_(0.5, 1.5)
        norm.instance_norm.bias.uniform_(-1, 1)
    f = x.feats.detach().requires_grad_(True)
    out = norm(x.replace(f)).feats
    parts, ref_in = [], f.detach().clone().requires_grad_(True)
    for b in range(4):
        rows = ref_in[x.batch == b]
        if rows.shape[0] == 1:
            parts.append(rows)  # MinkIN: a single voxel passes through
        else:
            parts.append(norm.instance_norm(rows.T[None])[0].T)
    ref = torch.cat(parts)
    torch.testing.assert_close(out, ref)
    single = x.batch == 3
    assert torch.equal(out[single], f[single])
    up = torch.randn_like(out)
    torch.testing.assert_close(torch.autograd.grad((out * up).sum(), f)[0],
                               torch.autograd.grad((ref * up).sum(), ref_in)[0])


def test_kernel_maps_are_cached_per_coordinate_set():
    x, _ = make_input(17, 2)
    m = x.manager
    assert m.submanifold_map(1) is m.submanifold_map(1)
    assert m.down_map(1) is m.down_map(1)
    # submanifold pairs are symmetric: offset k and 26 - k are mirror images
    pairs = {k: (i, o) for k, i, o in m.submanifold_map(1).pairs}
    for k, (i, o) in pairs.items():
        assert torch.equal(pairs[26 - k][0], o) and torch.equal(pairs[26 - k][1], i)


def test_replicated_batch_equals_voxelizing_the_copies():
    """CFG's doubled batch: sets, keys, stride maps and kernel maps derived from one voxelization equal those
    of voxelizing the concatenated copies, at every stride."""
    g = torch.Generator().manual_seed(21)
    pts = [torch.randn(700, 3, generator=g, dtype=DT) * 0.6, torch.randn(500, 3, generator=g, dtype=DT) * 0.4]
    x, field = voxelize(pts)
    rx, rfield = replicate(x, field, 3)
    dx, dfield = voxelize(pts * 3)
    torch.testing.assert_close(rx.feats, dx.feats)
    assert torch.equal(rfield.inverse, dfield.inverse) and rfield.sizes == dfield.sizes
    rm, dm = rx.manager, dx.manager
    assert rm.batch_size == dm.batch_size == 6
    for stride in (1, 2, 4, 8, 16):
        assert torch.equal(rm.coords(stride), dm.coords(stride)), stride
        assert torch.equal(rm.keys(stride), dm.keys(stride)), stride
        assert torch.equal(rm.batch_counts(stride), dm.batch_counts(stride))
        a, b = rm.submanifold_map(stride), dm.submanifold_map(stride)
        assert [k for k, _, _ in a.pairs] == [k for k, _, _ in b.pairs] and a.n == b.n
        assert torch.equal(a.rows_in, b.rows_in) and torch.equal(a.rows_out, b.rows_out)
        da, db = rm.down_map(stride), dm.down_map(stride)
        assert torch.equal(da.parent, db.parent) and torch.equal(da.slot, db.slot)
        assert (da.n_fine, da.n_coarse) == (db.n_fine, db.n_coarse)
    assert rm.submanifold_map(1) is rm.submanifold_map(1)
    w = torch.randn(27, 3, 5, generator=g, dtype=DT)
    torch.testing.assert_close(submanifold_conv(rx, w).feats, submanifold_conv(dx, w).feats)


def test_autocast_cpu_bfloat16_runs_close():
    x, feats = make_input(19, 8)
    conv = SubmanifoldConv3d(8, 8)
    xf = x.replace(feats.detach().float().requires_grad_(True))
    ref = conv(xf).feats
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = conv(xf).feats
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), ref, atol=0.1, rtol=0.05)
    out.float().sum().backward()
    assert xf.feats.grad is not None and xf.feats.grad.dtype == torch.float32
    assert conv.kernel.grad.dtype == torch.float32
