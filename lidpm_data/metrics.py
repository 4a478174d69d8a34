"""Scene-completion metrics with LiDiff's definitions (after its IoU fix), on sparse voxel keys.

Every metric compares a predicted cloud with a ground-truth cloud, both ``(N, 3)`` in metres in the scan frame:

- **Chamfer distance** ``cd``: ``(mean NN distance gt->pred + mean NN distance pred->gt) / 2``, Euclidean (not
  squared). Nearest neighbours come from ``scipy.spatial.cKDTree`` (exact search, ``eps=0``); the distances
  equal open3d's ``PointCloud.compute_point_cloud_distance`` (checked in the tests).
- **JSD** ``jsd_3d`` / ``jsd_bev``: 0.5 m histograms over ``[-50, 50]^3`` with ``np.histogramdd`` semantics
  (points outside dropped, a point on the right edge in the last bin). 3D on point counts; BEV on voxel occupancy
  (counts clipped to 1) summed over z. The value is ``scipy.spatial.distance.jensenshannon`` (natural log, a
  *distance*) of the normalized histograms. Only occupied cells are stored: empty cells add 0 to the divergence.
- **Voxel IoU** ``iou_0.5`` / ``iou_0.2`` / ``iou_0.1``: occupancy of v-metre voxels anchored at -50 inside
  ``[-50, 50]^3`` (the same histogramdd bins), ``TP / (TP + FP + FN + 1e-15)``. Per scan, and over a dataset from
  TP/FP/FN summed over all scans (:class:`MetricsAccumulator`). Voxels are int64 keys, never a dense grid.
- **Precision / recall / F-score** in percent for tau in ``linspace(0.05, 0.10, 100)``: P = share of predicted
  points within tau of the GT, R = share of GT points within tau of the prediction, F = 2PR/(P+R) (0 when P or R
  is 0); each curve is summarized by its Simpson-normalized area (``scipy.integrate.simpson``). Over a dataset the
  curves are averaged over scans first (as LiDiff does).

IoU values are fractions (LiDiff's code); the papers print them x100. Metrics that need a non-empty cloud
(CD, JSD, P/R/F) are NaN for an empty prediction or GT; IoU counts are always defined.

:func:`ground_truth_for_scan` and :func:`protocol_pair` apply LiDiff's evaluation protocol (``eval_path.py``) to
one scan of a store: the GT is cut from the sequence map, the prediction cropped to 50 m.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .geometry import viewpoint_mask  # open3d VoxelGrid semantics (origin = scan min bound - voxel / 2)

MAX_RANGE = 50.0
"""Half extent of the evaluated cube and range limit of the protocol (m)."""
JSD_VOXEL = 0.5
"""Bin size of the JSD histograms (m)."""
IOU_VOXEL_SIZES = (0.5, 0.2, 0.1)
"""Voxel sizes of the IoU (m)."""
PR_THRESHOLDS = np.linspace(0.05, 0.10, 100)
"""Distance thresholds tau of precision / recall / F-score (m)."""
GT_Z_MIN, GT_Z_MAX = -4.0, 4.4
"""Height band of the ground truth in the scan frame (m), open interval."""
VIEWPOINT_VOXEL = 10.0
"""Voxel size of the viewpoint mask (m): GT points must share a 10 m voxel with a scan point."""
IOU_EPS = 1e-15
"""Added to the IoU union, as LiDiff does (an empty union gives 0, not NaN)."""

METRIC_KEYS = ("cd", "jsd_3d", "jsd_bev", "iou_0.5", "iou_0.2", "iou_0.1", "precision", "recall", "fscore")
"""Keys of :func:`evaluate_pair` (and of the dataset summary), in display order."""


def _iou_key(v: float) -> str:
    return f"iou_{v:g}"


def _xyz(points: np.ndarray, name: str) -> np.ndarray:
    """float64 (N, 3) view of the first three columns; refuses wrong shapes and non-finite coordinates."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"{name}: expected an (N, 3) array of points, got shape {arr.shape}")
    xyz = np.ascontiguousarray(arr[:, :3], dtype=np.float64)
    if not np.isfinite(xyz).all():
        raise ValueError(f"{name}: {int((~np.isfinite(xyz).all(axis=1)).sum())} points are NaN/Inf")
    return xyz


# ---------------------------------------------------------------------------------------------------------------
# Voxel keys with np.histogramdd semantics
# ---------------------------------------------------------------------------------------------------------------


def grid_bins(voxel_size: float, half_extent: float = MAX_RANGE) -> tuple[int, np.ndarray]:
    """Number of bins per axis and the bin edges, exactly as LiDiff calls ``np.histogramdd``.

    ``bins = int(2 * half_extent / voxel_size)`` and ``edges = linspace(-half_extent, half_extent, bins + 1)``.
    """
    n = int(2 * half_extent / voxel_size)
    if n < 1:
        raise ValueError(f"voxel size {voxel_size} is larger than the cube of half extent {half_extent}")
    return n, np.linspace(-half_extent, half_extent, n + 1)


def axis_bins(x: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Bin index of each coordinate (any shape) under histogramdd rules; -1 outside ``[edges[0], edges[-1]]``.

    Bin k holds ``edges[k] <= x < edges[k+1]``; the last bin also holds ``x == edges[-1]``. The index is found with
    ``floor((x - e0) / step)`` and then corrected against the actual edges, so values exactly on an edge land where
    ``np.searchsorted(edges, x, 'right')`` (histogramdd's own rule) puts them.
    """
    n = len(edges) - 1
    x = np.asarray(x, dtype=np.float64)
    step = (edges[-1] - edges[0]) / n
    t = (x - edges[0]) / step
    k = np.floor(t)
    np.clip(k, 0, n - 1, out=k)
    k = k.astype(np.int64)
    # The float estimate can only be wrong for values within rounding error of an edge: settle those (a tiny
    # subset) against the actual edges, stepping until every index satisfies edges[k] <= x < edges[k + 1].
    near = np.abs(t - np.rint(t)) < 1e-6
    if near.any():
        xs, ks = x[near], k[near]
        while True:
            down = (xs < edges[ks]) & (ks > 0)
            up = (xs >= edges[ks + 1]) & (ks < n - 1)
            if not (down.any() or up.any()):
                break
            ks -= down
            ks += up
        k[near] = ks
    k[(x < edges[0]) | (x > edges[-1])] = -1
    return k


def voxel_keys(points: np.ndarray, voxel_size: float, half_extent: float = MAX_RANGE) -> np.ndarray:
    """int64 key of the histogramdd voxel of every point inside the cube (points outside are dropped).

    ``key = (ix * n + iy) * n + iz`` with ``n = int(2 * half_extent / voxel_size)``: sorted keys follow the C order
    of the flattened dense histogram, and ``key // n`` is the BEV column ``ix * n + iy``.
    """
    return _keys_of(_xyz(points, "points"), voxel_size, half_extent)


def _keys_of(xyz: np.ndarray, voxel_size: float, half_extent: float = MAX_RANGE) -> np.ndarray:
    n, edges = grid_bins(voxel_size, half_extent)
    k = axis_bins(xyz, edges)  # (N, 3), all axes at once
    k = k[(k >= 0).all(axis=1)]
    return (k[:, 0] * n + k[:, 1]) * n + k[:, 2]


@dataclass(frozen=True)
class SparseHistogram:
    """A histogramdd over the cube stored as its occupied cells: sorted unique ``keys`` and their ``counts``."""

    keys: np.ndarray
    counts: np.ndarray
    bins: int

    @classmethod
    def of(cls, points: np.ndarray, voxel_size: float, half_extent: float = MAX_RANGE) -> SparseHistogram:
        keys, counts = np.unique(voxel_keys(points, voxel_size, half_extent), return_counts=True)
        return cls(keys, counts.astype(np.int64), grid_bins(voxel_size, half_extent)[0])

    def bev(self) -> SparseHistogram:
        """Occupied voxels per (x, y) column: counts clipped to 1, summed over z (keys are ``ix * n + iy``)."""
        cols, counts = np.unique(self.keys // self.bins, return_counts=True)
        return SparseHistogram(cols, counts.astype(np.int64), self.bins)

    def to_dense(self, bev: bool = False) -> np.ndarray:
        """The dense array (for tests and pictures; 200^3 float64 at 0.5 m is 64 MB)."""
        shape = (self.bins, self.bins) if bev else (self.bins,) * 3
        out = np.zeros(int(np.prod(shape)), np.float64)
        out[self.keys] = self.counts
        return out.reshape(shape)


def _aligned(a: SparseHistogram, b: SparseHistogram) -> tuple[np.ndarray, np.ndarray]:
    """Counts of both histograms on the union of their occupied cells, in key (= dense C) order."""
    union = np.union1d(a.keys, b.keys)
    va = np.zeros(len(union), np.float64)
    vb = np.zeros(len(union), np.float64)
    va[np.searchsorted(union, a.keys)] = a.counts
    vb[np.searchsorted(union, b.keys)] = b.counts
    return va, vb


def jsd_of_histograms(gt: SparseHistogram, pred: SparseHistogram) -> float:
    """``jensenshannon(gt / gt.sum(), pred / pred.sum())`` over the occupied cells (NaN if either is empty)."""
    from scipy.spatial.distance import jensenshannon

    if len(gt.keys) == 0 or len(pred.keys) == 0:
        return math.nan
    g, p = _aligned(gt, pred)
    return float(jensenshannon(g / g.sum(), p / p.sum()))


def jsd_3d(pred: np.ndarray, gt: np.ndarray, voxel_size: float = JSD_VOXEL) -> float:
    """JS distance between the 0.5 m point-count histograms of prediction and GT."""
    return jsd_of_histograms(SparseHistogram.of(gt, voxel_size), SparseHistogram.of(pred, voxel_size))


def jsd_bev(pred: np.ndarray, gt: np.ndarray, voxel_size: float = JSD_VOXEL) -> float:
    """JS distance between the BEV histograms (occupied 0.5 m voxels per column) of prediction and GT."""
    return jsd_of_histograms(SparseHistogram.of(gt, voxel_size).bev(), SparseHistogram.of(pred, voxel_size).bev())


# ---------------------------------------------------------------------------------------------------------------
# Voxel IoU
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class IoUCounts:
    """Occupied-voxel confusion counts at one voxel size."""

    tp: int = 0
    fp: int = 0
    fn: int = 0

    @property
    def iou(self) -> float:
        return self.tp / (self.tp + self.fp + self.fn + IOU_EPS)

    def __add__(self, other: IoUCounts) -> IoUCounts:
        return IoUCounts(self.tp + other.tp, self.fp + other.fp, self.fn + other.fn)


def iou_counts_of_keys(gt_keys: np.ndarray, pred_keys: np.ndarray) -> IoUCounts:
    """TP/FP/FN of two sets of sorted unique voxel keys."""
    tp = int(np.intersect1d(gt_keys, pred_keys, assume_unique=True).size)
    return IoUCounts(tp=tp, fp=int(pred_keys.size) - tp, fn=int(gt_keys.size) - tp)


def iou_counts(pred: np.ndarray, gt: np.ndarray, voxel_size: float) -> IoUCounts:
    """TP/FP/FN of v-metre voxel occupancy in ``[-50, 50]^3``."""
    return iou_counts_of_keys(np.unique(voxel_keys(gt, voxel_size)), np.unique(voxel_keys(pred, voxel_size)))


# ---------------------------------------------------------------------------------------------------------------
# Nearest-neighbour distances: Chamfer, precision / recall / F-score
# ---------------------------------------------------------------------------------------------------------------


def _tree(points: np.ndarray):
    from scipy.spatial import cKDTree

    # unbalanced, non-compact trees build faster; the search stays exact (eps=0)
    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def _query(tree, n_dst: int, src: np.ndarray, workers: int) -> np.ndarray:
    if n_dst == 0:
        return np.full(len(src), np.inf)
    if len(src) == 0:
        return np.zeros(0)
    d, _ = tree.query(src, k=1, workers=workers)
    return np.asarray(d, dtype=np.float64)


def spatial_order(xyz: np.ndarray) -> np.ndarray:
    """A permutation that groups points by 1 m cells (coarser for huge extents): queries and trees in this order
    are about twice as fast as in a random order. Any order gives the same distances."""
    if len(xyz) == 0:
        return np.zeros(0, np.int64)
    lo = xyz.min(axis=0)
    cell = max(1.0, float((xyz.max(axis=0) - lo).max()) / 2**20)
    k = np.floor((xyz - lo) / cell).astype(np.int64)
    dims = k.max(axis=0) + 1
    return np.argsort((k[:, 0] * dims[1] + k[:, 1]) * dims[2] + k[:, 2])


def nn_distances(src: np.ndarray, dst: np.ndarray, workers: int = -1) -> np.ndarray:
    """Euclidean distance from every point of ``src`` to its nearest point of ``dst`` (inf if ``dst`` is empty).

    Exact search with ``scipy.spatial.cKDTree``; the same values as open3d
    ``src_pcd.compute_point_cloud_distance(dst_pcd)``.
    """
    src = _xyz(src, "src")
    order = spatial_order(src)
    out = np.empty(len(src))
    out[order] = PreparedCloud(dst, "dst").distances_from(src[order], workers)
    return out


class PreparedCloud:
    """A cloud (points reordered by :func:`spatial_order`) with its KD-tree and sorted unique voxel keys and
    counts, computed once on first use.

    Pass one as ``gt`` to :func:`scan_metrics` to score several predictions (model, baselines) against the same
    GT without rebuilding its tree and keys.
    """

    def __init__(self, points: np.ndarray, name: str = "points"):
        xyz = _xyz(points, name)
        self.xyz = xyz[spatial_order(xyz)]  # the metrics do not depend on the order; locality speeds them up
        self._tree = None
        self._keys: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.xyz)

    def distances_from(self, src: np.ndarray, workers: int = -1) -> np.ndarray:
        """NN distance from every ``src`` point to this cloud."""
        if self._tree is None and len(self.xyz):
            self._tree = _tree(self.xyz)
        return _query(self._tree, len(self.xyz), src, workers)

    def keys(self, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
        if voxel_size not in self._keys:
            k, c = np.unique(_keys_of(self.xyz, voxel_size), return_counts=True)
            self._keys[voxel_size] = (k, c.astype(np.int64))
        return self._keys[voxel_size]

    def histogram(self, voxel_size: float = JSD_VOXEL) -> SparseHistogram:
        return SparseHistogram(*self.keys(voxel_size), grid_bins(voxel_size)[0])


def chamfer_from_distances(d_pred_to_gt: np.ndarray, d_gt_to_pred: np.ndarray) -> float:
    if len(d_pred_to_gt) == 0 or len(d_gt_to_pred) == 0:
        return math.nan
    return float((np.mean(d_gt_to_pred) + np.mean(d_pred_to_gt)) / 2)


def chamfer_distance(pred: np.ndarray, gt: np.ndarray) -> float:
    """``(mean NN distance gt->pred + mean NN distance pred->gt) / 2`` in metres."""
    return chamfer_from_distances(nn_distances(pred, gt), nn_distances(gt, pred))


def _share_below(d: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """``100 / len(d) * count(d < t)`` for every threshold (LiDiff's arithmetic order); NaN if ``d`` is empty."""
    if len(d) == 0:
        return np.full(len(thresholds), np.nan)
    lo, hi = thresholds.min(), thresholds.max()
    band = np.sort(d[(d >= lo) & (d < hi)])  # only distances between the thresholds need ordering
    below = np.count_nonzero(d < lo) + np.searchsorted(band, thresholds, side="left")
    return 100 / len(d) * below


def pr_curves(d_pred_to_gt: np.ndarray, d_gt_to_pred: np.ndarray,
              thresholds: np.ndarray = PR_THRESHOLDS) -> np.ndarray:
    """(3, T) array: precision, recall and F-score in percent at each threshold, for one scan."""
    p = _share_below(d_pred_to_gt, thresholds)
    r = _share_below(d_gt_to_pred, thresholds)
    with np.errstate(invalid="ignore", divide="ignore"):
        f = np.where((p == 0) | (r == 0), 0.0, 2 * p * r / (p + r))
    f[np.isnan(p) | np.isnan(r)] = np.nan
    return np.stack([p, r, f])


def simpson_auc(curve: np.ndarray, thresholds: np.ndarray = PR_THRESHOLDS) -> float:
    """Simpson area under ``curve`` divided by the area of a perfect (all-ones) curve."""
    from scipy.integrate import simpson

    dx = thresholds[1] - thresholds[0]
    return float(simpson(np.asarray(curve, dtype=np.float64), dx=dx) / simpson(np.ones_like(thresholds), dx=dx))


# ---------------------------------------------------------------------------------------------------------------
# One scan, and a dataset
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class ScanMetrics:
    """Everything measured on one (prediction, GT) pair."""

    n_pred: int
    n_gt: int
    cd: float
    jsd_3d: float
    jsd_bev: float
    counts: dict[float, IoUCounts]
    curves: np.ndarray  # (3, T): precision, recall, F-score (percent) per threshold
    thresholds: np.ndarray = field(default_factory=lambda: PR_THRESHOLDS)

    def metrics(self) -> dict[str, float]:
        """The nine values, keyed by :data:`METRIC_KEYS`."""
        out = {"cd": self.cd, "jsd_3d": self.jsd_3d, "jsd_bev": self.jsd_bev}
        out.update({_iou_key(v): c.iou for v, c in self.counts.items()})
        p, r, f = (simpson_auc(c, self.thresholds) for c in self.curves)
        out.update(precision=p, recall=r, fscore=f)
        return {k: float(out[k]) for k in METRIC_KEYS}

    def row(self) -> dict[str, float | int]:
        """Flat record for a CSV: point counts, the nine metrics, and TP/FP/FN per voxel size."""
        out: dict[str, float | int] = {"n_pred": self.n_pred, "n_gt": self.n_gt, **self.metrics()}
        for v, c in self.counts.items():
            out.update({f"tp_{v:g}": c.tp, f"fp_{v:g}": c.fp, f"fn_{v:g}": c.fn})
        return out


def scan_metrics(pred: np.ndarray | PreparedCloud, gt: np.ndarray | PreparedCloud,
                 voxel_sizes: Sequence[float] = IOU_VOXEL_SIZES, thresholds: np.ndarray = PR_THRESHOLDS,
                 workers: int = -1) -> ScanMetrics:
    """Measure one prediction against its GT (both (N, 3), scan frame, metres; either may be a
    :class:`PreparedCloud` to reuse its tree and keys)."""
    p = pred if isinstance(pred, PreparedCloud) else PreparedCloud(pred, "pred")
    g = gt if isinstance(gt, PreparedCloud) else PreparedCloud(gt, "gt")
    d_pg = g.distances_from(p.xyz, workers)
    d_gp = p.distances_from(g.xyz, workers)
    counts = {v: iou_counts_of_keys(g.keys(v)[0], p.keys(v)[0]) for v in voxel_sizes}
    hist_gt, hist_pred = g.histogram(JSD_VOXEL), p.histogram(JSD_VOXEL)
    return ScanMetrics(
        n_pred=len(p), n_gt=len(g),
        cd=chamfer_from_distances(d_pg, d_gp),
        jsd_3d=jsd_of_histograms(hist_gt, hist_pred),
        jsd_bev=jsd_of_histograms(hist_gt.bev(), hist_pred.bev()),
        counts=counts,
        curves=pr_curves(d_pg, d_gp, thresholds),
        thresholds=thresholds,
    )


def evaluate_pair(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """The nine metrics of one prediction against its GT: ``cd, jsd_3d, jsd_bev, iou_0.5, iou_0.2, iou_0.1,
    precision, recall, fscore`` (CD in m, JSD distances, IoU fractions, P/R/F in percent)."""
    return scan_metrics(pred, gt).metrics()


class MetricsAccumulator:
    """Dataset-level results the way LiDiff's ``eval_path.py`` reports them.

    ``cd`` mean and ``cd_std`` (population std) over scans, JSD means over scans, IoU from TP/FP/FN summed over all
    scans, P/R/F as the Simpson-normalized area of the per-threshold curves averaged over scans. Scans whose
    CD/JSD/P/R/F are undefined (an empty prediction or GT) are left out of those means and counted in
    ``n_undefined``; they still count in the IoU.
    """

    def __init__(self, voxel_sizes: Sequence[float] = IOU_VOXEL_SIZES, thresholds: np.ndarray = PR_THRESHOLDS):
        self.voxel_sizes = tuple(voxel_sizes)
        self.thresholds = thresholds
        self.scans: list[ScanMetrics] = []
        self.counts = {v: IoUCounts() for v in self.voxel_sizes}
        self._curve_sum = np.zeros((3, len(thresholds)))
        self._curve_n = 0

    def __len__(self) -> int:
        return len(self.scans)

    def update(self, pred: np.ndarray | PreparedCloud, gt: np.ndarray | PreparedCloud) -> ScanMetrics:
        """Measure one scan, add it, and return its :class:`ScanMetrics`."""
        return self.add(scan_metrics(pred, gt, self.voxel_sizes, self.thresholds))

    def add(self, m: ScanMetrics) -> ScanMetrics:
        if tuple(m.counts) != self.voxel_sizes:
            raise ValueError(f"scan measured at voxel sizes {tuple(m.counts)}, accumulator has {self.voxel_sizes}")
        self.scans.append(m)
        for v in self.voxel_sizes:
            self.counts[v] = self.counts[v] + m.counts[v]
        if np.isfinite(m.curves).all():
            self._curve_sum = self._curve_sum + m.curves  # sequential sum, like LiDiff's sum(list) / len
            self._curve_n += 1
        return m

    def summary(self) -> dict[str, float | int | dict]:
        """Dataset values under :data:`METRIC_KEYS` plus ``cd_std``, ``n_scans``, ``n_undefined`` and ``counts``."""

        def mean_std(values: list[float]) -> tuple[float, float]:
            arr = np.array([x for x in values if np.isfinite(x)], dtype=np.float64)
            return (float(arr.mean()), float(arr.std())) if len(arr) else (math.nan, math.nan)

        cd, cd_std = mean_std([s.cd for s in self.scans])
        out: dict[str, float | int | dict] = {"n_scans": len(self.scans), "cd": cd, "cd_std": cd_std}
        out["jsd_3d"] = mean_std([s.jsd_3d for s in self.scans])[0]
        out["jsd_bev"] = mean_std([s.jsd_bev for s in self.scans])[0]
        for v in self.voxel_sizes:
            out[_iou_key(v)] = float(self.counts[v].iou)
        if self._curve_n:
            mean_curves = self._curve_sum / self._curve_n
            out.update({k: simpson_auc(c, self.thresholds) for k, c in
                        zip(("precision", "recall", "fscore"), mean_curves, strict=True)})
        else:
            out.update(precision=math.nan, recall=math.nan, fscore=math.nan)
        out["n_undefined"] = sum(1 for s in self.scans if not np.isfinite(s.cd))
        out["counts"] = {f"{v:g}": {"tp": c.tp, "fp": c.fp, "fn": c.fn} for v, c in self.counts.items()}
        return out

    def mean_curves(self) -> np.ndarray:
        """(3, T) precision / recall / F-score curves averaged over the scans (NaN before any scan)."""
        return self._curve_sum / self._curve_n if self._curve_n else np.full_like(self._curve_sum, np.nan)


# ---------------------------------------------------------------------------------------------------------------
# The evaluation protocol of a store scan (LiDiff eval_path.py)
# ---------------------------------------------------------------------------------------------------------------


def crop_range(points: np.ndarray, max_range: float = MAX_RANGE) -> np.ndarray:
    """Points with Euclidean norm of xyz ``< max_range`` (the first three columns; the norm in the input dtype)."""
    arr = np.asarray(points)
    d = np.sqrt(np.sum(arr[:, :3] ** 2, axis=-1))
    return arr[d < max_range]


def ground_truth_for_scan(map_points: np.ndarray, pose: np.ndarray, raw_scan_xyz: np.ndarray,
                          max_range: float = MAX_RANGE) -> np.ndarray:
    """GT of one scan cut from the sequence map (world frame), in the scan frame, float64 (M, 3).

    Map points within ``max_range`` of the pose translation -> scan frame (``inv(pose)``) -> ``-4 < z < 4.4`` ->
    inside the 10 m viewpoint mask of the raw scan's points with ``d < max_range``. Not subsampled.
    """
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise ValueError(f"pose: expected a finite 4x4 matrix, got shape {pose.shape}")
    world = np.asarray(map_points)
    if world.ndim != 2 or world.shape[1] < 3:
        raise ValueError(f"map_points: expected an (N, 3) array, got shape {world.shape}")
    trans = pose[:3, 3]
    # cheap box test in the map's dtype first (1 m slack), then the exact float64 distance on the survivors
    box = np.ones(len(world), bool)
    for a in range(3):
        box &= np.abs(world[:, a] - world.dtype.type(trans[a])) < max_range + 1.0
    cand = _xyz(world[box], "map_points")
    near = cand[np.sqrt(np.sum((cand - trans) ** 2, axis=-1)) < max_range]
    homo = np.concatenate([near, np.ones((len(near), 1))], axis=1)
    local = (homo @ np.linalg.inv(pose).T)[:, :3]
    local = local[(local[:, 2] > GT_Z_MIN) & (local[:, 2] < GT_Z_MAX)]
    scan = crop_range(np.asarray(raw_scan_xyz)[:, :3], max_range)
    return local[viewpoint_mask(scan, local, VIEWPOINT_VOXEL)]


def crop_prediction(pred: np.ndarray, max_range: float = MAX_RANGE) -> np.ndarray:
    """A prediction as float64 (N, 3) (as LiDiff reads its .ply files), cropped to ``d < max_range``."""
    return crop_range(_xyz(pred, "pred"), max_range)


def protocol_pair(map_points: np.ndarray, pose: np.ndarray, raw_scan_xyz: np.ndarray, pred: np.ndarray,
                  max_range: float = MAX_RANGE) -> tuple[np.ndarray, np.ndarray]:
    """``(prediction cropped to d < max_range, GT)`` for one scan, both float64 (N, 3) in the scan frame."""
    return crop_prediction(pred, max_range), ground_truth_for_scan(map_points, pose, raw_scan_xyz, max_range)
