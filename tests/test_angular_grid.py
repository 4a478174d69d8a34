"""The sensor-agnostic fallback of the range image: a fixed angular grid of the data's own resolution, used when
a scan's recovered rings are not reliable."""

from __future__ import annotations

import glob

import numpy as np
import pytest

from lidpm_data.drive.angular_grid import SUBCELLS, grid_rings, reliable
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


def _brute_bracket(img, p, reach):
    """The grid's bracket written plainly: per point, among the nearest returns (over 3 columns) of its cell and
    the ``reach`` cells on either side, the one whose ray passes nearest above it and the one nearest below."""
    near, slope3 = img.nearest3(), img._slope3
    elev0 = np.degrees(np.arctan(img.beams.tan_e[0]))
    cell_deg = elev0 - np.degrees(np.arctan(img.beams.tan_e[1]))
    k = near.shape[0]
    col = columns(p, near.shape[1])
    rho = np.hypot(p[:, 0], p[:, 1])
    out = []
    for i in range(len(p)):
        s = p[i, 2] / rho[i]
        cell = int(np.floor((elev0 - np.degrees(np.arctan2(p[i, 2], rho[i]))) / cell_deg + 0.5))
        cand = [(float(slope3[c, col[i]]), float(near[c, col[i]])) for c in range(max(cell - reach, 0),
                min(cell + reach, k - 1) + 1) if np.isfinite(near[c, col[i]])]
        up = [r for sl, r in sorted(cand) if sl > s][:1]
        dn = [r for sl, r in sorted(cand, reverse=True) if sl <= s][:1]
        out.append((0 < cell < k - 1, up[0] if up else np.inf, dn[0] if dn else np.inf))
    return out


def test_grid_brackets_a_point_by_the_returns_nearest_above_and_below_it():
    """On a grid, each point is bracketed by the returns (of its cell and the cells around it) whose own rays
    pass nearest above and below it, the return of its own cell on the side its ray lies; points in the top and
    bottom cells are outside; the kernel equals the rule written plainly."""
    from lidpm_data.drive import angular_grid as g

    rng = np.random.default_rng(0)
    k, w, step = 12, 64, 0.5
    elev_rows = 2.0 - step * np.arange(k)
    tan_e = np.tan(np.radians(elev_rows))
    rho = np.where(rng.random((k, w)) < 0.4, np.inf, rng.uniform(5, 50, (k, w))).astype(np.float32)
    # each return somewhere in its cell, not at its centre
    slope = np.tan(np.radians(elev_rows[:, None] + rng.uniform(-0.45, 0.45, (k, w)) * step)).astype(np.float32)
    img = RangeImage(Beams(tan_e, np.zeros(k), w, "angular grid"), rho, np.where(np.isfinite(rho), slope, np.nan))
    cell = rng.integers(-1, k + 1, 3000)
    elev = np.radians(2.0 - step * cell + rng.uniform(-0.45, 0.45, len(cell)) * step)
    az, r = rng.uniform(-np.pi, np.pi, len(cell)), rng.uniform(3, 60, len(cell))
    p = np.column_stack([r * np.cos(az), r * np.sin(az), r * np.tan(elev)])
    _, inside, ra, rb = img._bracket(p)
    np.testing.assert_array_equal(inside, (cell > 0) & (cell < k - 1))
    reach = max(1, round(g.SUBCELLS * g.REACH_STEPS))
    want = _brute_bracket(img, p, reach)
    np.testing.assert_array_equal(ra, np.array([u for _, u, _ in want], np.float32))
    np.testing.assert_array_equal(rb, np.array([d for _, _, d in want], np.float32))
    assert np.isfinite(ra).mean() > 0.5 and np.isfinite(rb).mean() > 0.5
    # the return of the point's own cell brackets it on its own side: a point just below a cell's return has it
    # above, the cell's own return, not the next cell's
    one = np.full((k, w), np.inf, np.float32)
    one[5], one[7] = 30.0, 40.0
    sl = np.full((k, w), np.nan, np.float32)
    sl[5], sl[7] = np.tan(np.radians(elev_rows[5])), np.tan(np.radians(elev_rows[7]))
    img1 = RangeImage(Beams(tan_e, np.zeros(k), w, "angular grid"), one, sl)
    e = np.radians(elev_rows[5] - 0.2 * step)
    _, ins, ua, ub = img1._bracket(np.array([[10 * np.cos(e), 0.0, 10 * np.sin(e)]]))
    assert ins[0] and ua[0] == 30.0 and ub[0] == 40.0
    assert not RangeImage(Beams(tan_e[:2], np.zeros(2), w, "angular grid"), rho[:2])._bracket(p)[1].any()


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
