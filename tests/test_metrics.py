"""Metrics against independent brute-force computations (dense histogramdd, all-pairs NN, open3d)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import simpson
from scipy.spatial.distance import cdist, jensenshannon

from lidpm_data import metrics as M

R = 50.0


def edge_cloud(rng: np.random.Generator, n: int, v: float = 0.5, spread: float = 52.0) -> np.ndarray:
    """Random points plus points exactly on bin edges (-50, 50, 49.5, multiples of v) and outside the cube."""
    pts = [rng.uniform(-spread, spread, (n, 3))]
    grid = -R + v * rng.integers(0, int(2 * R / v) + 1, (n // 4, 3))  # multiples of v from -50 to 50
    pts.append(grid)
    special = np.array([-50.0, 50.0, 49.5, -49.5, 0.0, np.nextafter(50.0, 99), np.nextafter(-50.0, -99),
                        np.nextafter(49.5, 0), 50.5, -60.0])
    pts.append(rng.choice(special, (n // 4, 3)))
    pts.append(np.array([[50.0, 50.0, 50.0], [-50.0, -50.0, -50.0], [50.0, -50.0, 49.5], [70.0, 0.0, 0.0]]))
    return np.concatenate(pts)


def dense_hist(points: np.ndarray, v: float, half: float = R) -> np.ndarray:
    bins = int(2 * half / v)
    return np.histogramdd(points, bins=bins, range=[[-half, half]] * 3)[0]


def lidiff_jsd(gt: np.ndarray, pred: np.ndarray, bev: bool) -> float:
    """The dense LiDiff computation: 200^3 histogramdd, clip for BEV, sum over z, normalize, jensenshannon."""
    hg, hp = dense_hist(gt, 0.5), dense_hist(pred, 0.5)
    if bev:
        hg, hp = np.clip(hg, 0, 1).sum(-1), np.clip(hp, 0, 1).sum(-1)
    g = (hg / hg.sum()).flatten()
    p = (hp / hp.sum()).flatten()
    return float(jensenshannon(g, p))


def dense_iou_counts(gt: np.ndarray, pred: np.ndarray, v: float, half: float = R) -> tuple[int, int, int]:
    hg, hp = dense_hist(gt, v, half).astype(bool), dense_hist(pred, v, half).astype(bool)
    return int((hg & hp).sum()), int((~hg & hp).sum()), int((hg & ~hp).sum())


def set_voxels(points: np.ndarray, v: float) -> set[tuple[int, int, int]]:
    """Brute-force histogramdd bin assignment: searchsorted(right) on linspace edges, right edge into the last bin."""
    n = int(2 * R / v)
    edges = np.linspace(-R, R, n + 1)
    idx = []
    for a in range(3):
        k = np.searchsorted(edges, points[:, a], side="right") - 1
        k[points[:, a] == edges[-1]] = n - 1
        idx.append(k)
    idx = np.stack(idx, 1)
    ok = ((idx >= 0) & (idx < n)).all(1)
    return set(map(tuple, idx[ok].tolist()))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


# ---------------------------------------------------------------------------------------------------- voxel keys


@pytest.mark.parametrize("v", M.IOU_VOXEL_SIZES)
def test_axis_bins_match_histogramdd_rule(rng, v):
    n, edges = M.grid_bins(v)
    x = np.concatenate([rng.uniform(-55, 55, 50_000), edges, np.nextafter(edges, -np.inf),
                        np.nextafter(edges, np.inf), -R + v * np.arange(n + 1),
                        (-R + v * np.arange(n + 1)).astype(np.float32).astype(np.float64)])
    ref = np.searchsorted(edges, x, side="right") - 1
    ref[x == edges[-1]] = n - 1
    ref[(ref < 0) | (ref >= n)] = -1
    np.testing.assert_array_equal(M.axis_bins(x, edges), ref)


@pytest.mark.parametrize("v,half", [(0.5, 5.0), (0.2, 5.0), (0.1, 5.0), (0.5, 50.0)])
def test_sparse_histogram_equals_dense_histogramdd(rng, v, half):
    pts = edge_cloud(rng, 4000, v, spread=half * 1.05) * (half / R) if half != R else edge_cloud(rng, 4000, v)
    if half != R:  # put points on the small cube's edges as well
        pts = np.concatenate([pts, -half + v * rng.integers(0, int(2 * half / v) + 1, (1000, 3)),
                              [[half, half, half], [-half, half, 0.0], [half + 1e-9, 0, 0]]])
    sparse = M.SparseHistogram.of(pts, v, half)
    dense = dense_hist(pts, v, half)
    np.testing.assert_array_equal(sparse.to_dense(), dense)
    np.testing.assert_array_equal(sparse.bev().to_dense(bev=True), np.clip(dense, 0, 1).sum(-1))


# ---------------------------------------------------------------------------------------------------------- JSD


def test_jsd_equals_dense_lidiff_computation(rng):
    gt = edge_cloud(rng, 20_000)
    pred = np.concatenate([gt[: len(gt) // 2] + rng.normal(0, 0.3, (len(gt) // 2, 3)), edge_cloud(rng, 5000)])
    j3, jb = M.jsd_3d(pred, gt), M.jsd_bev(pred, gt)
    assert 0 < j3 < 1 and 0 < jb < 1
    assert j3 == pytest.approx(lidiff_jsd(gt, pred, bev=False), rel=1e-12, abs=1e-15)
    assert jb == pytest.approx(lidiff_jsd(gt, pred, bev=True), rel=1e-12, abs=1e-15)


def test_jsd_3d_counts_and_bev_occupancy(rng):
    # Duplicating every point of one voxel changes the 3D histogram but not the BEV occupancy.
    gt = rng.uniform(-20, 20, (3000, 3))
    pred = np.concatenate([gt, np.repeat(gt[:1], 500, axis=0)])
    assert M.jsd_3d(pred, gt) > 0.1
    assert M.jsd_bev(pred, gt) == pytest.approx(0.0, abs=1e-7)
    assert M.jsd_3d(pred, gt) == pytest.approx(lidiff_jsd(gt, pred, bev=False), rel=1e-12)


def test_jsd_empty_is_nan(rng):
    gt = rng.uniform(-10, 10, (100, 3))
    assert math.isnan(M.jsd_3d(np.full((5, 3), 80.0), gt))  # everything outside the cube
    assert math.isnan(M.jsd_bev(np.zeros((0, 3)), gt))


# ---------------------------------------------------------------------------------------------------------- IoU


def test_iou_counts_equal_dense_grid_at_half_metre(rng):
    gt = edge_cloud(rng, 30_000)
    pred = np.concatenate([gt[::2] + rng.normal(0, 0.2, (len(gt[::2]), 3)), edge_cloud(rng, 5000)])
    c = M.iou_counts(pred, gt, 0.5)
    assert (c.tp, c.fp, c.fn) == dense_iou_counts(gt, pred, 0.5)
    assert c.tp > 0 and c.fp > 0 and c.fn > 0


@pytest.mark.parametrize("v", [0.2, 0.1])
def test_iou_counts_fine_voxels_equal_brute_force_sets(rng, v):
    gt = edge_cloud(rng, 8000, v)
    pred = np.concatenate([gt[::2] + rng.normal(0, 0.05, (len(gt[::2]), 3)), edge_cloud(rng, 2000, v)])
    sg, sp = set_voxels(gt, v), set_voxels(pred, v)
    c = M.iou_counts(pred, gt, v)
    assert (c.tp, c.fp, c.fn) == (len(sg & sp), len(sp - sg), len(sg - sp))


@pytest.mark.parametrize("v", [0.2, 0.1])
def test_fine_voxel_keys_equal_dense_grid_on_small_cube(rng, v):
    half = 3.0
    gt = np.concatenate([rng.uniform(-3.2, 3.2, (5000, 3)), -half + v * rng.integers(0, 61, (2000, 3))])
    pred = gt[::3] + rng.normal(0, 0.1, (len(gt[::3]), 3))
    kg, kp = np.unique(M.voxel_keys(gt, v, half)), np.unique(M.voxel_keys(pred, v, half))
    c = M.iou_counts_of_keys(kg, kp)
    assert (c.tp, c.fp, c.fn) == dense_iou_counts(gt, pred, v, half)


def test_iou_identical_and_disjoint(rng):
    gt = edge_cloud(rng, 5000)
    for v in M.IOU_VOXEL_SIZES:
        assert M.iou_counts(gt, gt, v).iou == pytest.approx(1.0, abs=1e-12)
    far = np.array([[60.0, 0, 0]])
    c = M.iou_counts(far, gt, 0.5)
    assert c.tp == 0 and c.fp == 0 and c.iou == 0.0


# ---------------------------------------------------------------------------------------- Chamfer and P / R / F


def test_nn_distances_equal_brute_force_and_open3d(rng):
    a = rng.normal(0, 5, (1500, 3)).astype(np.float32)
    b = rng.normal(0, 5, (1200, 3)).astype(np.float32)
    brute = cdist(a.astype(np.float64), b.astype(np.float64)).min(1)
    d = M.nn_distances(a, b)
    np.testing.assert_allclose(d, brute, rtol=1e-12, atol=1e-12)
    o3d = pytest.importorskip("open3d")
    pa, pb = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    pa.points = o3d.utility.Vector3dVector(a.astype(np.float64))
    pb.points = o3d.utility.Vector3dVector(b.astype(np.float64))
    np.testing.assert_allclose(d, np.asarray(pa.compute_point_cloud_distance(pb)), rtol=1e-12, atol=1e-12)
    cd = (brute.mean() + cdist(b, a).min(1).mean()) / 2
    assert M.chamfer_distance(a, b) == pytest.approx(cd, rel=1e-12)


def lidiff_pr_auc(d_pg: np.ndarray, d_gp: np.ndarray) -> tuple[float, float, float]:
    ts = np.linspace(0.05, 0.1, 100)
    pr, re, f1 = [], [], []
    for t in ts:
        p = 100 / len(d_pg) * len(np.where(d_pg < t)[0])
        r = 100 / len(d_gp) * len(np.where(d_gp < t)[0])
        pr.append(p)
        re.append(r)
        f1.append(0 if p == 0 or r == 0 else 2 * p * r / (p + r))
    dx = ts[1] - ts[0]
    norm = simpson(np.ones_like(ts), dx=dx)
    return tuple(simpson(c, dx=dx) / norm for c in (pr, re, f1))


def test_precision_recall_fscore_equal_loop_over_thresholds(rng):
    gt = rng.uniform(-3, 3, (2000, 3))
    pred = gt[:1500] + rng.normal(0, 0.05, (1500, 3))
    # some distances exactly on thresholds
    pred[:5] = gt[:5] + np.array([[0.05, 0, 0], [0.1, 0, 0], [0, 0.075, 0], [0, 0, 0.06], [0, 0, 0]])
    d_pg = cdist(pred, gt).min(1)
    d_gp = cdist(gt, pred).min(1)
    m = M.evaluate_pair(pred, gt)
    p, r, f = lidiff_pr_auc(d_pg, d_gp)
    assert (m["precision"], m["recall"], m["fscore"]) == pytest.approx((p, r, f), rel=1e-12)
    assert 0 < m["recall"] < m["precision"] <= 100


def test_identical_clouds_are_perfect(rng):
    gt = edge_cloud(rng, 5000)
    m = M.evaluate_pair(gt, gt)
    assert tuple(m) == M.METRIC_KEYS
    assert m["cd"] == 0.0
    assert m["jsd_3d"] == pytest.approx(0.0, abs=1e-7) and m["jsd_bev"] == pytest.approx(0.0, abs=1e-7)
    for v in M.IOU_VOXEL_SIZES:
        assert m[f"iou_{v:g}"] == pytest.approx(1.0, abs=1e-12)
    assert m["precision"] == pytest.approx(100.0) and m["recall"] == pytest.approx(100.0)
    assert m["fscore"] == pytest.approx(100.0)


def test_empty_prediction(rng):
    gt = rng.uniform(-10, 10, (500, 3))
    s = M.scan_metrics(np.zeros((0, 3)), gt)
    assert math.isnan(s.cd) and math.isnan(s.jsd_3d)
    assert s.counts[0.5].tp == 0 and s.counts[0.5].fn == len(np.unique(M.voxel_keys(gt, 0.5)))


def test_bad_input_shapes():
    with pytest.raises(ValueError, match="pred"):
        M.evaluate_pair(np.zeros((5, 2)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="NaN"):
        M.evaluate_pair(np.full((5, 3), np.nan), np.zeros((5, 3)))


# -------------------------------------------------------------------------------------------------- accumulator


def test_accumulator_matches_lidiff_dataset_definitions(rng):
    acc = M.MetricsAccumulator()
    scans = []
    for _ in range(4):
        gt = rng.uniform(-20, 20, (3000, 3))
        pred = np.concatenate([gt[: rng.integers(1000, 3000)] + rng.normal(0, 0.06, (1, 3)),
                               rng.uniform(-20, 20, (200, 3))])
        scans.append((pred, gt))
        acc.update(pred, gt)
    s = acc.summary()
    cds = [(cdist(g, p).min(1).mean() + cdist(p, g).min(1).mean()) / 2 for p, g in scans]
    assert s["n_scans"] == 4 and s["n_undefined"] == 0
    assert s["cd"] == pytest.approx(np.mean(cds), rel=1e-12)
    assert s["cd_std"] == pytest.approx(np.std(cds), rel=1e-10)
    assert s["jsd_3d"] == pytest.approx(np.mean([lidiff_jsd(g, p, False) for p, g in scans]), rel=1e-12)
    assert s["jsd_bev"] == pytest.approx(np.mean([lidiff_jsd(g, p, True) for p, g in scans]), rel=1e-12)
    for v in M.IOU_VOXEL_SIZES:
        tot = np.sum([[len(a & b), len(b - a), len(a - b)] for a, b in
                      ((set_voxels(g, v), set_voxels(p, v)) for p, g in scans)], axis=0)
        assert s["counts"][f"{v:g}"] == {"tp": tot[0], "fp": tot[1], "fn": tot[2]}
        assert s[f"iou_{v:g}"] == pytest.approx(tot[0] / tot.sum())
        per_scan = [m.counts[v].iou for m in acc.scans]
        assert s[f"iou_{v:g}"] != pytest.approx(np.mean(per_scan), rel=1e-9)  # global, not a mean of scans
    # P/R/F: curves averaged over scans, then the area (LiDiff's compute_auc)
    curves = np.mean([m.curves for m in acc.scans], axis=0)
    dx = M.PR_THRESHOLDS[1] - M.PR_THRESHOLDS[0]
    for k, c in zip(("precision", "recall", "fscore"), curves, strict=True):
        assert s[k] == pytest.approx(simpson(c, dx=dx) / simpson(np.ones(100), dx=dx), rel=1e-12)


def test_accumulator_skips_undefined_scans_in_means(rng):
    acc = M.MetricsAccumulator()
    gt = rng.uniform(-20, 20, (1000, 3))
    acc.update(gt + 0.01, gt)
    acc.update(np.zeros((0, 3)), gt)
    s = acc.summary()
    assert s["n_undefined"] == 1 and np.isfinite(s["cd"]) and np.isfinite(s["precision"])
    assert s["counts"]["0.5"]["fn"] >= len(np.unique(M.voxel_keys(gt, 0.5)))


# ----------------------------------------------------------------------------------------------------- protocol


def test_viewpoint_mask_equals_open3d_voxelgrid(rng):
    o3d = pytest.importorskip("open3d")
    scan = rng.uniform(-40, 40, (4000, 3)) * np.array([1, 1, 0.05])
    pts = rng.uniform(-70, 70, (50_000, 3))
    origin = scan.min(0) - 5.0
    pts[:3000] = origin + 10.0 * rng.integers(-1, 10, (3000, 3))  # exactly on voxel faces
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(scan)
    grid = o3d.geometry.VoxelGrid.create_from_point_cloud(pcd, voxel_size=10.0)
    ref = np.asarray(grid.check_if_included(o3d.utility.Vector3dVector(pts)))
    mine = M.viewpoint_mask(scan, pts)
    assert ref.any() and (~ref).any()
    np.testing.assert_array_equal(mine, ref)


def _pose(rng: np.random.Generator) -> np.ndarray:
    yaw = rng.uniform(0, 2 * np.pi)
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    pose[:3, 3] = [120.0, -35.0, 2.0]
    return pose


def test_ground_truth_protocol_equals_lidiff_steps(rng):
    o3d = pytest.importorskip("open3d")
    pose = _pose(rng)
    world = (pose[:3, 3] + rng.uniform(-70, 70, (60_000, 3)) * np.array([1, 1, 0.1])).astype(np.float32)
    raw = np.concatenate([rng.uniform(-60, 60, (5000, 3)) * np.array([1, 0.3, 0.02]),
                          rng.uniform(0, 1, (5000, 1))], axis=1).astype(np.float32)
    # LiDiff eval_path.get_ground_truth, step by step with open3d
    d = np.sum((world - pose[:3, 3]) ** 2, axis=-1) ** 0.5
    g = world[d < 50]
    g = (np.concatenate([g, np.ones((len(g), 1))], axis=-1) @ np.linalg.inv(pose).T)[:, :3]
    g = g[(g[:, 2] > -4.0) & (g[:, 2] < 4.4)]
    cur = raw[np.sqrt(np.sum(raw[:, :3] ** 2, axis=-1)) < 50, :3]
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(cur)
    inside = np.asarray(o3d.geometry.VoxelGrid.create_from_point_cloud(pc, voxel_size=10.0)
                        .check_if_included(o3d.utility.Vector3dVector(g)))
    ref = g[inside]
    gt = M.ground_truth_for_scan(world, pose, raw)
    assert 1000 < len(gt) < len(world)
    np.testing.assert_array_equal(gt, ref)
    pred = rng.uniform(-60, 60, (4000, 3)).astype(np.float32)
    pc, gt2 = M.protocol_pair(world, pose, raw, pred)
    np.testing.assert_array_equal(gt2, ref)
    np.testing.assert_array_equal(pc, pred.astype(np.float64)[np.linalg.norm(pred.astype(np.float64), axis=1) < 50])


def test_prepared_gt_gives_the_same_numbers(rng):
    gt = edge_cloud(rng, 4000)
    prepared = M.PreparedCloud(gt)
    for k in range(2):  # the second prediction reuses the tree and keys built for the first
        pred = gt[k::2] + rng.normal(0, 0.1, (len(gt[k::2]), 3))
        assert M.scan_metrics(pred, prepared).metrics() == M.scan_metrics(pred, gt).metrics()
