"""Ring recovery (point order, ring ids, elevation peaks), the lasers' cones, and range images."""

from __future__ import annotations

import numpy as np
import pytest

from lidpm_data.drive.rangeimage import RangeImage
from lidpm_data.drive.rings import Beams, recover_rings, ring_ids_from_order
from lidpm_data.sensors import get_sensor
from lidpm_data.sensors.raycast import cast_sensor, make_scene
from lidpm_data.synth.mesh import box, grid


def _street_mesh():
    """A road with two building rows and a box: every lower ray hits something."""
    xy = np.stack(np.meshgrid(np.linspace(-80, 80, 41), np.linspace(-80, 80, 41), indexing="ij"), -1)
    g_v, g_t = grid(xy, np.full(xy.shape[:2], -1.73))
    parts = [(g_v, g_t), box(np.array([-60, 8, -1.73]), np.array([60, 14, 12])),
             box(np.array([-60, -14, -1.73]), np.array([60, -8, 9])),
             box(np.array([5, -2, -1.73]), np.array([7, 1, 0]))]
    verts, tris, off = [], [], 0
    for v, t in parts:
        verts.append(v)
        tris.append(t + off)
        off += len(v)
    return np.concatenate(verts), np.concatenate(tris)


def _scan(sensor, n_azimuth=720):
    v, t = _street_mesh()
    hits = cast_sensor(make_scene(v, t), sensor, n_azimuth=n_azimuth)
    return hits  # ordered by row (top first), then column: a file in sensor order


def test_rings_from_the_point_order_of_a_ring_ordered_scan():
    sensor = get_sensor("hdl32e")
    hits = _scan(sensor)
    rings = recover_rings(hits.xyz)
    assert rings.beams.source == "point order" and rings.as_recorded
    present = np.unique(hits.row)
    assert rings.beams.n_beams == len(present)
    np.testing.assert_allclose(rings.beams.elevation_deg(1e6), np.asarray(sensor.elevation_deg)[present], atol=1e-3)
    np.testing.assert_allclose(rings.beams.height, 0.0, atol=1e-3)
    assert rings.beams.n_azimuth == 720
    # each point's recovered row is its true row (rows without any return are left out of the numbering)
    rank = {r: k for k, r in enumerate(present)}
    np.testing.assert_array_equal(rings.row, [rank[r] for r in hits.row])


def test_cones_of_lasers_mounted_off_the_origin():
    """HDL-64E-like lasers 0.12-0.21 m above the origin: their points' elevation from the origin changes with
    range, the cone fit finds each laser's height."""
    base = get_sensor("hdl64e")
    heights = tuple(np.where(np.arange(base.n_beams) < 32, 0.21, 0.12))
    sensor = base.model_copy(update={"beam_height_m": heights})
    hits = _scan(sensor, 1024)
    rings = recover_rings(hits.xyz)
    assert rings.beams.source == "point order" and rings.beams.n_beams == 64
    np.testing.assert_allclose(rings.beams.height, heights, atol=2e-3)
    np.testing.assert_allclose(np.degrees(np.arctan(rings.beams.tan_e)), base.elevation_deg, atol=2e-3)
    # as seen from the origin, the elevations of one ring spread (they would fool a histogram of elevations)
    e = np.degrees(np.arctan2(hits.xyz[:, 2], np.hypot(hits.xyz[:, 0], hits.xyz[:, 1])))
    assert np.ptp(e[hits.row == 40]) > 0.3
    # the Sensor of the fitted rings, cast again, reproduces the scan's rays
    again = cast_sensor(make_scene(*_street_mesh()), rings.beams.as_sensor(), n_azimuth=1024)
    assert abs(len(again) - len(hits)) < 0.01 * len(hits)


def test_rows_above_counts_the_rays_passing_above_a_point():
    rng = np.random.default_rng(0)
    heights = np.where(np.arange(40) < 20, 0.21, 0.12) + rng.uniform(-0.005, 0.005, 40)  # two blocks of lasers
    beams = Beams(np.tan(np.deg2rad(np.linspace(3, -25, 40))), heights, 1024, "test")
    rho = rng.uniform(3.0, 80, 20000)
    z = rng.uniform(-10, 4, 20000)
    brute = (beams.row_heights(rho) >= z[:, None]).sum(axis=1)
    np.testing.assert_array_equal(beams.rows_above(rho, z), brute)


def test_a_shuffled_scan_falls_back_to_elevation_peaks():
    sensor = get_sensor("hdl32e")
    hits = _scan(sensor)
    perm = np.random.default_rng(1).permutation(len(hits))
    rings = recover_rings(hits.xyz[perm])
    assert rings.beams.source == "elevation peaks" and not rings.as_recorded
    assert rings.beams.n_beams == len(np.unique(hits.row))


def test_ring_ids_column_wins():
    sensor = get_sensor("hdl32e")
    hits = _scan(sensor)
    rings = recover_rings(hits.xyz, ring=sensor.ring_of_row(hits.row))
    assert rings.beams.source == "ring ids"


def test_range_image_free_space_keeps_ground_between_rings_and_what_is_behind():
    sensor = get_sensor("hdl32e")
    hits = _scan(sensor)
    img = RangeImage.from_points(hits.xyz)
    # ground points anywhere (between the rings too) are never free: the ray below them hits the road first
    rng = np.random.default_rng(2)
    gx = rng.uniform(-30, 30, (4000, 2))
    ground = np.column_stack([gx, np.full(len(gx), -1.73)])
    ground = ground[np.linalg.norm(gx, axis=1) > 5]
    assert not img.free(ground).any()
    # a point floating in the middle of the street, in front of the building wall, is free
    air = np.array([[0.0, 6.0, 1.0], [20.0, 5.0, 2.0], [-15.0, -5.0, 1.5]])
    assert img.free(air).all()
    # a point inside the building (behind its wall) is not: the rays stop at the wall
    assert not img.free(np.array([[0.0, 11.0, 2.0], [10.0, -11.0, 3.0]])).any()
    # above the top ring there is nothing to test
    assert not img.free(np.array([[5.0, 0.0, 20.0]])).any()


@pytest.fixture(scope="module")
def real_drive(shared_data):
    import glob

    files = sorted(glob.glob(str(shared_data / "SFND_Lidar_Obstacle_Detection/src/sensors/data/pcd/data_1/*.pcd")))
    if not files:
        pytest.skip("the real drive is not in ../shared/data")
    return files


def test_real_hdl64e_drive_has_64_rings_as_recorded(real_drive):
    from lidpm_data.formats.pointio import read_cloud

    for f in real_drive[:3]:
        rings = recover_rings(read_cloud(f).xyz)
        assert rings.beams.source == "point order" and rings.beams.n_beams == 64 and rings.as_recorded
        assert 1900 < rings.beams.n_azimuth < 2100
        assert 0.1 < rings.beams.height.min() and rings.beams.height.max() < 0.25  # the lasers' mounts
    xyz = read_cloud(real_drive[0]).xyz
    even = ring_ids_from_order(xyz) % 2 == 0
    assert recover_rings(xyz[even]).beams.n_beams == 32


def test_a_motion_compensated_semantickitti_scan_is_not_as_recorded(shared_data):
    from lidpm_data.formats.pointio import read_cloud

    path = shared_data / "LiDiff/lidiff/Datasets/test/000123.ply"
    if not path.is_file():
        pytest.skip("LiDiff's test scan is not in ../shared/data")
    rings = recover_rings(read_cloud(path).xyz)
    assert rings.beams.n_beams == 64 and not rings.as_recorded  # deskewing moved its points off the cones
