"""Ring recovery for the layouts real drivers write (ring by ring, firing order with and without missing
returns, two lidars in one file) on real frames with true ring ids (ids removed before recovery), and on the
synthetic scanner. A recovered row maps to the true ring most of its points have; the share of points in
their true ring is what is measured."""

from __future__ import annotations

import glob

import numpy as np
import pytest

from lidpm_data.drive.rings import recover_rings
from lidpm_data.sensors import get_sensor
from lidpm_data.sensors.raycast import cast_sensor, make_scene
from lidpm_data.store import kept_rings
from lidpm_data.store.layout import RING_SOURCES


def in_true_ring(row: np.ndarray, ring: np.ndarray) -> float:
    """Share of all points whose recovered row's majority true ring is their own (points without a row count
    as wrong)."""
    ok = row >= 0
    table = np.zeros((int(row.max()) + 1, int(ring.max()) + 1), np.int64)
    np.add.at(table, (row[ok], ring[ok]), 1)
    return float(table.max(axis=1).sum()) / len(row)


def check(xyz, ring, lidar=None, source=None, share=0.98):
    rings = recover_rings(xyz, lidar=lidar)
    assert rings.beams.n_beams == len(np.unique(ring))
    assert in_true_ring(rings.row, ring) >= share
    if source:
        assert rings.beams.source == source
    assert rings.confidence["assigned"] >= share
    return rings


# ----------------------------------------------------------------------------- Ouster
def _ouster_frames(shared_data):
    files = sorted(glob.glob(str(shared_data / "ouster/*_decoded.npz")))
    if not files:
        pytest.skip("the Ouster frames are not in ../shared/data")
    for f in files:
        d = np.load(f)
        shift = d["pixel_shift_by_row"]
        for key in sorted(k for k in d.files if k.endswith("_xyz")):
            img = d[key]
            rng = d[key.replace("_xyz", "_range_mm")]
            yield f, key, img, rng, shift


def test_ouster_ring_order_and_firing_order(shared_data):
    """OS1-32 (gradient spacing, 1 frame) and OS1-128 (3 frames): row by row of the destaggered image (ring
    order) and column by column of the staggered one (firing order, per-laser azimuth offsets), zero range
    (no return) left out."""
    seen = 0
    for _f, _key, img, rng, shift in _ouster_frames(shared_data):
        h, w, _ = img.shape
        ring = np.repeat(np.arange(h)[:, None], w, axis=1)
        hit = rng > 0
        check(img[hit], ring[hit], source="point order")
        stag = np.stack([np.roll(img[r], -shift[r], axis=0) for r in range(h)])
        shit = np.stack([np.roll(hit[r], -shift[r]) for r in range(h)])
        xyz, rr = stag.transpose(1, 0, 2)[shit.T], ring.T[shit.T]  # column by column
        rings = check(xyz, rr, source="firing order")
        assert rings.confidence["order_agreement"] > 0.98 and rings.confidence["residual_deg"] < 0.01
        seen += 1
    assert seen == 4


# ----------------------------------------------------------------------------- nuScenes
@pytest.fixture(scope="module")
def nuscenes_sweep(shared_data):
    files = sorted(glob.glob(str(shared_data / "mmdetection3d/demo/data/nuscenes/*.pcd.bin")))
    if not files:
        pytest.skip("the nuScenes sweep is not in ../shared/data")
    a = np.fromfile(files[0], np.float32).reshape(-1, 5)
    return a[:, :3], a[:, 4].astype(np.int64)


def test_nuscenes_file_order_is_firing_order_with_fixed_columns(nuscenes_sweep):
    """The file lists 32 points a firing (no-returns and the car's roof kept, 23 % of points within 1 m):
    each point's position in its column is its ring."""
    xyz, ring = nuscenes_sweep
    check(xyz, ring, source="firing order")


def test_nuscenes_ring_order(nuscenes_sweep):
    xyz, ring = nuscenes_sweep
    az = np.arctan2(xyz[:, 1], xyz[:, 0])
    o = np.lexsort((az, ring))
    check(xyz[o], ring[o], source="point order")


@pytest.mark.xfail(strict=True, reason="12.7 % of the points are no-returns written at the sensor's moving position "
                   "(no geometry; their ring is only in their column, gone once re-sorted) and motion compensation "
                   "bends the near rings (11.5 % of the points on the car's roof): 65.7 % today; with the sensor's "
                   "path known, the cones place 99.7 % of the real returns (87.1 % of all points)")
def test_nuscenes_resorted_into_firing_order(nuscenes_sweep):
    xyz, ring = nuscenes_sweep
    az = np.arctan2(xyz[:, 1], xyz[:, 0])
    o = np.lexsort((ring, az))
    check(xyz[o], ring[o])


# ----------------------------------------------------------------------------- Argoverse 2
def _rotation(qw, qx, qy, qz):
    return np.array([[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
                     [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
                     [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)]])


def test_argoverse2_two_lidars_recovered_per_lidar(shared_data):
    """Two VLP-32C in one file (laser_number < 32 up, >= 32 down), ego frame, float16: each lidar's points moved
    into its sensor frame, recovered per lidar (the firing sequence is not in elevation order: geometry)."""
    import pyarrow.feather as feather

    files = sorted(glob.glob(str(shared_data / "argoverse2/sensor/val/*/sensors/lidar/*.feather")))
    if not files:
        pytest.skip("the Argoverse 2 sweeps are not in ../shared/data")
    for f in files:
        t = feather.read_table(f)
        xyz = np.stack([t.column(c).to_numpy().astype(np.float64) for c in "xyz"], axis=1)
        laser = t.column("laser_number").to_numpy().astype(np.int64)
        cal = feather.read_table(f.split("/sensors/")[0] + "/calibration/egovehicle_SE3_sensor.feather")
        cal = {k: cal.column(k).to_pylist() for k in cal.column_names}
        lidar = (laser >= 32).astype(np.int64)
        local = np.empty_like(xyz)
        for k, name in enumerate(("up_lidar", "down_lidar")):
            j = cal["sensor_name"].index(name)
            rot = _rotation(*(cal[q][j] for q in ("qw", "qx", "qy", "qz")))
            m = lidar == k
            local[m] = (xyz[m] - np.array([cal[q][j] for q in ("tx_m", "ty_m", "tz_m")])) @ rot
        rings = check(local, laser, lidar=lidar)
        assert rings.confidence["lidars"] == 2
        assert set(np.unique(rings.row[lidar == 0])) == set(range(32))  # the up lidar's rows first
        _, counts = kept_rings(local, lidar=lidar)
        assert counts["beams"] == 64 and counts["ring_assigned"] == 1000


# ----------------------------------------------------------------------------- synthetic
def _street(sensor, n_azimuth):
    from tests.test_rings import _street_mesh

    return cast_sensor(make_scene(*_street_mesh()), sensor, n_azimuth=n_azimuth)


def _firing_order_scan(heights, drop=0.15):
    """An HDL-64E-like scan with lasers at ``heights`` above the origin, listed column by column, ``drop`` of
    its returns missing at random."""
    base = get_sensor("hdl64e")
    hits = _street(base.model_copy(update={"beam_height_m": tuple(heights)}), 1024)
    o = np.lexsort((hits.row, hits.col))
    keep = np.random.default_rng(0).random(len(o)) > drop
    return hits.xyz[o][keep], hits.row[o][keep]


def test_synthetic_firing_order_with_missing_returns_and_lasers_off_the_origin():
    """Lasers 0.15 m above the origin, listed column by column, 15 % of returns dropped."""
    xyz, ring = _firing_order_scan(np.full(64, 0.15))
    rings = check(xyz, ring, source="firing order", share=0.999)
    np.testing.assert_allclose(rings.beams.height, 0.15, atol=2e-3)
    arrays, counts = kept_rings(xyz)
    assert RING_SOURCES[counts["ring_source"]] == "firing order" and counts["ring_agreement"] >= 990
    np.testing.assert_array_equal(arrays["ring"], rings.row)


def test_synthetic_firing_order_with_two_blocks_of_laser_heights():
    """HDL-64E-like blocks at 0.21 / 0.12 m (upper / lower), column by column, 15 % of returns dropped: each
    band of elevation gets its block's height before the peaks are found (one common height smears the upper
    block's rings into each other: 66 rows, ~82 %)."""
    from lidpm_data.drive.cone_clusters import block_heights

    heights = np.where(np.arange(64) < 32, 0.21, 0.12)
    xyz, ring = _firing_order_scan(heights)
    rings = check(xyz, ring, source="firing order", share=0.995)
    top = rings.beams.height[:32]  # rows top first: the upper block
    np.testing.assert_allclose(np.sort(rings.beams.height), np.sort(heights), atol=5e-3)
    assert np.all(np.abs(top - 0.21) < 5e-3)
    rho = np.hypot(xyz[:, 0], xyz[:, 1])
    _, found = block_heights(rho[rho > 2], xyz[rho > 2, 2].astype(np.float64), 0.12)
    assert np.isclose(found.min(), 0.12, atol=5e-3) and np.isclose(found.max(), 0.21, atol=5e-3)


def test_block_heights_keep_one_height_for_one_block():
    """A sensor with all lasers at one height (HDL-32E on the synthetic street) gets that height in every band:
    no band's degenerate ring (the ground at one distance) takes a height of its own."""
    from lidpm_data.drive.cone_clusters import block_heights, common_height

    hits = _street(get_sensor("hdl32e").model_copy(update={"beam_height_m": (0.05,) * 32}), 720)
    rho = np.hypot(hits.xyz[:, 0], hits.xyz[:, 1])
    far = rho > 2
    z = hits.xyz[far, 2].astype(np.float64)
    h0 = common_height(rho[far], z)
    _, found = block_heights(rho[far], z, h0)
    assert abs(h0 - 0.05) < 5e-3 and np.all(np.abs(found - h0) < 1e-9)


def test_a_shuffled_scan_is_recovered_from_its_geometry():
    """No order at all: the rings of an HDL-32E scan from the geometry alone, every point in its ring."""
    hits = _street(get_sensor("hdl32e"), 720)
    perm = np.random.default_rng(3).permutation(len(hits))
    rings = check(hits.xyz[perm], hits.row[perm], source="elevation peaks", share=0.999)
    assert not rings.as_recorded


def test_the_firing_order_places_points_the_geometry_cannot():
    """0.09 degree of noise on every point's elevation (rings ~0.4 degree apart): the nearest cone puts ~3 % of
    the points in a neighbouring ring; the order of each column puts most of them back (at 0.1 degree the
    geometry starts to lose a ring, which the order cannot restore)."""
    from lidpm_data.drive.cone_clusters import cluster_rings

    xyz, ring = _firing_order_scan(np.full(64, 0.15))
    y = xyz.astype(np.float64)
    y[:, 2] += np.hypot(y[:, 0], y[:, 1]) * np.tan(np.radians(np.random.default_rng(1).normal(0, 0.09, len(y))))
    geo, _ = cluster_rings(y)
    assert in_true_ring(geo, ring) < 0.98
    rings = check(y, ring, source="firing order", share=0.99)
    assert rings.confidence["order_agreement"] < 0.98  # the order moved the points the geometry misplaced
