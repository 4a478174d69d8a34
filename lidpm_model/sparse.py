"""Sparse voxel tensors in plain PyTorch: voxelization, strided coordinate sets and kernel maps.

Conventions (those of MinkowskiEngine, which LiDiff/LiDPM use):

* Coordinates are ``[N, 4]`` int64 rows ``(batch, x, y, z)`` in **stride-1 voxel units** at every stride;
  a tensor at stride ``s`` only holds multiples of ``s``. The coarse voxel of ``c`` is ``floor(c / 2s) * 2s``
  (so -1 -> -2 and 5 -> 4 at stride 2).
* Points map to voxels by ``round(xyz / voxel_size)`` (half to even, as ``torch.round``); a voxel's feature is
  the unweighted mean of its points' features; :meth:`PointField.slice` gives every point its voxel's row, in the
  original point order.
* Rows of a coordinate set are kept sorted by a packed integer key (batch first, then x, y, z), so each
  sample's voxels are contiguous and a set can be searched with ``torch.searchsorted``.

One :class:`CoordinateManager` belongs to one voxelization (one forward pass). It derives the coarser sets on
demand and caches, per coordinate set, the kernel maps that the convolutions of :mod:`lidpm_model.conv` use:

* submanifold 3x3x3 at stride ``s``: for each offset ``o`` in {-1, 0, 1}^3 (index ``k = ix + 3*iy + 9*iz``,
  ``i = o + 1``, **x fastest** as in MinkowskiEngine), the pairs (input row, output row) with
  ``coord_in = coord_out + o*s``; only 13 offsets are searched, the mirrored 13 are the swapped pairs;
* stride-2 down/up between ``s`` and ``2s``: each fine voxel's parent row and its child index
  ``k = ox + 2*oy + 4*oz`` with ``o = (c_fine - c_coarse) / s`` in {0, 1}^3.

Everything is built with torch tensor ops on the device of the input coordinates (CPU or CUDA).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

VOXEL_SIZE = 0.05
"""Voxel edge in metres used by LiDiff/LiDPM (``data.resolution``)."""

MAX_KEY = 2**62
CENTER_OFFSET = 13  # index of (0, 0, 0) among the 27 submanifold offsets


def kernel_offsets(kernel_size: int, device: torch.device | str | None = None) -> torch.Tensor:
    """Offsets ``[K^3, 3]`` (x, y, z) in kernel-index order, x fastest (MinkowskiEngine's order).

    ``kernel_size`` 3 gives offsets -1..1 (k = ix + 3*iy + 9*iz); 2 gives 0..1 (k = ix + 2*iy + 4*iz).
    """
    if kernel_size == 3:
        r = torch.arange(-1, 2, device=device)
    elif kernel_size == 2:
        r = torch.arange(0, 2, device=device)
    elif kernel_size == 1:
        r = torch.zeros(1, dtype=torch.long, device=device)
    else:
        raise ValueError(f"kernel_size must be 1, 2 or 3, got {kernel_size}")
    oz, oy, ox = torch.meshgrid(r, r, r, indexing="ij")  # z slowest, x fastest
    return torch.stack([ox.reshape(-1), oy.reshape(-1), oz.reshape(-1)], dim=1)


CHUNK_ELEMENTS = 1 << 20  # gathered rows x channels per chunk of a submanifold convolution (cache-sized)


class SubmanifoldMap:
    """Kernel map of a 3x3x3 submanifold convolution (center offset excluded).

    ``pairs[j] = (k, in_rows, out_rows)`` per offset; the same pairs concatenated in ``rows_in``/``rows_out``
    with ``segments[j] = (k, start, end)``, so a convolution gathers many offsets at once.
    """

    def __init__(self, pairs: list[tuple[int, torch.Tensor, torch.Tensor]], n: int, device: torch.device):
        self.pairs = pairs
        self.n = n
        self.segments: list[tuple[int, int, int]] = []
        start = 0
        for k, rows_in, _ in pairs:
            self.segments.append((k, start, start + int(rows_in.numel())))
            start += int(rows_in.numel())
        empty = torch.zeros(0, dtype=torch.long, device=device)
        self.rows_in = torch.cat([p[1] for p in pairs]) if pairs else empty
        self.rows_out = torch.cat([p[2] for p in pairs]) if pairs else empty

    def n_pairs(self) -> int:
        """Input-output pairs including the center (= sum of neighbours per voxel incl. itself)."""
        return self.n + int(self.rows_in.numel())

    def chunks(self, width: int) -> list[tuple[int, int, list[tuple[int, int, int]]]]:
        """Groups of whole offsets with at most ``CHUNK_ELEMENTS / width`` pairs (one offset at least):
        ``(start, end, [(k, start_in_chunk, end_in_chunk)])``."""
        limit = max(1, CHUNK_ELEMENTS // max(1, width))
        out: list[tuple[int, int, list[tuple[int, int, int]]]] = []
        cur: list[tuple[int, int, int]] = []
        lo = 0
        for k, a, b in self.segments:
            if cur and b - lo > limit:
                out.append((lo, a, cur))
                cur, lo = [], a
            cur.append((k, a - lo, b - lo))
        if cur:
            out.append((lo, self.segments[-1][2], cur))
        return out


@dataclass
class StrideMap:
    """Fine (stride s) -> coarse (stride 2s) map: ``parent[i]`` coarse row, ``slot[i] = 8*parent[i] + k``.

    :meth:`children` groups the fine rows by their child index k (for one GEMM per k)."""

    parent: torch.Tensor
    slot: torch.Tensor
    n_fine: int
    n_coarse: int
    _children: tuple | None = field(default=None, repr=False)

    def children(self) -> tuple[torch.Tensor, torch.Tensor, list[tuple[int, int, int]]]:
        """``(rows, parents, segments)``: the fine rows ordered by child index k (stable), their coarse rows,
        and ``segments[j] = (k, start, end)`` of each k present."""
        if self._children is None:
            k = self.slot - 8 * self.parent
            order = torch.argsort(k, stable=True)
            counts = torch.bincount(k, minlength=8).tolist()
            segments, start = [], 0
            for kk, c in enumerate(counts):
                if c:
                    segments.append((kk, start, start + int(c)))
                    start += int(c)
            self._children = (order, self.parent[order], segments)
        return self._children


class CoordinateManager:
    """Coordinate sets at strides 1, 2, 4, ... of one voxelization, and their cached kernel maps."""

    def __init__(self, batch_size: int, lo: Sequence[int], hi: Sequence[int], device: torch.device | str):
        """An empty manager for voxels inside the box ``lo..hi`` (stride-1 units); see :meth:`spanning`."""
        self.batch_size = int(batch_size)
        self.device = torch.device(device)
        self._lo = [int(v) for v in lo]
        self._hi = [int(v) for v in hi]
        self._coords: dict[int, torch.Tensor] = {}
        self._keys: dict[int, torch.Tensor] = {}
        self._down: dict[int, StrideMap] = {}
        self._subm: dict[int, SubmanifoldMap] = {}
        self._counts: dict[int, torch.Tensor] = {}
        self.cache: dict = {}  # free slot for per-pass caches of other modules (condition matches)

    @classmethod
    def spanning(cls, coords: torch.Tensor, batch_size: int) -> CoordinateManager:
        """An empty manager whose key grid covers ``coords`` ``[N, 4]``."""
        if coords.ndim != 2 or coords.shape[1] != 4:
            raise ValueError(f"coordinates must be [N, 4] (batch, x, y, z), got {tuple(coords.shape)}")
        if coords.shape[0] == 0:
            raise ValueError("a sparse tensor needs at least one voxel")
        xyz = coords[:, 1:]
        lo, hi = torch.stack([xyz.min(0).values, xyz.max(0).values]).tolist()
        return cls(batch_size, lo, hi, coords.device)

    def set_stride1(self, sorted_keys: torch.Tensor) -> None:
        """Install the stride-1 set from its sorted, unique keys (see :meth:`pack`)."""
        if sorted_keys.numel() > 1 and bool((sorted_keys[1:] <= sorted_keys[:-1]).any()):
            raise ValueError("stride-1 keys must be sorted and unique (duplicate voxel coordinates?)")
        self._keys[1] = sorted_keys
        self._coords[1] = self.unpack(sorted_keys, 1)

    # ---------------------------------------------------------------- packing
    def _grid(self, stride: int) -> tuple[list[int], list[int]]:
        """Lower corner and size of the key grid at ``stride`` (in stride units, one cell of margin)."""
        lo = [v // stride - 1 for v in self._lo]
        dims = [h // stride + 1 - lo_i + 1 for h, lo_i in zip(self._hi, lo, strict=True)]
        if self.batch_size * dims[0] * dims[1] * dims[2] >= MAX_KEY:
            raise ValueError(f"voxel coordinates span {self._lo}..{self._hi}: too large to index")
        return lo, dims

    def pack(self, coords: torch.Tensor, stride: int) -> torch.Tensor:
        """Integer keys of coordinates that are multiples of ``stride``; sorted keys = sorted rows."""
        lo, dims = self._grid(stride)
        g = torch.div(coords[:, 1:], stride, rounding_mode="floor")
        key = coords[:, 0].long()
        for d in range(3):
            key = key * dims[d] + (g[:, d] - lo[d])
        return key

    def unpack(self, keys: torch.Tensor, stride: int) -> torch.Tensor:
        lo, dims = self._grid(stride)
        out = torch.empty(keys.shape[0], 4, dtype=torch.long, device=keys.device)
        rest = keys
        for d in (2, 1, 0):
            out[:, d + 1] = (torch.remainder(rest, dims[d]) + lo[d]) * stride
            rest = torch.div(rest, dims[d], rounding_mode="floor")
        out[:, 0] = rest
        return out

    def neighbour_delta(self, offset: Sequence[int], stride: int) -> int:
        """Key difference of a neighbour ``offset`` (in stride units) at ``stride``."""
        _, dims = self._grid(stride)
        return (offset[0] * dims[1] + offset[1]) * dims[2] + offset[2]

    # ---------------------------------------------------------------- sets
    def has(self, stride: int) -> bool:
        return stride in self._coords

    def coords(self, stride: int) -> torch.Tensor:
        """The ``[N_s, 4]`` coordinates at ``stride`` (a power of two), derived from the finer ones on demand."""
        if stride not in self._coords:
            if stride < 2 or stride & (stride - 1):
                raise ValueError(f"stride must be a power of two, got {stride}")
            self.down_map(stride // 2)
        return self._coords[stride]

    def keys(self, stride: int) -> torch.Tensor:
        self.coords(stride)
        return self._keys[stride]

    def count(self, stride: int) -> int:
        return int(self.coords(stride).shape[0])

    def batch_counts(self, stride: int) -> torch.Tensor:
        """Number of voxels of each sample at ``stride`` (``[batch_size]``)."""
        if stride not in self._counts:
            self._counts[stride] = torch.bincount(self.coords(stride)[:, 0], minlength=self.batch_size)
        return self._counts[stride]

    def batch_slices(self, stride: int) -> list[tuple[int, int]]:
        """Row range ``(start, end)`` of each sample at ``stride`` (rows are sorted by sample)."""
        key = ("batch_slices", stride)
        if key not in self.cache:
            counts = self.batch_counts(stride).tolist()
            starts = [0]
            for c in counts:
                starts.append(starts[-1] + int(c))
            self.cache[key] = list(zip(starts[:-1], starts[1:], strict=True))
        return self.cache[key]

    # ---------------------------------------------------------------- kernel maps
    def down_map(self, stride: int) -> StrideMap:
        """Map from the set at ``stride`` to the set at ``2*stride`` (creating the latter)."""
        if stride not in self._down:
            fine = self.coords(stride)
            g = torch.div(fine[:, 1:], stride, rounding_mode="floor")
            gc = torch.div(g, 2, rounding_mode="floor")
            o = g - 2 * gc
            k = o[:, 0] + 2 * o[:, 1] + 4 * o[:, 2]
            coarse = torch.cat([fine[:, :1], gc * (2 * stride)], dim=1)
            ckeys = self.pack(coarse, 2 * stride)
            uniq, parent = torch.unique(ckeys, sorted=True, return_inverse=True)
            self._keys[2 * stride] = uniq
            self._coords[2 * stride] = self.unpack(uniq, 2 * stride)
            self._down[stride] = StrideMap(parent=parent, slot=parent * 8 + k, n_fine=int(fine.shape[0]),
                                           n_coarse=int(uniq.shape[0]))
        return self._down[stride]

    def submanifold_map(self, stride: int) -> SubmanifoldMap:
        """3x3x3 neighbour pairs at ``stride`` (see the module docstring for the offset order)."""
        if stride not in self._subm:
            keys = self.keys(stride)
            n = int(keys.shape[0])
            offsets = kernel_offsets(3).tolist()
            pairs: list[tuple[int, torch.Tensor, torch.Tensor]] = []
            rows = torch.arange(n, device=keys.device)
            for k, off in enumerate(offsets):
                delta = self.neighbour_delta(off, stride)
                if delta <= 0:
                    continue
                q = keys + delta
                pos = torch.searchsorted(keys, q).clamp_(max=n - 1)
                hit = keys[pos] == q
                out_rows = rows[hit]
                in_rows = pos[hit]
                if out_rows.numel() == 0:
                    continue
                pairs.append((k, in_rows, out_rows))  # out(p) += W[k]^T in(p + o)
                pairs.append((26 - k, out_rows, in_rows))  # mirrored offset -o
            pairs.sort(key=lambda p: p[0])
            self._subm[stride] = SubmanifoldMap(pairs, n, keys.device)
        return self._subm[stride]


class ReplicatedManager(CoordinateManager):
    """``times`` copies of the batch of ``base`` (sample ``b`` of copy ``r`` is sample ``b + r*B``).

    Classifier-free guidance runs the conditional and the unconditional pass over the same points, so every
    coordinate set, stride map and kernel map of the doubled batch is the base one with rows (and keys)
    shifted per copy: derived here instead of searched again. The rows come out exactly as a manager built
    from the concatenated coordinates would order them (samples in batch order)."""

    def __init__(self, base: CoordinateManager, times: int):
        if times < 1:
            raise ValueError(f"times must be at least 1, got {times}")
        super().__init__(base.batch_size * times, base._lo, base._hi, base.device)
        self.base = base
        self.times = int(times)

    def _rows(self, rows: torch.Tensor, n: int) -> torch.Tensor:
        return torch.cat([rows + r * n for r in range(self.times)])

    def set_stride1(self, sorted_keys: torch.Tensor) -> None:
        raise TypeError("a replicated manager takes its sets from its base")

    def coords(self, stride: int) -> torch.Tensor:
        if stride not in self._coords:
            base = self.base.coords(stride)
            b = self.base.batch_size
            copies = []
            for r in range(self.times):
                c = base.clone()
                c[:, 0] += r * b
                copies.append(c)
            _, dims = self._grid(stride)
            span = b * dims[0] * dims[1] * dims[2]  # key = batch * prod(dims) + spatial part
            self._keys[stride] = torch.cat([self.base.keys(stride) + r * span for r in range(self.times)])
            self._coords[stride] = torch.cat(copies)
        return self._coords[stride]

    def down_map(self, stride: int) -> StrideMap:
        if stride not in self._down:
            m = self.base.down_map(stride)
            self.coords(2 * stride)
            self._down[stride] = StrideMap(parent=self._rows(m.parent, m.n_coarse),
                                           slot=self._rows(m.slot, 8 * m.n_coarse),
                                           n_fine=m.n_fine * self.times, n_coarse=m.n_coarse * self.times)
        return self._down[stride]

    def submanifold_map(self, stride: int) -> SubmanifoldMap:
        if stride not in self._subm:
            m = self.base.submanifold_map(stride)
            pairs = [(k, self._rows(i, m.n), self._rows(o, m.n)) for k, i, o in m.pairs]
            self._subm[stride] = SubmanifoldMap(pairs, m.n * self.times, self.device)
        return self._subm[stride]


class SparseTensor:
    """Features ``[N, C]`` on the coordinate set of ``manager`` at ``stride``."""

    __slots__ = ("feats", "stride", "manager")

    def __init__(self, feats: torch.Tensor, stride: int, manager: CoordinateManager):
        if feats.ndim != 2 or feats.shape[0] != manager.count(stride):
            raise ValueError(f"features {tuple(feats.shape)} do not match {manager.count(stride)} voxels "
                             f"at stride {stride}")
        self.feats = feats
        self.stride = stride
        self.manager = manager

    @classmethod
    def from_coords(cls, coords: torch.Tensor, feats: torch.Tensor,
                    batch_size: int | None = None) -> tuple[SparseTensor, torch.Tensor]:
        """A stride-1 tensor from unique integer coordinates ``[N, 4]``. Rows are re-ordered by key; also
        returns ``order`` with tensor row ``i`` = input row ``order[i]``."""
        coords = coords.long()
        bs = int(coords[:, 0].max()) + 1 if batch_size is None else batch_size
        manager = CoordinateManager.spanning(coords, bs)
        keys = manager.pack(coords, 1)
        order = torch.argsort(keys)
        manager.set_stride1(keys[order])
        return cls(feats[order], 1, manager), order

    @property
    def coords(self) -> torch.Tensor:
        return self.manager.coords(self.stride)

    @property
    def batch(self) -> torch.Tensor:
        return self.coords[:, 0]

    @property
    def batch_size(self) -> int:
        return self.manager.batch_size

    @property
    def shape(self) -> torch.Size:
        return self.feats.shape

    def replace(self, feats: torch.Tensor) -> SparseTensor:
        """Same coordinates, new features."""
        return SparseTensor(feats, self.stride, self.manager)

    def __mul__(self, other: torch.Tensor | float) -> SparseTensor:
        return self.replace(self.feats * other)

    def __add__(self, other: SparseTensor) -> SparseTensor:
        _check_same(self, other)
        return self.replace(self.feats + other.feats)

    def __repr__(self) -> str:
        return f"SparseTensor(n={self.feats.shape[0]}, channels={self.feats.shape[1]}, stride={self.stride})"


def _check_same(a: SparseTensor, b: SparseTensor) -> None:
    if a.manager is not b.manager or a.stride != b.stride:
        raise ValueError(f"sparse tensors on different coordinate sets ({a!r}, {b!r})")


def cat(*tensors: SparseTensor) -> SparseTensor:
    """Concatenate features of tensors on the same coordinates (first tensor's channels first)."""
    for t in tensors[1:]:
        _check_same(tensors[0], t)
    return tensors[0].replace(torch.cat([t.feats for t in tensors], dim=1))


@dataclass
class PointField:
    """Points of a voxelization: ``inverse[i]`` is the voxel row of point ``i`` (points in input order)."""

    inverse: torch.Tensor
    sizes: list[int]

    def slice(self, tensor: SparseTensor) -> torch.Tensor:
        """Per-point rows ``[P, C]`` of a stride-1 tensor, in the original point order."""
        if tensor.stride != 1:
            raise ValueError(f"slice needs a stride-1 tensor, got stride {tensor.stride}")
        return tensor.feats[self.inverse]

    def split(self, per_point: torch.Tensor) -> torch.Tensor | list[torch.Tensor]:
        """Per-point rows back to ``[B, N, C]`` when every sample has N points, else a list."""
        if len(set(self.sizes)) == 1:
            return per_point.reshape(len(self.sizes), self.sizes[0], -1)
        return list(torch.split(per_point, self.sizes))


def _flatten(points: torch.Tensor | Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
    if isinstance(points, torch.Tensor):
        if points.ndim != 3:
            raise ValueError(f"points must be [B, N, D] or a list of [N_i, D], got {tuple(points.shape)}")
        b, n, _ = points.shape
        batch = torch.arange(b, device=points.device).repeat_interleave(n)
        return points.reshape(b * n, -1), batch, [n] * b
    parts = list(points)
    if not parts:
        raise ValueError("no point clouds given")
    sizes = [int(p.shape[0]) for p in parts]
    batch = torch.cat([torch.full((s,), i, dtype=torch.long, device=parts[0].device) for i, s in enumerate(sizes)])
    return torch.cat(parts, dim=0), batch, sizes


def voxelize(
    points: torch.Tensor | Sequence[torch.Tensor],
    voxel_size: float = VOXEL_SIZE,
    features: torch.Tensor | Sequence[torch.Tensor] | None = None,
) -> tuple[SparseTensor, PointField]:
    """Voxelize a batch of clouds (``[B, N, 3]`` or a list of ``[N_i, 3]``) at ``voxel_size``.

    Voxel of a point: ``round(xyz / voxel_size)``. Voxel feature: unweighted mean of the point features
    (``features`` in the same layout; default the xyz themselves, as LiDiff/LiDPM). Returns the stride-1
    sparse tensor and the :class:`PointField` that slices voxel rows back to the points.
    """
    xyz, batch, sizes = _flatten(points)
    if xyz.shape[-1] != 3:
        raise ValueError(f"points must have 3 coordinates, got {xyz.shape[-1]}")
    if min(sizes) == 0:
        raise ValueError("every sample needs at least one point")
    if not bool(torch.isfinite(xyz).all()):
        raise ValueError("points contain NaN or infinite coordinates")
    feats = xyz if features is None else _flatten(features)[0]
    if feats.shape[0] != xyz.shape[0]:
        raise ValueError(f"{feats.shape[0]} feature rows for {xyz.shape[0]} points")
    grid = torch.round(xyz / voxel_size).long()
    coords = torch.cat([batch[:, None], grid], dim=1)
    manager = CoordinateManager.spanning(coords, len(sizes))
    keys = manager.pack(coords, 1)
    uniq, inverse = torch.unique(keys, sorted=True, return_inverse=True)
    counts = torch.bincount(inverse, minlength=uniq.shape[0]).to(feats.dtype)
    summed = torch.zeros(uniq.shape[0], feats.shape[1], dtype=feats.dtype, device=feats.device)
    summed = summed.index_add(0, inverse, feats)
    vfeats = summed / counts[:, None]
    manager.set_stride1(uniq)
    return SparseTensor(vfeats, 1, manager), PointField(inverse=inverse, sizes=sizes)


def replicate(x: SparseTensor, field: PointField, times: int) -> tuple[SparseTensor, PointField]:
    """The stride-1 tensor and point field of ``times`` copies of the batch (``voxelize`` of the points
    repeated ``times`` times), sharing ``x``'s coordinate sets and kernel maps (:class:`ReplicatedManager`)."""
    if x.stride != 1:
        raise ValueError(f"replicate needs a stride-1 tensor, got stride {x.stride}")
    manager = ReplicatedManager(x.manager, times)
    n = x.feats.shape[0]
    inverse = torch.cat([field.inverse + r * n for r in range(times)])
    return (SparseTensor(x.feats.repeat(times, 1), 1, manager),
            PointField(inverse=inverse, sizes=list(field.sizes) * times))
