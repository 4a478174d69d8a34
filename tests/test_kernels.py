"""The compiled loops (lidpm_data.kernels) against independent numpy formulations of the same rules."""

from __future__ import annotations

import numpy as np
import pytest
from _zbuffer_numpy import zbuffer_numpy

from lidpm_data.geometry import invert_pose, transform
from lidpm_data.kernels import near_in_frame
from lidpm_data.sensors import Sensor, get_sensor
from lidpm_data.sensors.resample import zbuffer

FIELDS = ("xyz", "row", "col", "source_index", "label", "intensity", "ring")


def _street(rng: np.random.Generator, n: int) -> np.ndarray:
    """Ground, two facades, a car-sized box and scattered clutter around the origin (float32)."""
    k = n // 4
    ground = np.c_[rng.uniform(-60, 60, (k, 2)), rng.normal(-1.73, 0.02, k)]
    facade = np.c_[rng.uniform(-60, 60, k), np.where(rng.random(k) < 0.5, -8.0, 9.0) + rng.normal(0, 0.03, k),
                   rng.uniform(-1.7, 8.0, k)]
    car = np.c_[rng.uniform(3, 7.5, k), rng.uniform(-2.5, -0.8, k), rng.uniform(-1.7, -0.2, k)]
    clutter = rng.uniform([-40, -40, -2], [40, 40, 4], (n - 3 * k, 3))
    return np.concatenate([ground, facade, car, clutter]).astype(np.float32)


def _assert_same(ref, new) -> None:
    assert len(ref) == len(new) > 0
    for f in FIELDS:
        a, b = getattr(ref, f), getattr(new, f)
        if a is None:
            assert b is None, f
        else:
            np.testing.assert_array_equal(a, b, err_msg=f)


SENSORS = {
    "hdl32e": get_sensor("hdl32e"),
    "hdl64e": get_sensor("hdl64e"),
    "vlp16": get_sensor("vlp16"),
    # lasers above the origin and per-beam azimuth offsets: every branch of the rule
    "lifted": Sensor(name="lifted", elevation_deg=(8.0, 3.0, 0.5, -2.0, -7.5, -15.0), n_azimuth=900,
                     beam_height_m=(0.2, 0.18, 0.15, 0.13, 0.12, 0.1),
                     azimuth_offset_deg=(-1.5, 0.5, -0.5, 1.5, -2.5, 2.5), max_range=90.0),
    "one-beam": Sensor(name="one-beam", elevation_deg=(-5.0,), n_azimuth=720),
}


@pytest.mark.parametrize("name", sorted(SENSORS))
@pytest.mark.parametrize("surface", ["interpolate", "nearest"])
def test_zbuffer_is_bit_identical_to_the_numpy_formulation(name, surface):
    rng = np.random.default_rng(3)
    xyz = _street(rng, 40_000)
    sensor = SENSORS[name]
    labels = rng.integers(0, 260, len(xyz)).astype(np.uint32)
    inten = rng.random(len(xyz)).astype(np.float32)
    ranks = rng.integers(0, 4, len(xyz)).astype(np.uint8)
    radii = rng.uniform(0.0, 0.3, len(xyz)).astype(np.float32)
    cases = [dict(), dict(secondary=ranks), dict(secondary=ranks > 1, surfel_radius=radii),
             dict(prefer_footprint=False, surfel_radius=0.0), dict(origin=(1.5, -0.5, 0.3), ray_drop=0.2, seed=4)]
    for kw in cases:
        ref = zbuffer_numpy(xyz, sensor, labels=labels, intensity=inten, surface=surface, **kw)
        new = zbuffer(xyz, sensor, labels=labels, intensity=inten, surface=surface, **kw)
        _assert_same(ref, new)


def test_zbuffer_handles_empty_and_out_of_range_inputs():
    sensor = get_sensor("hdl32e")
    for xyz in (np.zeros((0, 3), np.float32), np.array([[0, 0, 0], [500, 0, 0]], np.float32)):
        ref, new = zbuffer_numpy(xyz, sensor), zbuffer(xyz, sensor)
        assert len(ref) == len(new) == 0


def test_zbuffer_on_a_real_scan_matches(shared_data):
    from lidpm_data.formats.pointio import read_cloud

    xyz = read_cloud(shared_data / "LiDiff/lidiff/Datasets/test/000123.ply").xyz  # a full HDL-64E scan
    for name in ("hdl32e", "vlp16"):
        _assert_same(zbuffer_numpy(xyz, get_sensor(name)), zbuffer(xyz, get_sensor(name)))


def test_near_in_frame_matches_the_numpy_crop_and_transform():
    rng = np.random.default_rng(5)
    pts = rng.uniform(-300, 300, (50_000, 3)).astype(np.float32)
    yaw = 0.7
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    pose[:3, 3] = (40.0, -25.0, 1.8)
    ranges = np.array([[0, 1000], [5000, 20000], [30000, 50000]], np.int64)
    idx, local = near_in_frame(pts, ranges[:, 0].copy(), ranges[:, 1].copy(), 40.0, -25.0, 120.0, invert_pose(pose))
    rows = np.concatenate([np.arange(s, e) for s, e in ranges])
    ref = rows[np.hypot(pts[rows, 0] - pose[0, 3], pts[rows, 1] - pose[1, 3]) < 120.0]
    np.testing.assert_array_equal(idx, ref)
    np.testing.assert_array_equal(local, transform(pts[ref], invert_pose(pose)))
    assert 0 < len(idx) < len(rows)


def test_bracket_matches_a_brute_force_lookup():
    """The free-space / occlusion lookup: rows by brute force over every ring's height at the point's distance,
    the column as `columns` numbers them, the nearest return of the column and its neighbours."""
    from lidpm_data.drive.rangeimage import RangeImage, columns
    from lidpm_data.drive.rings import Beams

    rng = np.random.default_rng(8)
    sensor = get_sensor("hdl64e")
    base = Beams.of_sensor(sensor)
    beams = Beams(base.tan_e, np.linspace(0.21, 0.12, base.n_beams), 512, "sensor")  # lasers off the origin
    rho = rng.uniform(2, 60, (beams.n_beams, 512)).astype(np.float32)
    rho[rng.random(rho.shape) < 0.2] = np.inf
    img = RangeImage(beams, rho)
    pts = np.c_[rng.uniform(-50, 50, (20_000, 2)), rng.uniform(-6, 4, 20_000)]
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) > 3.0]  # where the rings' heights are in order (the model's use)
    for p in (pts, pts.astype(np.float32)):
        r_h, inside, ra, rb = img._bracket(p)
        x, y, z = (p[:, k].astype(np.float64) for k in range(3))
        r = np.hypot(x, y)
        below = (beams.row_heights(r) >= z[:, None]).sum(axis=1)
        col = columns(p, 512)
        near3 = np.minimum(np.minimum(rho, np.roll(rho, 1, axis=1)), np.roll(rho, -1, axis=1))
        k = beams.n_beams
        np.testing.assert_array_equal(r_h, r)
        np.testing.assert_array_equal(inside, (below >= 1) & (below < k))
        np.testing.assert_array_equal(ra, near3[np.clip(below - 1, 0, k - 1), col])
        np.testing.assert_array_equal(rb, near3[np.clip(below, 0, k - 1), col])
        assert inside.mean() > 0.2 and np.isfinite(ra).mean() > 0.5


@pytest.mark.parametrize("drop_unanswered,drop_hidden", [(True, True), (True, False), (False, True)])
def test_visible_keeps_what_the_masks_keep(drop_unanswered, drop_hidden):
    """The scene's map visibility in one compiled pass over the bracket lookups (`RangeImage.visible`) keeps
    exactly the points the numpy statement of the rule keeps: the cropped map rounded to float32, then
    `unanswered_or_hidden`'s masks (rows by the plain binary search)."""
    from _rangeimage_numpy import unanswered_or_hidden

    from lidpm_data.drive.rangeimage import RangeImage
    from lidpm_data.drive.rings import Beams

    rng = np.random.default_rng(9)
    base = Beams.of_sensor(get_sensor("hdl64e"))
    beams = Beams(base.tan_e, np.linspace(0.21, 0.12, base.n_beams), 512, "sensor")
    rho = rng.uniform(2, 60, (beams.n_beams, 512)).astype(np.float32)
    rho[rng.random(rho.shape) < 0.2] = np.inf
    rho[:, 100:180] = rho[:12] = np.inf  # no returns at all there (sky, absorbing surfaces)
    img = RangeImage(beams, rho)
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(0.4), -np.sin(0.4)], [np.sin(0.4), np.cos(0.4)]]
    pose[:3, 3] = (10.0, 5.0, 1.7)
    pts = np.c_[rng.uniform(-60, 80, (40_000, 2)), rng.uniform(-5, 6, 40_000)].astype(np.float32)
    ranges = np.array([[0, 15_000], [20_000, 40_000]], np.int64)
    near, local = near_in_frame(pts, ranges[:, 0].copy(), ranges[:, 1].copy(), 10.0, 5.0, 50.0, invert_pose(pose))
    unanswered, hidden = unanswered_or_hidden(img, local.astype(np.float32), 0.5, binary_search=True)
    drop = (unanswered & drop_unanswered) | (hidden & drop_hidden)
    assert 0 < drop.sum() < len(drop) and (unanswered & ~hidden).any() and hidden.any()
    idx, kept = img.visible(local, 0.5, drop_unanswered=drop_unanswered, drop_hidden=drop_hidden)
    np.testing.assert_array_equal(idx, np.flatnonzero(~drop))
    np.testing.assert_array_equal(kept, local.astype(np.float32)[~drop])


def test_slope_table_search_is_the_binary_search():
    """The row count from the slope table equals numpy's searchsorted over the slopes for every kind of value
    (inside, outside, on a slope exactly, NaN, infinities), and rows out of order fall back to the binary search."""
    from lidpm_data.kernels import rows_above, slope_table

    tan_e = np.tan(get_sensor("hdl64e").elevations_rad())  # top to bottom: descending
    height = np.zeros_like(tan_e)
    x = np.r_[np.random.default_rng(3).uniform(-0.6, 0.2, 5000), -tan_e, -tan_e[[0, -1]] + [-1e-12, 1e-12],
              np.nan, np.inf, -np.inf, -5.0, 5.0]
    rho = np.ones_like(x)
    z = -x  # so that -(z - 0) / rho = x
    want = np.searchsorted(-tan_e, x, side="right")
    want[np.isnan(x)] = 0
    for table in (slope_table(tan_e), slope_table(tan_e, 7), (np.zeros(1, np.int64), 0.0, -1.0)):
        got = rows_above(rho, z, tan_e, height, 0.0, 0, *table)
        np.testing.assert_array_equal(got, want)
    shuffled = tan_e.copy()
    shuffled[[3, 4]] = shuffled[[4, 3]]
    assert slope_table(shuffled)[2] == -1.0
