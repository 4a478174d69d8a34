"""The sensor-agnostic fallback of the range image: a fixed angular grid of the data's own resolution, used when
a scan's recovered rings are not reliable."""

from __future__ import annotations

import glob

import numpy as np
import pytest

from lidpm_data.drive.angular_grid import grid_rings, reliable
from lidpm_data.drive.rangeimage import RangeImage
from lidpm_data.drive.rings import recover_rings
from lidpm_data.sensors import get_sensor
from tests.test_rings import _scan


def test_grid_of_a_scan_has_its_resolution_and_keeps_the_free_space_rules():
    sensor = get_sensor("hdl32e")
    hits = _scan(sensor)
    grid = grid_rings(hits.xyz)
    assert grid.beams.source == "angular grid" and not reliable(grid)
    assert abs(grid.confidence["step_deg"] - np.median(-np.diff(sensor.elevation_deg))) < 0.02
    assert grid.beams.n_beams == 32 and grid.beams.n_azimuth == 720
    assert reliable(recover_rings(hits.xyz))
    img = RangeImage.from_points(hits.xyz, rings=grid)
    rng = np.random.default_rng(2)
    gx = rng.uniform(-30, 30, (4000, 2))
    ground = np.column_stack([gx, np.full(len(gx), -1.73)])
    assert not img.free(ground[np.linalg.norm(gx, axis=1) > 5]).any()  # the ray below hits the road first
    assert img.free(np.array([[0.0, 6.0, 1.0], [20.0, 5.0, 2.0], [-15.0, -5.0, 1.5]])).all()
    assert not img.free(np.array([[0.0, 11.0, 2.0], [10.0, -11.0, 3.0]])).any()  # behind the building's wall


def test_unreliable_rings_give_way_to_the_grid(shared_data):
    """nuScenes re-sorted by azimuth: the recovered rings leave a quarter of the points out, the range image
    takes the grid, whose step is the HDL-32E's 1.33 degrees."""
    files = sorted(glob.glob(str(shared_data / "mmdetection3d/demo/data/nuscenes/*.pcd.bin")))
    if not files:
        pytest.skip("the nuScenes sweep is not in ../shared/data")
    a = np.fromfile(files[0], np.float32).reshape(-1, 5)
    xyz = a[np.lexsort((a[:, 4], np.arctan2(a[:, 1], a[:, 0]))), :3]
    assert not reliable(recover_rings(xyz))
    img = RangeImage.from_points(xyz)
    assert img.beams.source == "angular grid" and abs(grid_rings(xyz).confidence["step_deg"] - 1.333) < 0.05
    assert np.isfinite(img.rho).mean() > 0.5
    assert reliable(recover_rings(a[:, :3]))  # its own file order: rings from the firing order
