"""Pure geometry ops of the build: transforms, filters, voxel dedupe and merging, the viewpoint mask, the map
column index, farthest-point / uniform sampling and the ground disc."""

from __future__ import annotations

import numpy as np
import pytest

from lidpm_data import geometry as G


def _surface_cloud(n: int, rng: np.random.Generator) -> np.ndarray:
    """Ground disc plus a wall: the 2.5-D structure of a lidar scan."""
    g = np.c_[rng.uniform(-30, 30, (2 * n // 3, 2)), rng.normal(-1.73, 0.02, 2 * n // 3)]
    w = np.c_[rng.uniform(-30, 30, n - len(g)), np.full(n - len(g), 8.0), rng.uniform(-1.7, 4, n - len(g))]
    return np.r_[g, w].astype(np.float32)


def _naive_fps(points: np.ndarray, n: int) -> np.ndarray:
    p = points.astype(np.float64)
    dist = np.full(len(p), np.inf)
    cur, out = 0, []
    for _ in range(n):
        out.append(cur)
        d = p - p[cur]
        dist = np.minimum(dist, (d * d).sum(1))
        cur = int(np.argmax(dist))
    return np.unique(out)


# ----------------------------------------------------------------------------- transforms and filters
def test_transform_and_inverse_round_trip():
    rng = np.random.default_rng(0)
    a, b, c = 0.3, -0.2, 1.1
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, :3] = rz @ ry @ rx
    pose[:3, 3] = [10.0, -3.0, 2.0]
    p = rng.normal(size=(50, 3)) * 20
    back = G.transform(G.transform(p, pose), G.invert_pose(pose))
    np.testing.assert_allclose(back, p, atol=1e-9)
    np.testing.assert_allclose(G.invert_pose(pose) @ pose, np.eye(4), atol=1e-12)


def test_range_and_z_bounds_are_strict():
    p = np.array([[3.5, 0, 0], [3.6, 0, 0], [49.9, 0, 0], [50, 0, 0], [0, 0, -4.0], [0, 0, -3.9]], np.float32)
    np.testing.assert_array_equal(G.range_mask(p, 3.5, 50), [False, True, True, False, True, True])
    np.testing.assert_array_equal(G.z_mask(p, -4.0), [True, True, True, True, False, True])
    # the range is on x, y, z only (LiDPM's fix of LiDiff's 4-column range)
    p4 = np.array([[3.0, 0, 0, 100.0]], np.float32)
    assert not G.range_mask(p4, 3.5)[0]


def test_static_filter_drops_unlabeled_outliers_moving_and_near_points():
    p = np.array([[10, 0, 0]] * 6 + [[1, 0, 0]], np.float32)
    sem = np.array([0, 1, 40, 251, 252, 259, 40])
    np.testing.assert_array_equal(G.static_points(p, sem, 3.5), [False, False, True, True, False, False, False])


# ----------------------------------------------------------------------------- dedupe and merge
def test_voxel_keys_are_floor_of_coordinate_over_voxel():
    p = np.array([[0.05, -0.05, 0.0999], [0.1, -0.1, -0.0001], [-1e-7, 0.0, 0.2]], np.float32)
    c = G.voxel_coords(p, 0.1)
    np.testing.assert_array_equal(c, np.floor(p.astype(np.float64) / 0.1))
    np.testing.assert_array_equal(G.unpack_keys(G.pack_keys(c)), c)
    order = np.argsort(G.pack_keys(c))
    np.testing.assert_array_equal(np.lexsort(c.T[::-1]), order)  # packed keys sort like (x, y, z)


def test_dedupe_keeps_the_first_original_point_of_each_voxel():
    rng = np.random.default_rng(1)
    p = rng.uniform(0, 1, (5000, 3)).astype(np.float32)
    lab = rng.integers(40, 60, len(p)).astype(np.uint16)
    part = G.dedupe(p, lab, 0.1)
    keys = G.voxel_keys(p, 0.1)
    assert len(part) == len(np.unique(keys))
    assert len(np.unique(G.voxel_keys(part.points, 0.1))) == len(part)  # one point per voxel, from stored coords
    first = {}
    for k, row in zip(keys.tolist(), range(len(p)), strict=True):
        first.setdefault(k, row)
    rows = np.array([first[k] for k in part.keys.tolist()])
    np.testing.assert_array_equal(part.points, p[rows])  # original points, not voxel centres
    np.testing.assert_array_equal(part.labels, lab[rows])


@pytest.mark.parametrize("chunk", [1, 3, 7, 40])
def test_merging_does_not_depend_on_chunking(chunk):
    rng = np.random.default_rng(2)
    scans = [rng.uniform(0, 2, (300, 3)).astype(np.float32) for _ in range(40)]
    labs = [np.full(300, k, np.uint16) for k in range(40)]
    whole = G.dedupe(np.concatenate(scans), np.concatenate(labs), 0.1)
    parts = [G.dedupe(np.concatenate(scans[s:e]), np.concatenate(labs[s:e]), 0.1) for s, e in G.iter_chunks(40, chunk)]
    for merged in (G.tree_merge(parts), G.merge_stream(parts)):
        np.testing.assert_array_equal(merged.keys, whole.keys)
        np.testing.assert_array_equal(merged.points, whole.points)
        np.testing.assert_array_equal(merged.labels, whole.labels)


def test_streaming_merge_holds_log_many_parts():
    m = G.StreamingMerge()
    rng = np.random.default_rng(3)
    parts, peak = [], 0
    for k in range(64):
        parts.append(G.dedupe(rng.uniform(k / 8, k / 8 + 1, (100, 3)).astype(np.float32),
                              np.full(100, k, np.uint16), 0.1))
        m.push(parts[-1])
        peak = max(peak, len(m._stack))
    assert peak <= 7  # log2(64) + 1
    np.testing.assert_array_equal(m.result().labels, G.tree_merge(parts).labels)


# ----------------------------------------------------------------------------- viewpoint mask
def _viewpoint_bruteforce(scan: np.ndarray, query: np.ndarray, v: float) -> np.ndarray:
    s, q = scan.astype(np.float64), query.astype(np.float64)
    origin = s.min(0) - v / 2
    sv = np.floor((s - origin) / v)
    qv = np.floor((q - origin) / v)
    return np.array([bool(np.any(np.all(sv == row, axis=1))) for row in qv])


def test_viewpoint_mask_equals_brute_force_and_open3d():
    import open3d as o3d

    rng = np.random.default_rng(4)
    scan = np.r_[rng.uniform(-20, 35, (400, 3)), rng.uniform(-3, 3, (50, 3))].astype(np.float32)
    scan[:, 2] *= 0.2
    query = rng.uniform(-60, 60, (3000, 3)).astype(np.float32)
    query[:, 2] *= 0.3
    query[:200] = scan[:200] + rng.normal(0, 0.01, (200, 3)).astype(np.float32)  # near cell borders too
    mine = G.viewpoint_mask(scan, query, 10.0)
    assert 0 < mine.sum() < len(query)
    np.testing.assert_array_equal(mine, _viewpoint_bruteforce(scan, query, 10.0))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan.astype(np.float64)))
    grid = o3d.geometry.VoxelGrid.create_from_point_cloud(pc, voxel_size=10.0)
    ref = np.asarray(grid.check_if_included(o3d.utility.Vector3dVector(query.astype(np.float64))))
    np.testing.assert_array_equal(mine, ref)
    np.testing.assert_allclose(grid.origin, scan.astype(np.float64).min(0) - 5.0)


# ----------------------------------------------------------------------------- spatial index
def test_column_index_ranges_cover_the_ball_and_skip_far_columns():
    rng = np.random.default_rng(5)
    p = rng.uniform(-300, 300, (20000, 3)).astype(np.float32)
    order, index = G.cell_order(p, 10.0)
    ps = p[order]
    assert index.offsets[-1] == len(p) and np.all(np.diff(index.offsets) > 0)
    center = np.array([37.0, -120.0, 0.0])
    rows = np.concatenate([np.arange(s, e) for s, e in index.ranges_near(center, 50.0)])
    inside = np.flatnonzero(G.within(ps, center, 50.0))
    assert np.isin(inside, rows).all()
    assert len(rows) < 0.1 * len(p)


# ----------------------------------------------------------------------------- sampling
@pytest.mark.parametrize("n, k", [(6000, 900), (3000, 2999), (1500, 40)])
def test_fps_selects_exactly_what_open3d_selects(n, k):
    import open3d as o3d

    p = _surface_cloud(n, np.random.default_rng(n + k))
    mine = G.farthest_point_indices(p, k)
    np.testing.assert_array_equal(mine, _naive_fps(p, k))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.astype(np.float64)))
    ref = np.asarray(pc.farthest_point_down_sample(k).points)  # open3d returns the chosen points in index order
    np.testing.assert_array_equal(p[mine].astype(np.float64), ref)


def test_fps_with_duplicate_points_and_ties():
    rng = np.random.default_rng(6)
    p = rng.integers(0, 6, (3000, 3)).astype(np.float32)  # many duplicates and exact ties
    mine = G.farthest_point_indices(p, 400)
    np.testing.assert_array_equal(mine, _naive_fps(p, 400))
    assert len(mine) == len(np.unique(p, axis=0))  # only the distinct points, lowest index of each


def test_fps_sample_tiles_when_fewer_points():
    rng = np.random.default_rng(7)
    few = rng.normal(size=(700, 3)).astype(np.float32)
    out = G.fps_sample(few, 1800)
    assert out.shape == (1800, 3) and out.dtype == np.float32
    assert len(np.unique(out, axis=0)) == 700  # all of them
    many = _surface_cloud(5000, rng)
    out = G.fps_sample(many, 1000)
    assert out.shape == (1000, 3) and len(np.unique(out, axis=0)) == 1000
    assert (out[:, None, :] == many[None, :2, :]).all(-1).any()  # the start point (index 0) is chosen


def test_fpsample_method_covers_like_exact_fps():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(9)
    p = _surface_cloud(20000, rng)
    k = 2000
    exact = G.fps_sample(p, k)
    fast = G.fps_sample(p, k, "fpsample")
    assert fast.shape == (k, 3) and len(np.unique(fast, axis=0)) == k
    assert set(map(bytes, fast)) <= set(map(bytes, p))
    np.testing.assert_array_equal(fast, G.fps_sample(p, k, "fpsample"))  # deterministic
    cover = {name: cKDTree(s).query(p)[0] for name, s in (("exact", exact), ("fast", fast))}
    # FPS quality: the largest distance of any point to the sample (exact FPS is a 2-approximation of the
    # best possible); a random subset of the same size is far worse
    assert cover["fast"].max() <= 1.1 * cover["exact"].max()
    assert abs(cover["fast"].mean() / cover["exact"].mean() - 1) < 0.05
    rand = cKDTree(p[rng.choice(len(p), k, replace=False)]).query(p)[0]
    assert rand.max() > 1.5 * cover["exact"].max()
    small = p[:100]  # below fpsample's bucket size: the exact path, tiled like exact
    np.testing.assert_array_equal(G.fps_sample(small, 300, "fpsample"), G.fps_sample(small, 300))
    with pytest.raises(ValueError, match="unknown FPS method"):
        G.fps_sample(p, 10, "open3d")


def test_uniform_sample_subset_tiling_and_seed():
    rng = np.random.default_rng(8)
    p = rng.normal(size=(500, 3)).astype(np.float32)
    a = G.uniform_sample(p, 1800, G.scan_rng(0, "08", 3, 1))
    b = G.uniform_sample(p, 1800, G.scan_rng(0, "08", 3, 1))
    np.testing.assert_array_equal(a, b)
    assert a.shape == (1800, 3)
    u, counts = np.unique(a, axis=0, return_counts=True)
    assert len(u) == 500 and counts.min() == 3 and counts.max() == 4  # every point, tiled ceil(1800/500)
    c = G.uniform_sample(p, 200, G.scan_rng(0, "08", 4, 1))
    assert len(np.unique(c, axis=0)) == 200  # without replacement when the cloud is larger
    assert not np.array_equal(c, G.uniform_sample(p, 200, G.scan_rng(1, "08", 4, 1)))


def test_ground_disc_is_uniform_in_area_at_lidar_height():
    d = G.ground_disc(1000, 3.5, 1.73, G.scan_rng(0, "00", 0, 2))
    assert d.shape == (1000, 3) and d.dtype == np.float32
    r = np.hypot(d[:, 0], d[:, 1])
    assert r.max() <= 3.5 + 1e-6
    np.testing.assert_allclose(d[:, 2], -1.73, atol=1e-6)
    big = G.ground_disc(200000, 3.5, 1.73, np.random.default_rng(0))
    rb2 = np.hypot(big[:, 0], big[:, 1]) ** 2
    assert abs(rb2.mean() - 3.5**2 / 2) < 0.05  # uniform in area: E[r^2] = R^2 / 2
    assert abs(np.mean(rb2 < (3.5 / 2) ** 2) - 0.25) < 0.01
