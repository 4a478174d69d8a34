"""Pure geometry for building completion datasets: transforms, crops, voxel dedupe, map merging, the
viewpoint mask, a spatial index of the map, farthest-point and uniform sampling, the ground disc.

Every function takes arrays and returns arrays; nothing here reads files, logs or knows about zarr.
Conventions (LiDiff / LiDPM, see reference.md §2.4-2.6):

- points are float32 ``(N, 3)`` metres; poses are float64 ``(4, 4)`` lidar-to-world;
- arithmetic on coordinates is done in float64 and the results are rounded to float32 once;
- range bounds are strict (``min < d < max``), ``d`` is the Euclidean norm of x, y, z;
- voxel keys are ``floor(coord / voxel)`` of the stored float32 coordinates, so any key can be recomputed
  from the stored points.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

#: Bits per axis in a packed voxel key; keys cover +-2**20 voxels (+-104 km at 0.1 m).
KEY_BITS = 21
_KEY_OFFSET = 1 << (KEY_BITS - 1)
_KEY_MASK = (1 << KEY_BITS) - 1


# ----------------------------------------------------------------------------- transforms and filters
def transform(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """``pose @ [p, 1]`` for every row of ``points`` (N, >=3); float64 (N, 3).

    Written per output column (``r0 * x + r1 * y + r2 * z + t``): a fixed evaluation order, and much faster
    than a BLAS matmul on N x 3 (which can be 10x slower on small CPUs)."""
    return _transform(points, pose, np.float64)


def _transform(points: np.ndarray, pose: np.ndarray, out_dtype) -> np.ndarray:
    """:func:`transform` computed in float64, written (rounded once) as ``out_dtype``."""
    p = np.asarray(points)
    pose = np.asarray(pose, dtype=np.float64)
    x, y, z = (p[:, k].astype(np.float64) for k in range(3))
    out = np.empty((len(p), 3), dtype=out_dtype)
    for k in range(3):
        r = pose[k]
        out[:, k] = r[0] * x + r[1] * y + r[2] * z + r[3]
    return out


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (``R.T``, ``-R.T @ t``)."""
    pose = np.asarray(pose, dtype=np.float64)
    inv = np.eye(4)
    inv[:3, :3] = pose[:3, :3].T
    inv[:3, 3] = -pose[:3, :3].T @ pose[:3, 3]
    return inv


def to_world(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Lidar-frame points to float32 world coordinates."""
    return _transform(points, pose, np.float32)


def to_lidar(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World points to float32 coordinates in the lidar frame of ``pose``."""
    return _transform(points, invert_pose(pose), np.float32)


def ranges(points: np.ndarray) -> np.ndarray:
    """Euclidean norm of x, y, z (float64; ``(x*x + y*y) + z*z``, column by column: no float64 copy of the
    whole (N, 4) scan)."""
    p = np.asarray(points)
    s = np.zeros(len(p), dtype=np.float64)
    for k in range(3):
        c = p[:, k].astype(np.float64)
        c *= c
        s += c
    return np.sqrt(s, out=s)


def range_mask(points: np.ndarray, min_range: float | None = None, max_range: float | None = None) -> np.ndarray:
    """``min_range < d < max_range`` (either bound may be None)."""
    d = ranges(points)
    keep = np.ones(len(d), dtype=bool)
    if min_range is not None:
        keep &= d > min_range
    if max_range is not None:
        keep &= d < max_range
    return keep


def z_mask(points: np.ndarray, min_z: float) -> np.ndarray:
    """``z > min_z``."""
    return np.asarray(points)[:, 2] > min_z


def within(points: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    """Euclidean (x, y, z) distance to ``center`` strictly below ``radius`` (squared, in float64)."""
    p = np.asarray(points)
    c = np.asarray(center, dtype=np.float64)
    d2 = np.zeros(len(p), dtype=np.float64)
    for k in range(3):  # column by column: no (N, 3) float64 temporaries
        d = p[:, k].astype(np.float64)
        d -= c[k]
        d *= d
        d2 += d
    return d2 < radius * radius


# ----------------------------------------------------------------------------- voxel keys and dedupe
def voxel_coords(points: np.ndarray, voxel: float) -> np.ndarray:
    """Integer voxel coordinates ``floor(p / voxel)`` (int64, N x 3), computed in float64."""
    return np.floor(np.asarray(points, dtype=np.float64)[:, :3] / voxel).astype(np.int64)


def pack_keys(coords: np.ndarray) -> np.ndarray:
    """Pack int64 (N, 3) voxel coordinates into one sortable int64 per row (x major, then y, then z)."""
    c = np.asarray(coords, dtype=np.int64) + _KEY_OFFSET
    if len(c) and (c.min() < 0 or c.max() > _KEY_MASK):
        raise ValueError(f"voxel coordinates outside +-2**{KEY_BITS - 1}; points too far from the origin")
    return (c[:, 0] << (2 * KEY_BITS)) | (c[:, 1] << KEY_BITS) | c[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pack_keys`."""
    k = np.asarray(keys, dtype=np.int64)
    out = np.stack([(k >> (2 * KEY_BITS)) & _KEY_MASK, (k >> KEY_BITS) & _KEY_MASK, k & _KEY_MASK], axis=1)
    return out - _KEY_OFFSET


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """``pack_keys(voxel_coords(points, voxel))``, computed column by column (same values, ~3x faster)."""
    p = np.asarray(points)
    if len(p) == 0:
        return np.zeros(0, dtype=np.int64)
    lo = np.floor(np.float64(p[:, :3].min()) / voxel)
    hi = np.floor(np.float64(p[:, :3].max()) / voxel)
    if lo < -_KEY_OFFSET or hi > _KEY_MASK - _KEY_OFFSET:
        raise ValueError(f"voxel coordinates outside +-2**{KEY_BITS - 1}; points too far from the origin")
    key = None
    for k in range(3):
        c = p[:, k].astype(np.float64)
        c /= voxel
        np.floor(c, out=c)
        ck = c.astype(np.int64)
        ck += _KEY_OFFSET
        if key is None:
            key = ck
        else:
            key <<= KEY_BITS
            key |= ck
    return key


def first_per_voxel(keys: np.ndarray) -> np.ndarray:
    """Index of the first row of every distinct key, ordered by key (one original point per voxel)."""
    keys = np.asarray(keys)
    if len(keys) == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(keys, kind="stable")  # stable: among equal keys the earliest row comes first
    sk = keys[order]
    first = np.ones(len(sk), dtype=bool)
    first[1:] = sk[1:] != sk[:-1]
    return order[first]


@dataclass
class MapPart:
    """A deduplicated piece of a map: one point per voxel, rows sorted by voxel key.

    ``points`` are float32 world coordinates (the transformed input points, not voxel centres), ``labels``
    the raw semantic ids of those points.
    """

    keys: np.ndarray  # (M,) int64, strictly increasing
    points: np.ndarray  # (M, 3) float32
    labels: np.ndarray  # (M,) uint16
    intensity: np.ndarray | None = None  # (M,) float32: the kept points' intensities, when the scans had them

    def __len__(self) -> int:
        return len(self.keys)

    @staticmethod
    def empty() -> MapPart:
        return MapPart(np.zeros(0, np.int64), np.zeros((0, 3), np.float32), np.zeros(0, np.uint16))

    @property
    def nbytes(self) -> int:
        extra = 0 if self.intensity is None else self.intensity.nbytes
        return self.keys.nbytes + self.points.nbytes + self.labels.nbytes + extra


def static_points(points: np.ndarray, semantic: np.ndarray, min_range: float,
                  label_min: int = 1, label_max: int = 252) -> np.ndarray:
    """Mask of the map filter: ``label_min < sem < label_max`` and range > ``min_range`` (x, y, z)."""
    sem = np.asarray(semantic)
    return (sem > label_min) & (sem < label_max) & range_mask(points, min_range=min_range)


def dedupe(points_world: np.ndarray, labels: np.ndarray, voxel: float,
           intensity: np.ndarray | None = None) -> MapPart:
    """Keep the first point of every ``voxel`` cell (rows in input order), with its label and intensity.

    A row whose voxel equals the previous row's cannot be the first of its voxel, so such rows are dropped
    before sorting (scans are ordered along the sweep: this about halves the sort)."""
    pts = np.ascontiguousarray(points_world, dtype=np.float32)
    keys = voxel_keys(pts, voxel)
    labels = np.asarray(labels, dtype=np.uint16)
    inten = None if intensity is None else np.asarray(intensity, dtype=np.float32)
    if len(keys) > 1:
        run = np.empty(len(keys), dtype=bool)
        run[0] = True
        np.not_equal(keys[1:], keys[:-1], out=run[1:])
        if not run.all():
            keys, pts, labels = keys[run], pts[run], labels[run]
            inten = None if inten is None else inten[run]
    idx = first_per_voxel(keys)
    return MapPart(keys[idx], pts[idx], labels[idx], None if inten is None else inten[idx])


def merge_parts(first: MapPart, second: MapPart) -> MapPart:
    """Union of two parts; where both hold a voxel, ``first`` wins (it covers earlier scans).

    Because each part keeps the earliest point of each of its voxels, merging parts of consecutive scan
    ranges in order gives, for every voxel, the earliest point of the whole range, however the scans were
    chunked.
    """
    if len(first) == 0:
        return second
    if len(second) == 0:
        return first
    keys = np.concatenate([first.keys, second.keys])
    order = np.argsort(keys, kind="stable")  # two sorted runs: a linear merge, first's rows before second's
    sk = keys[order]
    del keys
    keep = np.ones(len(sk), dtype=bool)
    np.not_equal(sk[1:], sk[:-1], out=keep[1:])
    sel = order[keep]
    del order
    out_keys = sk[keep]
    del sk, keep
    # gather straight from both parts (no concatenated copies of the points)
    from_first = sel < len(first)
    points = np.empty((len(sel), 3), dtype=np.float32)
    labels = np.empty(len(sel), dtype=np.uint16)
    points[from_first] = first.points[sel[from_first]]
    labels[from_first] = first.labels[sel[from_first]]
    rest = sel[~from_first] - len(first)
    points[~from_first] = second.points[rest]
    labels[~from_first] = second.labels[rest]
    inten = None
    if first.intensity is not None and second.intensity is not None:
        inten = np.empty(len(sel), dtype=np.float32)
        inten[from_first] = first.intensity[sel[from_first]]
        inten[~from_first] = second.intensity[rest]
    return MapPart(out_keys, points, labels, inten)


def tree_merge(parts: list[MapPart]) -> MapPart:
    """Merge parts given in scan order pairwise, level by level (a balanced reduction tree)."""
    parts = list(parts)
    if not parts:
        return MapPart.empty()
    while len(parts) > 1:
        nxt = [merge_parts(parts[k], parts[k + 1]) for k in range(0, len(parts) - 1, 2)]
        if len(parts) % 2:
            nxt.append(parts[-1])
        parts = nxt
    return parts[0]


class StreamingMerge:
    """Merge parts arriving in scan order while holding at most ~log2(n) partial maps (a binary counter:
    two partial maps of equal rank are merged as soon as both exist)."""

    def __init__(self) -> None:
        self._stack: list[tuple[int, MapPart]] = []

    def push(self, part: MapPart) -> None:
        rank = 0
        while self._stack and self._stack[-1][0] == rank:
            _, older = self._stack.pop()
            part = merge_parts(older, part)
            rank += 1
        self._stack.append((rank, part))

    def result(self) -> MapPart:
        out = MapPart.empty()
        for _, part in reversed(self._stack):  # newest to oldest: older parts take precedence
            out = merge_parts(part, out)
        return out

    @property
    def nbytes(self) -> int:
        return sum(p.nbytes for _, p in self._stack)


def merge_stream(parts: Iterable[MapPart]) -> MapPart:
    m = StreamingMerge()
    for p in parts:
        m.push(p)
    return m.result()


# ----------------------------------------------------------------------------- spatial index of the map
@dataclass
class CellIndex:
    """Points sorted by square x/y columns of ``cell`` metres; column ``keys[k]`` holds rows
    ``offsets[k]:offsets[k+1]``. A query touches only the columns near the query point."""

    cell: float
    keys: np.ndarray  # (C,) int64 packed (cx, cy), increasing
    offsets: np.ndarray  # (C+1,) int64

    def ranges_near(self, center: np.ndarray, radius: float) -> list[tuple[int, int]]:
        """Row ranges ``[start, stop)`` covering every point whose x/y lies within ``radius`` of
        ``center`` (a superset: whole columns); adjacent ranges are joined."""
        c = np.asarray(center, dtype=np.float64)
        lo = np.floor((c[:2] - radius) / self.cell).astype(np.int64)
        hi = np.floor((c[:2] + radius) / self.cell).astype(np.int64)
        out: list[tuple[int, int]] = []
        for cx in range(int(lo[0]), int(hi[0]) + 1):
            a = np.searchsorted(self.keys, _pack2(cx, lo[1]), side="left")
            b = np.searchsorted(self.keys, _pack2(cx, hi[1]), side="right")
            if b > a:
                s, e = int(self.offsets[a]), int(self.offsets[b])
                if out and out[-1][1] == s:
                    out[-1] = (out[-1][0], e)
                else:
                    out.append((s, e))
        return out


def _pack2(cx, cy):
    return ((np.asarray(cx, dtype=np.int64) + _KEY_OFFSET) << KEY_BITS) | (np.asarray(cy, dtype=np.int64) + _KEY_OFFSET)


def cell_order(points: np.ndarray, cell: float) -> tuple[np.ndarray, CellIndex]:
    """A stable permutation sorting ``points`` by x/y column, and the index of the sorted points."""
    c = np.floor(np.asarray(points, dtype=np.float64)[:, :2] / cell).astype(np.int64)
    k = _pack2(c[:, 0], c[:, 1])
    order = np.argsort(k, kind="stable")
    sk = k[order]
    if len(sk):
        starts = np.flatnonzero(np.r_[True, sk[1:] != sk[:-1]])
        keys = sk[starts]
        offsets = np.r_[starts, len(sk)].astype(np.int64)
    else:
        keys, offsets = np.zeros(0, np.int64), np.zeros(1, np.int64)
    return order, CellIndex(float(cell), keys, offsets)


# ----------------------------------------------------------------------------- viewpoint mask
def viewpoint_mask(scan: np.ndarray, query: np.ndarray, voxel: float = 10.0) -> np.ndarray:
    """Which ``query`` points fall in a ``voxel``-metre cell occupied by a ``scan`` point.

    Same grid as ``open3d.geometry.VoxelGrid.create_from_point_cloud(scan, voxel)`` followed by
    ``check_if_included(query)`` (the LiDiff/LiDPM viewpoint mask): the grid origin is the scan's minimum
    bound minus half a voxel, and a point's cell is ``floor((p - origin) / voxel)`` in float64.
    """
    q = np.asarray(query)
    s = np.asarray(scan, dtype=np.float64)[:, :3]
    if len(s) == 0 or len(q) == 0:
        return np.zeros(len(q), dtype=bool)
    origin = s.min(axis=0) - 0.5 * voxel
    sc = np.floor((s - origin) / voxel).astype(np.int64)
    shape = sc.max(axis=0) + 1
    occ = np.zeros(int(np.prod(shape)), dtype=bool)
    occ[(sc[:, 0] * shape[1] + sc[:, 1]) * shape[2] + sc[:, 2]] = True
    flat = np.zeros(len(q), dtype=np.int64)
    inside = np.ones(len(q), dtype=bool)
    for k in range(3):  # column by column: the same float64 arithmetic, fewer passes
        c = q[:, k].astype(np.float64)
        c -= origin[k]
        c /= voxel
        np.floor(c, out=c)
        inside &= c >= 0
        inside &= c < shape[k]
        np.clip(c, 0, shape[k] - 1, out=c)
        if k:
            flat *= shape[k]
        flat += c.astype(np.int64)
    out = np.zeros(len(q), dtype=bool)
    out[inside] = occ[flat[inside]]
    return out


# ----------------------------------------------------------------------------- farthest point sampling
class _Grid3:
    """Points bucketed in cubes of ``h`` metres (sorted by cube), with the largest current FPS distance of
    every occupied cube, for finding the points a new pick can bring closer."""

    def __init__(self, p: np.ndarray, h: float):
        self.h = h
        self.lo = p.min(axis=0)
        c = np.floor((p - self.lo) / h).astype(np.int64)
        self.n = c.max(axis=0) + 1
        key = (c[:, 0] * self.n[1] + c[:, 1]) * self.n[2] + c[:, 2]
        self.order = np.argsort(key, kind="stable")
        sk = key[self.order]
        self.sorted_keys = sk
        starts = np.flatnonzero(np.r_[True, sk[1:] != sk[:-1]])
        self.cell_start = np.r_[starts, len(sk)]
        self.cell_of = np.repeat(np.arange(len(starts)), np.diff(self.cell_start))
        ck = sk[starts]
        nz, ny = self.n[2], self.n[1]
        ijk = np.stack([ck // (ny * nz), (ck // nz) % ny, ck % nz], axis=1)
        eps = 1e-6 * (1.0 + float(np.abs(p).max()))  # cube bounds widened: membership used rounded floats
        self.cell_lo = self.lo + h * ijk - eps
        self.cell_hi = self.lo + h * (ijk + 1) + eps
        self.cellmax = np.zeros(len(starts))

    def reset_max(self, dist: np.ndarray) -> None:
        self.cellmax = np.maximum.reduceat(dist, self.cell_start[:-1])

    def refresh_max(self, dist: np.ndarray, cells: np.ndarray) -> None:
        if len(cells) == 0:
            return
        bounds = np.empty(2 * len(cells), dtype=np.int64)
        bounds[0::2] = self.cell_start[cells]
        bounds[1::2] = self.cell_start[cells + 1]
        ext = np.append(dist, 0.0)  # reduceat needs every index < len
        self.cellmax[cells] = np.maximum.reduceat(ext, bounds)[0::2]

    def cells_near(self, q: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(query id, cell) for every occupied cube within the box of half-size ``r[j]`` around ``q[j]``."""
        h, n = self.h, self.n
        c0 = np.maximum(np.floor((q - r[:, None] - self.lo) / h).astype(np.int64), 0)
        c1 = np.minimum(np.floor((q + r[:, None] - self.lo) / h).astype(np.int64), n - 1)
        nx = c1[:, 0] - c0[:, 0] + 1
        ny = c1[:, 1] - c0[:, 1] + 1
        nrun = nx * ny
        qid = np.repeat(np.arange(len(q)), nrun)
        k = np.arange(int(nrun.sum())) - np.repeat(np.cumsum(nrun) - nrun, nrun)
        ix = c0[qid, 0] + k // ny[qid]
        iy = c0[qid, 1] + k % ny[qid]
        base = (ix * n[1] + iy) * n[2]
        start = np.searchsorted(self.sorted_keys, base + c0[qid, 2])
        stop = np.searchsorted(self.sorted_keys, base + c1[qid, 2] + 1)
        has = stop > start
        qid, start, stop = qid[has], start[has], stop[has]
        first, last = self.cell_of[start], self.cell_of[stop - 1]
        return _expand_runs(qid, first, last - first + 1)


def _expand_runs(qid: np.ndarray, start: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    qq = np.repeat(qid, length)
    pos = np.arange(int(length.sum())) - np.repeat(np.cumsum(length) - length - start, length)
    return qq, pos


def _sqd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared distances ``(dx*dx + dy*dy) + dz*dz`` in float64: the same rounding as ``(d*d).sum(-1)`` (and
    open3d's), without numpy's slow reduction over a length-3 axis."""
    d = a - b
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    out = x * x
    out += y * y
    out += z * z
    return out


def _independent_picks(pc: np.ndarray, val0: np.ndarray, orig: np.ndarray, tau: float):
    """Exact FPS restricted to candidates whose value exceeds ``tau`` (nothing else can be picked before the
    maximum falls to ``tau``). Candidates that cannot affect each other are picked together: a candidate is
    picked as soon as no live neighbour outranks it (value, then lower original index), which is exactly
    the order the sequential algorithm would reach it. Returns (candidate rows, values at pick time)."""
    from scipy.spatial import cKDTree

    live0 = val0 > tau
    if not live0.any():
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    r = float(np.sqrt(val0[live0].max()))
    pairs = cKDTree(pc).query_pairs(r * (1 + 1e-9) + 1e-12, output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    sq = _sqd(pc[i], pc[j])
    near = sq < np.maximum(val0[i], val0[j])  # only then can a pick of one lower the other
    i, j, sq = i[near], j[near], sq[near]
    ei, ej, es = np.r_[i, j], np.r_[j, i], np.r_[sq, sq]
    val = val0.copy()
    picked = np.zeros(len(val), dtype=bool)
    rank = np.empty(len(val), dtype=np.int64)
    rows, vals = [], []
    while True:
        live = (val > tau) & ~picked
        if not live.any():
            break
        rank[np.lexsort((orig, -val))] = np.arange(len(val))
        beaten = live[ei] & live[ej] & (rank[ej] < rank[ei])
        blocked = np.zeros(len(val), dtype=bool)
        blocked[ei[beaten]] = True
        now = live & ~blocked
        w = np.flatnonzero(now)
        rows.append(w)
        vals.append(val[w])
        picked[w] = True
        m = now[ei]
        np.minimum.at(val, ej[m], es[m])
    return np.concatenate(rows), np.concatenate(vals)


def farthest_point_indices(points: np.ndarray, n: int, start: int = 0, batch: int = 512,
                           cube: float = 0.5) -> np.ndarray:
    """Indices (increasing) of the points chosen by farthest-point sampling, starting at ``start``.

    Exactly the selection of the textbook algorithm that ``open3d``'s ``farthest_point_down_sample`` runs
    (float64 squared distances; on ties the lowest index wins; fewer than ``n`` indices when the cloud has
    fewer distinct points), computed much faster: each round takes the ``batch`` points farthest from the
    current selection, picks among them every point the sequential algorithm would pick before the
    maximum falls to the best remaining non-candidate, then updates only the points near the new picks
    (a point can only get closer to a new pick lying within its current distance).
    """
    p0 = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float64)
    total = len(p0)
    if total == 0 or n <= 0:
        return np.zeros(0, dtype=np.int64)
    if n >= total:  # every distinct point; of equal points the lowest index (ties go to the lowest index)
        _, first = np.unique(p0, axis=0, return_index=True)
        return np.sort(first)
    grid = _Grid3(p0, cube)
    orig = grid.order  # sorted position -> original index
    p = p0[orig]
    dist = _sqd(p, p0[start])
    grid.reset_max(dist)
    chosen = [np.array([start], dtype=np.int64)]
    count, last = 1, 1
    while count < min(n, total):
        b = min(batch, total - 1)
        part = np.argpartition(dist, total - b - 1)
        cand = part[total - b:]
        tau = dist[part[total - b - 1]]
        if dist[cand].max() <= 0:
            break  # every point coincides with a chosen one: the sequential algorithm repeats index 0
        cand = cand[np.argsort(orig[cand])]
        cval = dist[cand]
        limit = min(n, total) - count
        if last < 16:  # early rounds: the candidates crowd one region; pick one at a time
            picks, pval = _sequential_picks(p, dist, cand, cval, orig, tau, limit)
        else:
            rows, pval = _independent_picks(p[cand], cval, orig[cand], tau)
            if len(rows) == 0:
                picks, pval = _global_pick(dist, orig)
            else:
                picks = cand[rows]
                if len(picks) > limit:  # the sequence is non-increasing in value, ties by lower index
                    keep = np.lexsort((orig[picks], -pval))[:limit]
                    picks, pval = picks[keep], pval[keep]
        last = len(picks)
        _update(p, dist, grid, picks, pval)
        chosen.append(orig[picks])
        count += len(picks)
    return np.unique(np.concatenate(chosen))


def _global_pick(dist: np.ndarray, orig: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = dist.max()
    tied = np.flatnonzero(dist == m)
    return np.array([tied[np.argmin(orig[tied])]]), np.array([m])


def _sequential_picks(p, dist, cand, cval, orig, tau, limit):
    pc = p[cand]
    cval = cval.copy()
    picks, pval = [], []
    while len(picks) < limit:
        k = int(cval.argmax())
        v = cval[k]
        if not v > tau:
            break
        picks.append(int(cand[k]))
        pval.append(v)
        np.minimum(cval, _sqd(pc, pc[k]), out=cval)
    if not picks:  # a non-candidate ties with the best candidate: resolve on the whole cloud
        return _global_pick(dist, orig)
    return np.array(picks), np.array(pval)


def _update(p, dist, grid, picks, pval) -> None:
    """Lower ``dist`` with the new picks. A point can only get closer to a pick lying within its current
    distance, so only cubes whose nearest corner is closer than both the pick's value and the cube's own
    largest distance are visited."""
    q = p[picks]
    r = np.sqrt(pval) * (1 + 1e-9) + 1e-9
    qid, cell = grid.cells_near(q, r)
    s = q[qid]
    gap = np.maximum(grid.cell_lo[cell] - s, 0.0) + np.maximum(s - grid.cell_hi[cell], 0.0)
    mind = _sqd(gap, 0.0)
    keep = (mind < grid.cellmax[cell]) & (mind < pval[qid])
    qid, cell = qid[keep], cell[keep]
    length = grid.cell_start[cell + 1] - grid.cell_start[cell]
    per_pick = np.bincount(qid, weights=length, minlength=len(picks))
    dense = per_pick > 0.1 * len(p)
    if dense.any():  # huge early balls: a dense pass is cheaper than gathering
        for k in np.flatnonzero(dense):
            np.minimum(dist, _sqd(p, q[k]), out=dist)
        sparse = ~dense[qid]
        qid, cell, length = qid[sparse], cell[sparse], length[sparse]
    qq, pos = _expand_runs(qid, grid.cell_start[cell], length)
    d = _sqd(p[pos], q[qq])
    lower = d < dist[pos]
    np.minimum.at(dist, pos[lower], d[lower])
    if dense.any():
        grid.reset_max(dist)
    else:
        grid.refresh_max(dist, np.unique(grid.cell_of[pos[lower]]))


#: Farthest-point sampling implementations: ``exact`` (this module; open3d's selection point for point) and
#: ``fpsample`` (fpsample's bucket/KD-line "QuickFPS", height 7: another 18K selection of the same coverage,
#: ~4x faster than ``exact`` on a 120K scan; see benchmarks/history/RESULTS-to-2026-12-25.md, build).
FPS_METHODS: tuple[str, ...] = ("exact", "fpsample")
_KDLINE_HEIGHT = 7


def fps_sample(points: np.ndarray, n: int, method: str = "exact") -> np.ndarray:
    """Exactly ``n`` points by farthest-point sampling (in index order); a cloud with fewer distinct points
    gives all of them, tiled to ``n`` (LiDiff tiles before open3d's FPS, which then returns only the
    distinct points). ``method`` is one of :data:`FPS_METHODS`; clouds of at most ``n`` or 128 points
    always take the exact path."""
    if method not in FPS_METHODS:
        raise ValueError(f"unknown FPS method {method!r}; use one of {', '.join(FPS_METHODS)}")
    pts = np.asarray(points, dtype=np.float32)[:, :3]
    if len(pts) == 0:
        raise ValueError("cannot sample an empty cloud")
    if method == "fpsample" and len(pts) > max(n, 2**_KDLINE_HEIGHT):
        import fpsample

        idx = np.sort(fpsample.bucket_fps_kdline_sampling(np.ascontiguousarray(pts), n, h=_KDLINE_HEIGHT,
                                                          start_idx=0).astype(np.int64))
    else:
        idx = farthest_point_indices(pts, n)
        if len(idx) < n:
            idx = np.resize(idx, n)
    return np.ascontiguousarray(pts[idx])


def uniform_sample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """LiDiff's uniform sampling: a random permutation, tiled ``ceil(n / N)`` times, cut to ``n``."""
    pts = np.asarray(points, dtype=np.float32)[:, :3]
    if len(pts) == 0:
        raise ValueError("cannot sample an empty cloud")
    perm = rng.permutation(len(pts))
    reps = -(-n // len(pts))
    return np.ascontiguousarray(pts[np.tile(perm, reps)[:n]])


def ground_disc(n: int, radius: float, height: float, rng: np.random.Generator) -> np.ndarray:
    """LiDPM's ground disc: ``n`` points uniform in area (``r = sqrt(U(0, radius**2))``) at ``z = -height``."""
    theta = rng.uniform(0.0, 2 * np.pi, n)
    r = np.sqrt(rng.uniform(0.0, radius * radius, n))
    return np.stack([r * np.cos(theta), r * np.sin(theta), np.full(n, -height)], axis=1).astype(np.float32)


def scan_rng(base_seed: int, sequence: str | int, scan: int, stream: int = 0) -> np.random.Generator:
    """A generator that depends only on (seed, sequence, scan, stream): order- and scheduler-independent."""
    return np.random.default_rng([int(base_seed), int(sequence), int(scan), int(stream)])


def iter_chunks(n: int, size: int) -> Iterator[tuple[int, int]]:
    """``[start, stop)`` ranges of ``size`` covering ``range(n)``."""
    for s in range(0, n, size):
        yield s, min(n, s + size)
