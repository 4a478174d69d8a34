"""Fusing an observed scan with its completion: observed points kept, free space respected, beams recovered,
and the z-buffer's priority for observed points."""

from __future__ import annotations

import numpy as np
import pytest

from lidpm_data.drive.fusion import (
    MIN_SPREAD,
    FusionConfig,
    free_space_mask,
    fuse,
    scan_range_image,
    snap_to_observed,
    source_beams,
)
from lidpm_data.sensors import Sensor, get_sensor
from lidpm_data.sensors.resample import cast_mesh, zbuffer
from lidpm_data.synth.mesh import box

SENSOR = Sensor(name="test16", elevation_deg=tuple(np.linspace(10.0, -20.0, 16)), n_azimuth=720, min_range=0.5,
                max_range=100.0)


def _wall_scan(sensor: Sensor = SENSOR, x: float = 10.0):
    """The scan of a wall x = ``x`` (|y| < 30, -3 < z < 6) and a floor z = -1.7: (points, hits)."""
    wall_v, wall_f = box(np.array([x, -30.0, -3.0]), np.array([x + 0.5, 30.0, 6.0]))
    floor_v, floor_f = box(np.array([-40.0, -40.0, -1.8]), np.array([x, 40.0, -1.7]))
    v = np.concatenate([wall_v, floor_v])
    f = np.concatenate([wall_f, floor_f + len(wall_v)])
    res = cast_mesh(v, f, sensor)
    return res.xyz.astype(np.float64), res


def test_free_space_point_in_front_of_wall_is_dropped_and_the_rest_kept():
    scan, _ = _wall_scan()
    el = SENSOR.elevations_rad()
    beam = el[5]  # a beam that hits the wall (elevation 0 deg)
    between = (el[5] + el[6]) / 2  # between two wall rings
    az = 0.3 * np.pi / 180
    d = np.array([np.cos(az), np.sin(az), 0.0])

    def at(elev, r):
        return r * np.array([np.cos(elev) * d[0], np.cos(elev) * d[1], np.sin(elev)])

    wall_r = lambda elev: 10.0 / (np.cos(elev) * d[0])  # noqa: E731
    pts = np.array([
        at(beam, 5.0),  # on a beam, halfway to the wall: observed free space
        at(between, 5.0),  # between two rings, both of which passed it: free space
        at(between, wall_r(between) - 0.02),  # on the wall between rings: new surface, kept
        at(beam, wall_r(beam) + 3.0),  # behind the wall (its shadow): kept
        at(np.deg2rad(25.0), 12.0),  # above the field of view: kept
        at(np.deg2rad(-40.0), 2.0),  # below the field of view: kept
    ])
    fz = fuse(scan, pts, FusionConfig(near_radius=0.0, snap=False))  # points exactly where they were put
    added = fz.xyz[~fz.observed]
    np.testing.assert_allclose(added, pts[2:].astype(np.float32), atol=1e-5)
    assert fz.stats["free"] == 2 and fz.stats["added"] == 4


def test_observed_points_come_first_unchanged_with_labels_and_no_guessed_labels_for_added():
    scan, _ = _wall_scan()
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 300, len(scan)).astype(np.uint32)
    inten = rng.random(len(scan)).astype(np.float32)
    comp = scan[rng.choice(len(scan), 500)] + rng.normal(0, 0.3, (500, 3))
    comp = np.concatenate([comp, [[0.0, 0.0, 30.0]]])  # far above everything: certainly added
    fz = fuse(scan, comp, labels=labels, intensity=inten)
    n = len(scan)
    np.testing.assert_array_equal(fz.xyz[:n], scan.astype(np.float32))
    np.testing.assert_array_equal(fz.labels[:n], labels)
    assert fz.observed[:n].all() and not fz.observed[n:].any()
    from scipy.spatial import cKDTree

    _, nn = cKDTree(scan).query(fz.xyz[n:])
    assert (fz.labels[n:] == 0).all() and fz.stats["labelled"] == 0  # no labels given: unlabelled, not guessed
    np.testing.assert_array_equal(fz.intensity[n:], inten[nn])
    given = np.arange(len(comp), dtype=np.uint32) + 1000
    with_labels = fuse(scan, comp, FusionConfig(snap=False), labels=labels, completed_labels=given)
    kept = cKDTree(comp).query(with_labels.xyz[n:])[1]
    np.testing.assert_array_equal(with_labels.labels[n:], given[kept])  # the given labels of the added points
    d, _ = cKDTree(scan).query(fz.xyz[n:])
    assert (d > FusionConfig().near_radius).all()  # nothing added on top of an observed point
    assert fz.stats["added"] + fz.stats["near"] + fz.stats["free"] == len(comp)
    assert fz.stats["unconfident"] == 0 and fz.stats["kept_share"] == 1.0


def test_no_fused_point_in_observed_free_space_on_a_synthetic_scan(synth_world):
    """Against the synthetic scan's own range image: no added point lies where a ray of the scan passed
    farther than it (tested on the exact beam table of the scanner)."""
    from lidpm_data.formats import kitti

    seq = kitti.open_sequence(synth_world, "00")
    pts = seq.read_scan(3)[:, :3]
    rng = np.random.default_rng(1)
    comp = rng.uniform([-40, -40, -3], [40, 40, 5], (20000, 3))
    cfg = FusionConfig()
    fz = fuse(pts, comp, cfg)
    beams = source_beams(pts)
    img = scan_range_image(pts, beams)
    assert not free_space_mask(fz.xyz[~fz.observed], img, beams, cfg).any()
    assert 0 < fz.stats["free"] < len(comp) and fz.stats["added"] > 0


def test_source_beams_recovers_the_scanner_table(synth_world):
    from lidpm_data.formats import kitti

    sensor = get_sensor("hdl64e")
    pts = kitti.open_sequence(synth_world, "00").read_scan(0)[:, :3]
    beams = source_beams(pts)
    found = np.asarray(beams.elevation_deg)
    truth = np.asarray(sensor.elevation_deg)
    visible = truth[(truth <= found.max() + 0.05) & (truth >= found.min() - 0.05)]
    assert len(found) == len(visible) >= 60  # the beams that hit anything (all but the highest few)
    np.testing.assert_allclose(found, visible, atol=0.02)
    assert beams.n_azimuth == 512  # the world's columns per revolution
    ring = sensor.ring_of_row(sensor.nearest_row(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1]))))
    np.testing.assert_allclose(source_beams(pts, ring=ring).elevation_deg, visible, atol=0.02)


def test_source_beams_refuses_a_scan_without_rings():
    with pytest.raises(Exception, match="too few"):
        source_beams(np.zeros((10, 3)) + 5.0)


def test_zbuffer_secondary_points_never_take_a_cell_an_observed_point_covers():
    sensor = get_sensor("hdl32e")
    _, res = _wall_scan(sensor)
    wall = res.xyz[res.range < 12].astype(np.float64)
    front = wall * 0.9  # nearer than the wall on the same rays
    xyz = np.concatenate([wall, front])
    secondary = np.r_[np.zeros(len(wall), bool), np.ones(len(front), bool)]
    plain = zbuffer(xyz, sensor, surface="nearest")
    assert (plain.source_index >= len(wall)).mean() > 0.9  # without priority the nearer points win
    for surface in ("nearest", "interpolate"):
        prio = zbuffer(xyz, sensor, secondary=secondary, surface=surface)
        assert (prio.source_index < len(wall)).all()  # with it, every cell a wall point covers stays the wall's
    only_front = zbuffer(front, sensor, secondary=np.ones(len(front), bool))
    np.testing.assert_array_equal(only_front.xyz, zbuffer(front, sensor).xyz)  # alone, secondary points fill


def _plane_patch(rng, n=400):
    """Observed points on the plane z = 0.3 x - 1.7 over 4 x 4 m, and completed points over it, 5 cm off."""
    xy = rng.uniform(-2, 2, (n, 2))
    obs = np.column_stack([xy, 0.3 * xy[:, 0] - 1.7])
    cxy = rng.uniform(-1.5, 1.5, (200, 2))
    comp = np.column_stack([cxy, 0.3 * cxy[:, 0] - 1.7 + rng.normal(0, 0.05, 200)])
    return obs, comp


def test_snap_projects_completed_points_onto_an_observed_plane_only():
    rng = np.random.default_rng(3)
    obs, comp = _plane_patch(rng)
    out, moved = snap_to_observed(comp, obs)
    assert moved.all() and out.dtype == np.float32
    normal = np.array([-0.3, 0.0, 1.0]) / np.hypot(0.3, 1.0)
    np.testing.assert_allclose((out - [0, 0, -1.7]) @ normal, 0.0, atol=1e-5)  # on the plane
    shift = out - comp
    np.testing.assert_allclose(np.cross(shift, normal), 0.0, atol=1e-5)  # moved along the normal only
    # far from every observed point (beyond snap_radius), or in a neighbourhood that is no plane: left alone
    far = np.array([[0.0, 0.0, 5.0], [10.0, 10.0, -1.7]])
    blob = rng.normal(0, 0.3, (300, 3)) + [20.0, 0.0, 0.0]
    pts = np.concatenate([far, blob[:5] + 0.01])
    out, moved = snap_to_observed(pts, np.concatenate([obs, blob]))
    assert not moved.any()
    np.testing.assert_array_equal(out, pts.astype(np.float32))


def test_snap_equals_a_plane_fit_point_by_point():
    """Against an independent fit: for each point, its k nearest observed points by brute force, the plane by
    SVD, the flatness test on the singular values."""
    rng = np.random.default_rng(5)
    obs = np.concatenate([_plane_patch(rng)[0], rng.normal(0, 0.4, (200, 3)) + [0.0, 0.0, -1.0]])
    pts = rng.uniform([-2, -2, -2.5], [2, 2, 0.0], (150, 3))
    cfg = FusionConfig()
    out, moved = snap_to_observed(pts, obs, cfg)
    for p, q, m in zip(pts, out, moved, strict=True):
        d = np.linalg.norm(obs - p, axis=1)
        nb = obs[np.argsort(d)[:cfg.snap_k]]
        if np.sort(d)[cfg.snap_k - 1] > cfg.snap_radius:
            assert not m and np.allclose(q, p, atol=1e-6)
            continue
        c = nb.mean(axis=0)
        _, sv, vt = np.linalg.svd(nb - c)
        var = sv ** 2 / cfg.snap_k  # descending
        if var[2] <= cfg.snap_flatness * var[1] and var[1] >= MIN_SPREAD * var[0]:
            assert m
            np.testing.assert_allclose(q, p - ((p - c) @ vt[2]) * vt[2], atol=1e-5)
        else:
            assert not m and np.allclose(q, p, atol=1e-6)
    assert 0 < moved.sum() < len(pts)


def test_fuse_snaps_the_added_points_and_counts_them():
    scan, _ = _wall_scan()
    rng = np.random.default_rng(1)
    wall = scan[np.abs(scan[:, 0] - 10.0) < 0.05]
    comp = wall[rng.choice(len(wall), 300)] + [-0.06, 0.0, 0.0] + rng.normal(0, [0.0, 0.3, 0.3], (300, 3))
    plain = fuse(scan, comp, FusionConfig(snap=False, near_radius=0.0))
    snapped = fuse(scan, comp, FusionConfig(near_radius=0.0))
    added = snapped.xyz[~snapped.observed]
    # (a neighbourhood on one ring, a line of points, is no plane: those stay)
    assert snapped.stats["snapped"] > 0.5 * snapped.stats["added"] > 0 and plain.stats["snapped"] == 0
    on_wall = np.abs(added[:, 0] - 10.0) < 1e-3
    assert on_wall.sum() >= 0.95 * snapped.stats["snapped"]  # snapped onto the wall's plane, x = 10 (a few: the floor)
    assert not (np.abs(plain.xyz[~plain.observed][:, 0] - 10.0) < 1e-3).any()
