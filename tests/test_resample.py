"""Resimulation with a new beam pattern: z-buffer and ray casting, their invariants, real scans, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from lidpm_data.errors import DataError
from lidpm_data.formats import kitti
from lidpm_data.formats.pointio import Cloud, write_cloud
from lidpm_data.sensors import SENSORS, Sensor, get_sensor
from lidpm_data.sensors.raycast import cast_sensor, make_scene
from lidpm_data.sensors.resample import ResampleConfig, cast_mesh, raycast, resample, zbuffer

HDL64_PLY = "LiDiff/lidiff/Datasets/test/000123.ply"
NUSCENES = "mmdetection3d/demo/data/nuscenes/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
SMALL32 = SENSORS["hdl32e"].model_copy(update={"name": "hdl32e-512", "n_azimuth": 512})


# ----------------------------------------------------------------------------- scenes
def _box(lo, hi, bottom: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box; no bottom face by default (it would sit on the ground, unseen)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (1, 5, 7, 3)] + [(0, 2, 6, 4)] * bottom
    f = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    return v, f


def _merge(parts):
    vs, fs, labs, off = [], [], [], 0
    for lab, (v, f) in parts:
        vs.append(v)
        fs.append(f + off)
        labs.append(np.full(len(f), lab, np.uint32))
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs), np.concatenate(labs)


def _street():
    """Ground plane, a building row on each side, two cars and a pole: (vertices, triangles, face labels)."""
    ground = (np.array([[-35, -35, -1.73], [35, -35, -1.73], [35, 35, -1.73], [-35, 35, -1.73]]),
              np.array([[0, 1, 2], [0, 2, 3]]))
    return _merge([
        (40, ground),
        (50, _box((-30, 8, -1.73), (30, 14, 6))),
        (50, _box((-30, -16, -1.73), (-4, -10, 8))),
        (10, _box((4, -4, -1.73), (8.5, -2.2, -0.3))),
        (10, _box((-12, 2.5, -1.73), (-7.5, 4.3, -0.2))),
        (80, _box((12, -6.2, -1.73), (12.3, -5.9, 3))),
    ])


def _sample(v, f, labels, n, rng):
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    face = rng.choice(len(f), size=n, p=area / area.sum())
    u = rng.random((n, 2))
    u = np.where(u.sum(axis=1, keepdims=True) > 1, 1 - u, u)
    xyz = a[face] + u[:, :1] * (b[face] - a[face]) + u[:, 1:] * (c[face] - a[face])
    return xyz, labels[face]


def _wall(x, half_y, half_z, spacing, label):
    ys = np.arange(-half_y, half_y + 1e-9, spacing)
    zs = np.arange(-half_z, half_z + 1e-9, spacing)
    yy, zz = np.meshgrid(ys, zs)
    pts = np.stack([np.full(yy.size, float(x)), yy.ravel(), zz.ravel()], axis=1)
    return pts, np.full(len(pts), label, np.uint32)


def _elevation_deg(xyz):
    xyz = np.asarray(xyz, np.float64)
    return np.rad2deg(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))


def _check_on_rings(res, sensor: Sensor):
    """Every point within half the local beam gap of its ring's elevation, at most one per cell."""
    el = np.asarray(sensor.elevation_deg)
    above, below = (np.rad2deg(g) for g in sensor.half_gaps_rad())
    row = sensor.row_of_ring(res.ring)
    assert (row == res.row).all()
    d = _elevation_deg(res.xyz) - el[row]
    assert np.all(np.where(d >= 0, d <= above[row], -d <= below[row]))
    assert np.abs(d).max() < 1e-3  # in fact re-projected onto the beam itself
    cells = res.row.astype(np.int64) * sensor.n_azimuth + res.col
    assert len(np.unique(cells)) == len(cells)
    assert res.ring.min(initial=0) >= 0 and res.ring.max(initial=0) < sensor.n_beams
    rng = np.linalg.norm(res.xyz.astype(np.float64), axis=1)
    assert np.all((rng >= sensor.min_range - 1e-4) & (rng <= sensor.max_range + 1e-4))


# ----------------------------------------------------------------------------- z-buffer
@pytest.mark.parametrize("radius", [0.0, 0.05, 0.3])
@pytest.mark.parametrize("name", ["hdl32e", "vlp16", "hdl64e", "vlp32c"])
def test_zbuffer_points_lie_on_their_rings_one_per_cell(name, radius):
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(30000, 3)) * [20, 20, 3]
    res = zbuffer(xyz, SENSORS[name], surfel_radius=radius)
    assert len(res) > 1000
    _check_on_rings(res, SENSORS[name])


def test_zbuffer_with_azimuth_offsets_and_mount_offset():
    s = Sensor(name="staggered", elevation_deg=(10.0, 5.0, 0.0, -5.0, -10.0), n_azimuth=400,
               azimuth_offset_deg=(1.0, -1.0, 0.5, -0.5, 0.0))
    rng = np.random.default_rng(2)
    xyz = rng.normal(size=(20000, 3)) * [10, 10, 2]
    res = zbuffer(xyz, s, surfel_radius=0.1, origin=(1.0, -2.0, 0.5), surface="nearest")
    _check_on_rings(res, s)
    np.testing.assert_allclose(res.origin, [1.0, -2.0, 0.5])
    # each output keeps its winner's distance to the new origin and lies on the cell's own (offset) ray
    src = xyz[res.source_index] - res.origin
    np.testing.assert_allclose(res.range, np.linalg.norm(src, axis=1), rtol=1e-5)
    dirs = s.ray_directions()[res.row, res.col]
    np.testing.assert_allclose(res.xyz / res.range[:, None], dirs, atol=1e-5)
    np.testing.assert_allclose(res.points_in_source_frame(), res.xyz + res.origin, atol=1e-5)


def test_sensor_mount_offset_is_the_default_origin():
    s = SENSORS["vlp16"].model_copy(update={"mount_offset": (0.0, 0.0, 1.0)})
    xyz = np.random.default_rng(3).normal(size=(5000, 3)) * 10
    a = zbuffer(xyz, s)
    b = zbuffer(xyz, SENSORS["vlp16"], origin=(0, 0, 1.0))
    np.testing.assert_array_equal(a.xyz, b.xyz)
    np.testing.assert_allclose(a.origin, [0, 0, 1.0])
    c = resample(xyz, s, ResampleConfig(mount_offset=(0.0, 0.0, 0.0)))
    assert not np.array_equal(c.xyz, a.xyz) and np.allclose(c.origin, 0)


def test_zbuffer_keeps_the_nearest_wall():
    s = SMALL32
    front, lf = _wall(5.0, 1.0, 1.0, 0.02, 1)
    back, lb = _wall(10.0, 6.0, 4.0, 0.04, 2)
    xyz = np.concatenate([back, front])  # the back wall first, so input order cannot decide
    lab = np.concatenate([lb, lf])
    for radius in (0.0, 0.05, 0.2):
        for surface in ("nearest", "interpolate"):
            res = zbuffer(xyz, s, surfel_radius=radius, labels=lab, surface=surface)
            dirs = res.xyz / res.range[:, None]
            # rays through the front wall's interior (0.1 m margin) must end on it
            t = 5.0 / dirs[:, 0]
            inside = (np.abs(dirs[:, 1] * t) < 0.9) & (np.abs(dirs[:, 2] * t) < 0.9) & (dirs[:, 0] > 0)
            assert inside.sum() > 50
            assert (res.label[inside] == 1).all()
            if surface == "nearest":  # the winner's own distance
                np.testing.assert_allclose(res.range[inside], np.linalg.norm(xyz[res.source_index[inside]], axis=1),
                                           atol=1e-4)
            else:  # between two front-wall points: on the wall (x = 5), never pulled toward the back wall
                assert np.abs(res.xyz[inside, 0] - 5.0).max() < 0.01
            assert np.all(res.range[inside] < 5.0 * 1.2)
            assert (res.label == 2).sum() > 100  # the back wall is still seen around the front wall


@pytest.mark.parametrize("radius", [0.0, 0.05])
def test_interpolated_returns_land_on_a_grazing_ground_plane(radius):
    """A densely sampled road seen at grazing angles: the nearest point of a cell is short of where the ray meets
    the road (it is the cell's point nearest to the sensor); the interpolated return is on the ray's hit."""
    s = SENSORS["hdl64e"]
    rng = np.random.default_rng(5)
    xy = rng.uniform(-40, 40, size=(400_000, 2))
    xyz = np.column_stack([xy, np.full(len(xy), -1.73)])
    errors = {}
    for surface in ("nearest", "interpolate"):
        res = zbuffer(xyz, s, surfel_radius=radius, surface=surface)
        d = res.xyz / res.range[:, None]
        ok = (d[:, 2] < -0.05) & (res.range < 35)  # rays that reach the road within the sampled square
        exact = -1.73 / d[ok, 2]  # where each ray meets z = -1.73
        errors[surface] = np.abs(res.range[ok] - exact)
        assert ok.sum() > 40_000
    assert np.median(errors["interpolate"]) < 0.01
    assert np.median(errors["interpolate"]) < 0.25 * np.median(errors["nearest"])


def test_surfel_radius_closes_holes_in_sparse_surfaces():
    s = SMALL32  # 0.70 deg azimuth step: 0.12 m at 10 m
    front, lf = _wall(10.0, 3.0, 3.0, 0.35, 1)  # sparser than the rays: holes with point projection
    back, lb = _wall(20.0, 12.0, 8.0, 0.05, 2)
    xyz, lab = np.concatenate([front, back]), np.concatenate([lf, lb])
    leaks = []
    for radius in (0.0, 0.3):
        res = zbuffer(xyz, s, surfel_radius=radius, labels=lab, prefer_footprint=False)
        dirs = res.xyz / res.range[:, None]
        t = 10.0 / dirs[:, 0]
        inside = (np.abs(dirs[:, 1] * t) < 2.5) & (np.abs(dirs[:, 2] * t) < 2.5) & (dirs[:, 0] > 0)
        leaks.append(int((res.label[inside] == 2).sum()))
    assert leaks[0] > 20  # point projection: the back wall leaks through the gaps
    assert leaks[1] == 0  # 0.3 m surfels cover them


def test_zbuffer_carries_intensity_and_labels_of_the_winner():
    rng = np.random.default_rng(4)
    xyz = rng.normal(size=(20000, 3)) * [15, 15, 2]
    inten = rng.random(20000).astype(np.float32)
    lab = rng.integers(0, 260, 20000).astype(np.uint32)
    res = zbuffer(xyz, SENSORS["hdl32e"], intensity=inten, labels=lab, surface="nearest")
    np.testing.assert_array_equal(res.intensity, inten[res.source_index])
    np.testing.assert_array_equal(res.label, lab[res.source_index])
    np.testing.assert_allclose(res.range, np.linalg.norm(xyz[res.source_index], axis=1), rtol=1e-6)
    both = zbuffer(xyz, SENSORS["hdl32e"], intensity=inten, labels=lab)  # interpolated: the ray-nearest entry's
    np.testing.assert_array_equal(both.intensity, inten[both.source_index])
    np.testing.assert_array_equal(both.label, lab[both.source_index])
    plain = zbuffer(xyz, SENSORS["hdl32e"])
    assert plain.label is None and (plain.intensity == 0).all()
    k = res.as_kitti()
    assert k.shape == (len(res), 4) and k.dtype == np.float32


def test_zbuffer_of_a_scan_with_its_own_sensor_is_the_scan():
    v, f, labels = _street()
    truth = cast_mesh(v, f, SMALL32, face_labels=labels)
    again = zbuffer(truth.xyz, SMALL32, surfel_radius=0.0, labels=truth.label)
    np.testing.assert_array_equal(again.row, truth.row)
    np.testing.assert_array_equal(again.col, truth.col)
    np.testing.assert_allclose(again.xyz, truth.xyz, atol=1e-4)
    np.testing.assert_array_equal(again.label, truth.label)


def test_ray_drop_is_seeded():
    xyz = np.random.default_rng(5).normal(size=(30000, 3)) * [20, 20, 3]
    full = zbuffer(xyz, SENSORS["hdl32e"])
    a = zbuffer(xyz, SENSORS["hdl32e"], ray_drop=0.3, seed=7)
    b = zbuffer(xyz, SENSORS["hdl32e"], ray_drop=0.3, seed=7)
    c = zbuffer(xyz, SENSORS["hdl32e"], ray_drop=0.3, seed=8)
    np.testing.assert_array_equal(a.xyz, b.xyz)
    assert not np.array_equal(a.xyz, c.xyz)
    assert 0.65 < len(a) / len(full) < 0.75
    kept = {(r, c_) for r, c_ in zip(full.row, full.col, strict=True)}
    assert all((r, c_) in kept for r, c_ in zip(a.row, a.col, strict=True))


@pytest.mark.parametrize(
    ("kwargs", "problem"),
    [({"ray_drop": 1.0}, "ray drop"), ({"surfel_radius": -1.0}, "surfel radius"), ({"origin": (1, 2)}, "offset")],
)
def test_bad_arguments(kwargs, problem):
    with pytest.raises(DataError, match=problem):
        zbuffer(np.zeros((10, 3)) + 5, SENSORS["vlp16"], **kwargs)


def test_bad_shapes():
    with pytest.raises(DataError, match="N x 3"):
        zbuffer(np.zeros((10, 4)), SENSORS["vlp16"])
    with pytest.raises(DataError, match="labels"):
        zbuffer(np.ones((10, 3)), SENSORS["vlp16"], labels=np.zeros(3))


def test_empty_input():
    res = zbuffer(np.zeros((0, 3)), SENSORS["vlp16"], labels=np.zeros(0, np.uint32))
    assert len(res) == 0 and res.label is not None


# ----------------------------------------------------------------------------- meshes and ray casting
def test_cast_mesh_is_the_scanner_output():
    v, f, labels = _street()
    pose = np.eye(4)
    pose[:3, 3] = (2.0, -1.0, 0.0)
    c, s_ = np.cos(0.3), np.sin(0.3)
    pose[:2, :2] = [[c, -s_], [s_, c]]
    res = cast_mesh(v, f, SMALL32, pose=pose, face_labels=labels)
    hits = cast_sensor(make_scene(v, f), SMALL32, pose)
    np.testing.assert_array_equal(res.row, hits.row)
    np.testing.assert_array_equal(res.col, hits.col)
    np.testing.assert_allclose(res.xyz, hits.xyz, atol=1e-5)
    np.testing.assert_array_equal(res.label, labels[hits.triangle])
    _check_on_rings(res, SMALL32)


def test_cast_mesh_equals_the_synthetic_scanner(tmp_path):
    from lidpm_data.synth import SynthConfig, generate_world, load_truth

    root = generate_world(tmp_path / "w", SynthConfig(sequences=["00"], n_scans=3, n_azimuth=512, range_noise=0.0,
                                                      drop_prob=0.0))
    truth = load_truth(root / "sequences" / "00")
    seq = kitti.open_sequence(root, "00")
    sensor = truth.sensor.model_copy(update={"n_azimuth": 512})
    for i in (0, 2):
        v, f, face_labels = truth.mesh_at(i)
        res = cast_mesh(v, f, sensor, pose=truth.lidar_poses[i], face_labels=face_labels)
        pts, lab = seq.read(i)
        np.testing.assert_array_equal(res.xyz, pts[:, :3])
        np.testing.assert_array_equal(res.label, lab & 0xFFFF)


@pytest.mark.slow  # meshes a cloud with open3d: ~5-9 s each
def test_raycast_of_dense_samples_reproduces_the_exact_scan():
    v, f, labels = _street()
    truth = cast_mesh(v, f, SMALL32, face_labels=labels)
    truth_cells = truth.row.astype(np.int64) * SMALL32.n_azimuth + truth.col
    xyz, lab = _sample(v, f, labels, 120_000, np.random.default_rng(6))
    keep = np.linalg.norm(xyz, axis=1) < 40
    xyz, lab = xyz[keep], lab[keep]
    res = raycast(xyz, SMALL32, labels=lab, voxel_size=0.2)
    _check_on_rings(res, SMALL32)
    cells = res.row.astype(np.int64) * SMALL32.n_azimuth + res.col
    common, i_res, i_true = np.intersect1d(cells, truth_cells, return_indices=True)
    near = truth.range[i_true] < 38
    assert near.sum() >= 0.95 * (truth.range < 38).sum()  # the same rays return
    assert len(cells) <= len(common) + 0.02 * len(cells)  # and hardly any others
    err = np.abs(res.range[i_res] - truth.range[i_true])[near]
    assert np.median(err) < 0.005 and np.percentile(err, 90) < 0.02  # at the same range (edges aside)
    assert np.mean(res.label[i_res] == truth.label[i_true]) > 0.95


@pytest.mark.slow  # meshes a cloud with open3d: ~5-9 s each
def test_raycast_drops_hits_far_from_the_input():
    # half a ground plane and one wall: Poisson closes the surface far beyond the samples
    rng = np.random.default_rng(7)
    g = np.column_stack([rng.uniform(0, 20, 30000), rng.uniform(-20, 20, 30000), np.full(30000, -1.7)])
    wall = np.column_stack([np.full(10000, 20.0), rng.uniform(-20, 20, 10000), rng.uniform(-1.7, 3, 10000)])
    xyz = np.concatenate([g, wall])
    strict = raycast(xyz, SMALL32, mesh="poisson", voxel_size=0.25, poisson_depth=8)
    loose = raycast(xyz, SMALL32, mesh="poisson", voxel_size=0.25, poisson_depth=8, max_hit_distance=50.0)
    from scipy.spatial import cKDTree

    d_strict, _ = cKDTree(xyz).query(strict.points_in_source_frame())
    d_loose, _ = cKDTree(xyz).query(loose.points_in_source_frame())
    assert (d_strict <= 0.3 + 0.01 * strict.range + 1e-3).all()
    assert (d_loose > 1.0).sum() > 100  # without the filter Poisson's invented surfaces show up
    assert len(strict) > 0.5 * len(loose) - (d_loose > 1.0).sum()
    _check_on_rings(strict, SMALL32)


@pytest.mark.slow  # meshes a cloud with open3d: ~5-9 s each
def test_raycast_carries_labels_and_intensity_of_the_nearest_source_point():
    v, f, labels = _street()
    xyz, lab = _sample(v, f, labels, 150_000, np.random.default_rng(8))
    inten = (lab / 100.0).astype(np.float32)
    res = raycast(xyz, SMALL32, labels=lab, intensity=inten, ray_drop=0.2, seed=3)
    from scipy.spatial import cKDTree

    _, nn = cKDTree(xyz).query(res.points_in_source_frame())
    np.testing.assert_array_equal(res.source_index, nn)
    np.testing.assert_array_equal(res.label, lab[nn])
    np.testing.assert_array_equal(res.intensity, inten[nn])
    # the same seed drops the same rays as the z-buffer
    zb = zbuffer(xyz, SMALL32, ray_drop=0.2, seed=3)
    full = zbuffer(xyz, SMALL32)
    dropped = set(map(tuple, np.c_[full.row, full.col])) - set(map(tuple, np.c_[zb.row, zb.col]))
    assert not dropped & set(map(tuple, np.c_[res.row, res.col]))


@pytest.mark.slow  # meshes a cloud with open3d: ~5-9 s each
def test_raycast_with_a_mount_offset_sees_from_the_new_origin():
    v, f, labels = _street()
    xyz, lab = _sample(v, f, labels, 150_000, np.random.default_rng(9))
    origin = np.array([1.0, 0.5, 1.0])
    res = raycast(xyz, SMALL32, origin=origin, labels=lab)
    pose = np.eye(4)
    pose[:3, 3] = origin
    truth = cast_mesh(v, f, SMALL32, pose=pose, face_labels=labels)
    _check_on_rings(res, SMALL32)
    common, i_res, i_true = np.intersect1d(res.row * 10000 + res.col, truth.row * 10000 + truth.col,
                                           return_indices=True)
    assert len(common) > 0.85 * len(truth)
    assert np.median(np.abs(res.range[i_res] - truth.range[i_true])) < 0.03


def test_resample_dispatches_on_the_config():
    xyz = np.random.default_rng(10).normal(size=(5000, 3)) * 10
    assert resample(xyz, SENSORS["vlp16"]).method == "zbuffer"
    cfg = ResampleConfig(method="zbuffer", surfel_radius=0.0, ray_drop=0.5, seed=1)
    a, b = resample(xyz, SENSORS["vlp16"], cfg), resample(xyz, SENSORS["vlp16"], cfg, seed=2)
    assert not np.array_equal(a.xyz, b.xyz)
    with pytest.raises(ValueError):
        ResampleConfig(method="splat")
    with pytest.raises(ValueError):
        ResampleConfig(unknown=1)


# ----------------------------------------------------------------------------- real scans
def test_real_hdl64e_scan_to_32_beams(shared_data):
    from lidpm_data.formats.pointio import read_cloud

    cloud = read_cloud(shared_data / HDL64_PLY)
    for name in ("hdl32e", "kitti64-32"):
        res = zbuffer(cloud.xyz, get_sensor(name))
        _check_on_rings(res, SENSORS[name])
        assert len(np.unique(res.ring)) <= 32
        assert len(res) > 15000
    # the HDL-64E spans +2..-25 deg: 32beam rings above +2.7 deg stay empty
    res = zbuffer(cloud.xyz, SENSORS["hdl32e"])
    el = np.asarray(SENSORS["hdl32e"].elevation_deg)
    assert el[res.row].max() < 6.0
    # kitti64-32 keeps every other HDL-64E beam: the table's own rings are well populated
    k32 = zbuffer(cloud.xyz, SENSORS["kitti64-32"], surfel_radius=0.0)
    assert np.bincount(k32.ring, minlength=32)[:28].min() > 100


def test_real_nuscenes_sweep_rings_are_recovered(shared_data):
    from lidpm_data.formats.pointio import read_cloud

    cloud = read_cloud(shared_data / NUSCENES)
    s = SENSORS["hdl32e"]
    res = zbuffer(cloud.xyz, s, surfel_radius=0.0, intensity=cloud.intensity)
    _check_on_rings(res, s)
    src_range = np.linalg.norm(cloud.xyz[res.source_index], axis=1)
    far = src_range > 10.0
    assert far.sum() > 10000
    assert np.mean(cloud.ring[res.source_index][far] == res.ring[far]) > 0.995
    # per-ring median elevation of the resampled sweep sits on the hdl32e table, and near the sweep's own
    elev = _elevation_deg(res.xyz)
    for ring in range(32):
        m = res.ring == ring
        assert m.sum() > 100
        assert abs(np.median(elev[m]) - s.elevation_deg[s.row_of_ring(ring)]) < 0.01
    np.testing.assert_array_equal(res.intensity, cloud.intensity[res.source_index])


# ----------------------------------------------------------------------------- command line
def _run(*args):
    from pipelines.cli import app

    return CliRunner().invoke(app, ["resample", *map(str, args)])


def _scene_cloud(n=40_000, seed=11):
    v, f, labels = _street()
    xyz, lab = _sample(v, f, labels, n, np.random.default_rng(seed))
    return xyz.astype(np.float32), lab


def test_cli_file_input(tmp_path):
    xyz, lab = _scene_cloud()
    write_cloud(tmp_path / "scan.ply", Cloud(xyz, (lab / 100).astype(np.float32)))
    res = _run(tmp_path / "scan.ply", "--sensor", "32beam", "--out", tmp_path / "out")
    assert res.exit_code == 0, res.output
    seq = kitti.open_sequence(tmp_path / "out", "00")
    assert seq.scan_ids == ["000000"] and not seq.has_labels
    pts = seq.read_scan(0)
    expect = zbuffer(xyz, SENSORS["hdl32e"])
    np.testing.assert_array_equal(pts[:, :3], expect.xyz)
    np.testing.assert_allclose(pts[:, 3], lab[expect.source_index] / 100, rtol=1e-6)
    assert (tmp_path / "out/sequences/00/sources.txt").read_text().startswith("000000\t")
    meta = json.loads((tmp_path / "out/sequences/00/resample.json").read_text())
    assert meta["sensor"]["name"] == "hdl32e" and meta["config"]["method"] == "zbuffer"
    assert not list((tmp_path / "out").glob(".resample-tmp*"))


def test_cli_folder_of_clouds_keeps_numeric_ids(tmp_path):
    xyz, _ = _scene_cloud(20_000)
    (tmp_path / "in").mkdir()
    np.save(tmp_path / "in" / "000007.npy", xyz)
    kitti.write_bin(tmp_path / "in" / "000012.bin", xyz[:10_000])
    res = _run(tmp_path / "in", "--sensor", "vlp16", "--out", tmp_path / "out", "--ray-drop", "0.2", "--seed", "4")
    assert res.exit_code == 0, res.output
    seq = kitti.open_sequence(tmp_path / "out", "00")
    assert seq.scan_ids == ["000007", "000012"] and not seq.has_labels
    a = seq.read_scan(0)
    again = _run(tmp_path / "in", "--sensor", "vlp16", "--out", tmp_path / "out2", "--ray-drop", "0.2", "--seed", "4")
    assert again.exit_code == 0
    np.testing.assert_array_equal(a, kitti.open_sequence(tmp_path / "out2", "00").read_scan(0))


def test_cli_resume_never_promotes_a_killed_writers_temporary_file(tmp_path, monkeypatch):
    """A run killed inside a write leaves ``.NNNNNN.label.tmpPID`` in ``.resample-tmp``; the resuming run
    deletes it, so the finished sequence holds exactly the reference run's files."""
    xyz, lab = _scene_cloud(20_000)
    scans = [np.c_[xyz, np.full(len(xyz), 0.5, np.float32)] for _ in range(3)]
    kitti.write_sequence(tmp_path / "ds", "00", scans, [lab] * 3, lidar_pose=np.stack([np.eye(4)] * 3))
    assert _run(tmp_path / "ds", "--sensor", "16beam", "--out", tmp_path / "ref").exit_code == 0
    real = kitti.write_label
    calls = []

    def killed_in_the_third_label(path, labels):
        calls.append(path)
        if len(calls) == 3:  # the writer's temporary file is on disk, the rename never happens
            path.with_name(f".{path.name}.tmp999999").write_bytes(b"half")
            raise KeyboardInterrupt
        real(path, labels)

    monkeypatch.setattr(kitti, "write_label", killed_in_the_third_label)
    assert _run(tmp_path / "ds", "--sensor", "16beam", "--out", tmp_path / "out").exit_code != 0  # "Aborted!"
    assert list((tmp_path / "out/.resample-tmp/00/labels").glob(".*.tmp999999"))
    monkeypatch.setattr(kitti, "write_label", real)
    res = _run(tmp_path / "ds", "--sensor", "16beam", "--out", tmp_path / "out")
    assert res.exit_code == 0, res.output

    def files(root):
        return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())

    assert files(tmp_path / "out") == files(tmp_path / "ref")


def test_cli_kitti_tree_with_poses_and_mount_offset(tmp_path):
    xyz, lab = _scene_cloud(20_000)
    scans = [np.c_[xyz, np.full(len(xyz), 0.5, np.float32)] for _ in range(2)]
    poses = np.stack([np.eye(4)] * 2)
    poses[1, :3, 3] = (1.0, 2.0, 0.0)
    kitti.write_sequence(tmp_path / "ds", "08", scans, [lab, lab], lidar_pose=poses)
    kitti.write_sequence(tmp_path / "ds", "09", scans[:1], [lab], lidar_pose=poses[:1])
    res = _run(tmp_path / "ds", "--sensor", "16beam", "--out", tmp_path / "out", "--sequences", "8",
               "--mount-offset", "0,0,0.5", "--method", "raycast")
    assert res.exit_code == 0, res.output
    assert not (tmp_path / "out/sequences/09").exists()
    seq = kitti.open_sequence(tmp_path / "out", "08")
    assert len(seq) == 2 and seq.has_labels
    np.testing.assert_allclose(seq.poses[:, :3, 3], poses[:, :3, 3] + [0, 0, 0.5], atol=1e-9)
    pts, out_lab = seq.read(1)
    assert len(pts) > 1000 and (pts[:, 3] == 0.5).all()
    assert set(np.unique(out_lab)) <= set(np.unique(lab))
    el = _elevation_deg(pts[:, :3])
    rows = SENSORS["vlp16"].nearest_row(np.deg2rad(el))
    assert np.abs(el - np.asarray(SENSORS["vlp16"].elevation_deg)[rows]).max() < 1e-3


def test_cli_unknown_sensor_lists_the_valid_ones(tmp_path):
    xyz, _ = _scene_cloud(1000)
    np.save(tmp_path / "a.npy", xyz)
    res = _run(tmp_path / "a.npy", "--sensor", "hdl65", "--out", tmp_path / "out")
    assert res.exit_code == 2
    for name in ("hdl64e", "hdl32e", "vlp16", "32beam", "kitti64-32"):
        assert name in res.output
    assert not (tmp_path / "out").exists()


def test_cli_custom_sensor_file(tmp_path):
    xyz, _ = _scene_cloud(20_000)
    np.save(tmp_path / "a.npy", xyz)
    (tmp_path / "mine.yaml").write_text("fov_up: 5\nfov_down: -25\nn_beams: 8\nn_azimuth: 600\n")
    res = _run(tmp_path / "a.npy", "--sensor", tmp_path / "mine.yaml", "--out", tmp_path / "out")
    assert res.exit_code == 0, res.output
    pts = kitti.open_sequence(tmp_path / "out", "00").read_scan(0)
    el = _elevation_deg(pts[:, :3])
    assert len(np.unique(np.round(el, 3))) <= 8


@pytest.mark.parametrize(
    ("extra", "problem"),
    [(["--method", "splat"], "--method"), (["--mount-offset", "1,2"], "mount-offset"),
     (["--mesh", "alpha"], "--mesh")],
)
def test_cli_bad_options(tmp_path, extra, problem):
    np.save(tmp_path / "a.npy", np.ones((10, 3), np.float32) * 5)
    res = _run(tmp_path / "a.npy", "--sensor", "32beam", "--out", tmp_path / "out", *extra)
    assert res.exit_code == 2
    assert problem in res.output
    assert not (tmp_path / "out" / "sequences").exists()


def test_cli_bad_scan_leaves_nothing(tmp_path):
    xyz, _ = _scene_cloud(5000)
    (tmp_path / "in").mkdir()
    np.save(tmp_path / "in" / "000000.npy", xyz)
    (tmp_path / "in" / "000001.bin").write_bytes(b"\0" * 10)  # not a multiple of 16 bytes
    res = _run(tmp_path / "in", "--sensor", "32beam", "--out", tmp_path / "out")
    assert res.exit_code == 2
    assert "000001.bin" in res.output
    assert not (tmp_path / "out").exists()


def test_cli_refuses_to_overwrite(tmp_path):
    xyz, lab = _scene_cloud(5000)
    kitti.write_sequence(tmp_path / "ds", "00", [np.c_[xyz, np.zeros(len(xyz), np.float32)]], [lab])
    same = _run(tmp_path / "ds", "--sensor", "32beam", "--out", tmp_path / "ds")
    assert same.exit_code == 2 and "overwrite the input" in same.output
    assert kitti.open_sequence(tmp_path / "ds", "00").read_scan(0).shape == (5000, 4)
    assert _run(tmp_path / "ds", "--sensor", "32beam", "--out", tmp_path / "out").exit_code == 0
    again = _run(tmp_path / "ds", "--sensor", "32beam", "--out", tmp_path / "out")
    assert again.exit_code == 2 and "--overwrite" in again.output
    assert _run(tmp_path / "ds", "--sensor", "16beam", "--out", tmp_path / "out", "--overwrite").exit_code == 0
    meta = json.loads((tmp_path / "out/sequences/00/resample.json").read_text())
    assert meta["sensor"]["name"] == "vlp16"


def test_cli_missing_input(tmp_path):
    res = _run(tmp_path / "nothing", "--sensor", "32beam", "--out", tmp_path / "out")
    assert res.exit_code == 2 and "does not exist" in res.output
    (tmp_path / "empty").mkdir()
    res = _run(tmp_path / "empty", "--sensor", "32beam", "--out", tmp_path / "out")
    assert res.exit_code == 2 and "no point-cloud files" in res.output


@pytest.fixture(scope="module")
def small_store(tmp_path_factory):
    from _buildtools import SMALL, tiny_world

    from lidpm_data.store import open_store
    from lidpm_data.store.build_config import BuildConfig
    from pipelines.build import build

    root = tiny_world(tmp_path_factory.mktemp("kitti"), n_scans=3)
    path = tmp_path_factory.mktemp("st") / "s.zarr"
    build(root, path, config=BuildConfig(**SMALL))
    store = open_store(path, mode="a")
    store.create_run("toy", {"what": "test"})
    store.write_run("toy", "00", 1, store.read_gt("00", 1))
    return path


def test_cli_store_stages(tmp_path, small_store):
    from lidpm_data.store import open_store

    store = open_store(small_store)
    need = _run(small_store, "--sensor", "32beam", "--out", tmp_path / "o")
    assert need.exit_code == 2 and "--stage" in need.output and "toy" in need.output
    raw = _run(small_store, "--stage", "raw", "--sensor", "32beam", "--out", tmp_path / "raw")
    assert raw.exit_code == 0, raw.output
    seq = kitti.open_sequence(tmp_path / "raw", "00")
    assert len(seq) == 3 and seq.has_labels
    pts, lab = store.read_raw("00", 2)
    expect = zbuffer(pts[:, :3], SENSORS["hdl32e"], intensity=pts[:, 3], labels=lab)
    got, got_lab = seq.read(2)
    np.testing.assert_array_equal(got, expect.as_kitti())
    np.testing.assert_array_equal(got_lab, expect.label)
    np.testing.assert_allclose(seq.poses, store.poses("00"), atol=1e-9)
    gt = _run(small_store, "--stage", "gt", "--sensor", "16beam", "--out", tmp_path / "gt")
    assert gt.exit_code == 0, gt.output
    g_pts, g_lab = kitti.open_sequence(tmp_path / "gt", "00").read(0)
    assert len(g_pts) > 100 and set(np.unique(g_lab)) <= {10, 40, 50}  # static classes of the map only
    run = _run(small_store, "--stage", "run:toy", "--source", "completion", "--sensor", "32beam",
               "--out", tmp_path / "run")
    assert run.exit_code == 0, run.output
    r_seq = kitti.open_sequence(tmp_path / "run", "00")
    assert len(r_seq) == 1 and not r_seq.has_labels
    np.testing.assert_allclose(r_seq.poses[0], store.pose("00", 1), atol=1e-9)
    np.testing.assert_array_equal(r_seq.read_scan(0)[:, :3], zbuffer(store.read_run("toy", "00", 1),
                                                                     SENSORS["hdl32e"]).xyz)
    # --source fused: the run's fused scene (fused now: this run predates fusion), labelled
    from pipelines.resampling import fused_scene, run_scene
    from pipelines.scenes import StoreScenes

    fused = _run(small_store, "--stage", "run:toy", "--source", "fused", "--sensor", "32beam",
                 "--out", tmp_path / "fused")
    assert fused.exit_code == 0, fused.output
    f_seq = kitti.open_sequence(tmp_path / "fused", "00")
    assert len(f_seq) == 1 and f_seq.has_labels
    xyz, inten, lab, secondary, _ = fused_scene(store, "toy", "00", 1)
    expect = zbuffer(xyz, SENSORS["hdl32e"], intensity=inten, labels=lab, secondary=secondary)
    got, got_lab = f_seq.read(0)
    np.testing.assert_array_equal(got, expect.as_kitti())
    np.testing.assert_array_equal(got_lab, expect.label)
    # by default a run is resimulated from its sequence scene (built now: this run predates scenes), with the
    # provenance of every point beside it
    scene = _run(small_store, "--stage", "run:toy", "--sensor", "32beam", "--out", tmp_path / "scene")
    assert scene.exit_code == 0, scene.output
    s_seq = kitti.open_sequence(tmp_path / "scene", "00")
    xyz, inten, lab, ranks, source = run_scene(StoreScenes(store), "toy", "00", 1, same_origin=True)
    expect = zbuffer(xyz, SENSORS["hdl32e"], intensity=inten, labels=lab, secondary=ranks)
    got, got_lab = s_seq.read(0)
    np.testing.assert_array_equal(got, expect.as_kitti())
    np.testing.assert_array_equal(got_lab, expect.label)
    provenance = np.fromfile(tmp_path / "scene/sequences/00/source/000001.bin", np.uint8)
    np.testing.assert_array_equal(provenance, source[expect.source_index])
    assert set(np.unique(provenance)) <= {0, 1, 2} and (provenance == 1).any()  # the map fills rays
    bad_src = _run(small_store, "--stage", "raw", "--source", "fused", "--sensor", "32beam", "--out", tmp_path / "z")
    assert bad_src.exit_code == 2 and "run stages only" in bad_src.output
    bad = _run(small_store, "--stage", "run:nope", "--sensor", "32beam", "--out", tmp_path / "x")
    assert bad.exit_code == 2 and "nope" in bad.output
    assert _run(small_store, "--stage", "maps", "--sensor", "32beam", "--out", tmp_path / "x").exit_code == 2
    not_store = _run(tmp_path / "raw", "--stage", "raw", "--sensor", "32beam", "--out", tmp_path / "y")
    assert not_store.exit_code == 2 and "store input only" in not_store.output


def test_cli_store_stage_into_the_store(tmp_path, small_store):
    """Without --out a store stage is resampled into the store itself: the same scans as the KITTI tree,
    plus ring ids; an existing set needs --overwrite; a failing scan leaves no set behind."""
    import shutil

    from lidpm_data.store import open_store

    store_path = tmp_path / "s.zarr"
    shutil.copytree(small_store, store_path)
    res = _run(store_path, "--stage", "raw", "--sensor", "32beam")
    assert res.exit_code == 0, res.output
    st = open_store(store_path)
    assert st.resampled_names() == ["hdl32e_raw"]
    assert st.resampled_config("hdl32e_raw")["sensor"]["name"] == "hdl32e"
    assert st.resampled_keys("hdl32e_raw") == [("00", 0), ("00", 1), ("00", 2)]
    tree = _run(store_path, "--stage", "raw", "--sensor", "32beam", "--out", tmp_path / "tree")
    assert tree.exit_code == 0, tree.output
    seq = kitti.open_sequence(tmp_path / "tree", "00")
    for i in range(3):
        got = st.read_resampled("hdl32e_raw", "00", i)
        pts, lab = seq.read(i)
        np.testing.assert_array_equal(got["points"], pts)
        np.testing.assert_array_equal(got["labels"], lab)
        elev = np.arctan2(pts[:, 2].astype(np.float64), np.hypot(pts[:, 0], pts[:, 1]).astype(np.float64))
        np.testing.assert_array_equal(got["ring"], SENSORS["hdl32e"].ring_of_row(SENSORS["hdl32e"].nearest_row(elev)))
    # the same command again resumes the set: every scan finished, none resimulated, none rewritten
    stamps = {p: p.stat().st_mtime_ns for p in (store_path / "resampled/hdl32e_raw/00").rglob("*") if p.is_file()}
    again = _run(store_path, "--stage", "raw", "--sensor", "32beam")
    assert again.exit_code == 0 and "3 kept from an earlier run" in again.output, again.output
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    other = _run(store_path, "--stage", "raw", "--sensor", "32beam", "--ray-drop", "0.1")
    assert other.exit_code == 2 and "config.ray_drop" in other.output and "--overwrite" in other.output
    assert len(other.output.strip().splitlines()) == 1
    named = _run(store_path, "--stage", "run:toy", "--source", "completion", "--sensor", "16beam", "--name", "toy16")
    assert named.exit_code == 0, named.output
    toy = open_store(store_path).read_resampled("toy16", "00", 1)
    assert "labels" not in toy and toy["points"].shape[1] == 4 and toy["ring"].max() < 16
    from pipelines.cli import app

    info = CliRunner().invoke(app, ["info", str(store_path)])
    assert info.exit_code == 0 and "hdl32e_raw" in info.output and "toy16" in info.output
    assert _run(tmp_path / "tree", "--stage", "raw", "--sensor", "32beam").exit_code == 2  # not a store: --out
    bad = _run(store_path, "--stage", "raw", "--sensor", "32beam", "--name", "x", "--out", tmp_path / "t2")
    assert bad.exit_code == 2 and "--name" in bad.output
