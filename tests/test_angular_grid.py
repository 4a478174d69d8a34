"""The sensor-agnostic fallback of the range image: a fixed angular grid of the data's own resolution, used when
a scan's recovered rings are not reliable."""

from __future__ import annotations

import glob

import numpy as np
import pytest

from lidpm_data.drive.angular_grid import SUBCELLS, bracket_rows, grid_rings, reliable
from lidpm_data.drive.rangeimage import RangeImage, columns
from lidpm_data.drive.rings import Beams, recover_rings
from lidpm_data.sensors import get_sensor
from tests.test_rings import _scan


def test_grid_of_a_scan_has_its_resolution_and_keeps_the_free_space_rules():
    sensor = get_sensor("hdl32e")
    hits = _scan(sensor)
    grid = grid_rings(hits.xyz)
    assert grid.beams.source == "angular grid" and not reliable(grid)
    assert abs(grid.confidence["step_deg"] - np.median(-np.diff(sensor.elevation_deg))) < 0.02
    assert grid.beams.n_beams == 31 * SUBCELLS + 1 and grid.beams.n_azimuth == 720  # cells of a fraction of a step
    assert abs(grid.confidence["cell_deg"] * SUBCELLS - grid.confidence["step_deg"]) < 1e-9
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
    assert np.isfinite(img.rho).mean() * SUBCELLS > 0.5
    assert reliable(recover_rings(a[:, :3]))  # its own file order: rings from the firing order


def test_grid_brackets_a_point_by_the_cells_next_to_its_own():
    """Each point in cell k of a grid is bracketed by the cells above and below its own (wholly above and below
    it), the nearest with a return; points in the top and bottom cells are outside."""
    rng = np.random.default_rng(0)
    k, w, step = 12, 64, 0.5
    tan_e = np.tan(np.radians(2.0 - step * np.arange(k)))
    rows = bracket_rows(tan_e, np.zeros((k, w), np.float32))[0]
    assert len(rows) == 2 * (k - 1) and (np.diff(rows) <= 0).all()
    img = RangeImage(Beams(tan_e, np.zeros(k), w, "angular grid"), rng.uniform(5, 50, (k, w)).astype(np.float32))
    cell = rng.integers(0, k, 3000)
    elev = np.radians(2.0 - step * cell + rng.uniform(-0.45, 0.45, len(cell)) * step)
    az, rho = rng.uniform(-np.pi, np.pi, len(cell)), rng.uniform(3, 60, len(cell))
    p = np.column_stack([rho * np.cos(az), rho * np.sin(az), rho * np.tan(elev)])
    _, inside, ra, rb = img._bracket(p)
    np.testing.assert_array_equal(inside, (cell > 0) & (cell < k - 1))
    col, near = columns(p, w), img.nearest3()
    np.testing.assert_array_equal(ra[inside], near[cell[inside] - 1, col[inside]])
    np.testing.assert_array_equal(rb[inside], near[cell[inside] + 1, col[inside]])
    assert not RangeImage(Beams(tan_e[:2], np.zeros(2), w, "angular grid"), img.rho[:2])._bracket(p)[1].any()
    # cells without a return in a column: the nearest cell above (below) with one, at most ``reach`` cells away
    near = np.where(rng.random((k, w)) < 0.5, np.inf, rng.uniform(5, 50, (k, w))).astype(np.float32)
    for reach in (1, 2, 4):
        out = bracket_rows(tan_e, near, reach)[1]
        for m in range(1, k - 1):
            for c in range(w):
                up = [near[j, c] for j in range(m - 1, max(m - 1 - reach, -1), -1) if np.isfinite(near[j, c])]
                dn = [near[j, c] for j in range(m + 1, min(m + 1 + reach, k)) if np.isfinite(near[j, c])]
                assert out[2 * m - 1, c] == (up[0] if up else np.inf) and out[2 * m, c] == (dn[0] if dn else np.inf)


def test_ground_between_close_beams_is_not_seen_through_on_a_coarser_grid():
    """HDL-64E: the grid's step is the median over both blocks, coarser than the upper block's 0.34 degrees, so a
    cell may hold only the beam just above a ground point at 20-40 m; the ray below the point is the next cell's,
    which hits the road in front of it."""
    hits = _scan(get_sensor("hdl64e"))
    grid = grid_rings(hits.xyz)
    assert grid.confidence["step_deg"] > 0.4
    img = RangeImage.from_points(hits.xyz, rings=grid)
    rng = np.random.default_rng(3)
    x, y = rng.uniform(-40, 40, 20000), rng.uniform(-6, 6, 20000)
    ground = np.column_stack([x, y, np.full(len(x), -1.73)])[np.abs(x) > 20]
    assert not img.free(ground).any()
    assert img.free(np.array([[0.0, 6.0, -0.5], [-3.0, -6.0, -1.0], [20.0, 6.0, 0.0]])).all()  # before the walls
