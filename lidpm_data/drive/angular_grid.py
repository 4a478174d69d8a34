"""A sensor-agnostic stand-in for a scan's rings: a spherical grid of fixed angular steps, measured from the
data's own resolution, for the range image's visibility tests when the rings cannot be trusted (issue 30).

The grid's rows are rays from the origin (lasers on the origin) at a fixed elevation step, from the highest
point's elevation down: :data:`SUBCELLS` cells per step of the scan's vertical resolution, the median elevation
step between points that are neighbours in elevation within one azimuth bin (steps under :data:`MIN_STEP_DEG`, two
returns of one ring, left out). The columns per turn are measured as for rings
(:func:`lidpm_data.drive.rings.azimuth_columns`). :func:`reliable` says when a recovery's rings are good enough
(:attr:`lidpm_data.drive.rings.Rings.confidence`).

A cell is not a ray: it holds the returns of whatever beams passed within half a cell of its centre, above a
point in it as well as below. The range image's tests therefore bracket a point on the grid by the nearest cells
with a return above and below its own (:func:`bracket_rows`), which lie wholly above and wholly below it.
Bracketed by its own cell (as a ring's ray would be), a ground point whose cell held only the beam just above it
took that beam's farther return for the ray below and was "seen through": with one cell per median step (0.43
degrees on HDL-64E, whose upper block is 0.34 degrees apart) the synthetic drive's static map lost 3.7 points at
20-40 m. Cells of half a step keep the bracketing rays near the point (movers' trails are removed almost as well
as on rings); empty cells between beams are skipped, at most :data:`REACH_STEPS` steps away.

Angles in degrees, the scan's own frame (metres).
"""

from __future__ import annotations

import numpy as np

from ..errors import DataError
from .rings import Beams, Rings, azimuth_columns, confidence

#: :attr:`~lidpm_data.drive.rings.Beams.source` of a grid.
GRID_SOURCE = "angular grid"
#: Elevation steps smaller than this (degrees) are one ring's noise, not the step between rings.
MIN_STEP_DEG = 0.05
#: Azimuth bin (degrees) within which neighbours in elevation are taken.
AZIMUTH_BIN_DEG = 0.5
#: The most rows a grid has (its step grows to fit them).
MAX_ROWS = 512
#: Cells per measured step: each cell spans a fraction of the beams' spacing, so it seldom holds two beams.
SUBCELLS = 2
#: How many cells away (in measured steps) the nearest return above or below a point is looked for.
REACH_STEPS = 1.0
#: Rings are reliable when at least this share of points has one.
MIN_ASSIGNED = 0.9


def vertical_step_deg(elev_deg: np.ndarray, az: np.ndarray) -> float:
    """The scan's vertical resolution (degrees): median step between neighbours in elevation within each
    :data:`AZIMUTH_BIN_DEG` azimuth bin, steps under :data:`MIN_STEP_DEG` left out."""
    col = np.floor((az + np.pi) / np.radians(AZIMUTH_BIN_DEG)).astype(np.int64)
    order = np.lexsort((elev_deg, col))
    step = np.diff(elev_deg[order])[col[order][1:] == col[order][:-1]]
    step = step[step >= MIN_STEP_DEG]
    if len(step) < 10:
        raise DataError(None, "too few neighbouring points to measure the scan's vertical resolution")
    return float(np.median(step))


def grid_rings(xyz: np.ndarray, min_range: float = 1.0) -> Rings:
    """The scan's points on a fixed angular grid (:class:`~lidpm_data.drive.rings.Rings`, source "angular
    grid", row 0 the top row, -1 for points nearer than ``min_range`` metres)."""
    p = np.asarray(xyz)[:, :3].astype(np.float64)
    rho = np.hypot(p[:, 0], p[:, 1])
    use = np.linalg.norm(p, axis=1) > min_range
    if use.sum() < 100:
        raise DataError(None, f"{int(use.sum())} points beyond {min_range} m: too few for a range image")
    elev = np.degrees(np.arctan2(p[:, 2], rho))
    az = np.arctan2(p[:, 1], p[:, 0])
    top, bottom = float(elev[use].max()), float(elev[use].min())
    measured = vertical_step_deg(elev[use], az[use])
    step = max(measured / SUBCELLS, (top - bottom) / (MAX_ROWS - 1))
    n_rows = int(np.floor((top - bottom) / step + 0.5)) + 1
    row = np.where(use, np.clip(np.floor((top - elev) / step + 0.5), 0, n_rows - 1), -1).astype(np.int32)
    tan_e = np.tan(np.radians(top - step * np.arange(n_rows)))
    beams = Beams(tan_e, np.zeros(n_rows), azimuth_columns(p, row), GRID_SOURCE)
    return Rings(row, beams, False, {**confidence(p, row, beams), "step_deg": measured, "cell_deg": step})


def bracket_rows(tan_e: np.ndarray, near3: np.ndarray, reach: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The rays that bracket points on a grid of rows ``tan_e`` (cell centres, top down, one step apart) with
    nearest returns ``near3`` (K, W): (slopes, returns) of ``2 (K - 1)`` rows that the range image's kernels
    take in place of the cells (:func:`lidpm_data.kernels.bracket`). Each inner cell edge is two rows at the
    edge's slope, first the ray below the points above the edge, then the ray above the points below it: a point in
    cell ``k`` is bracketed by the nearest cells above and below its own that hold a return in its column, at most
    ``reach`` cells away (none: no return), and points in the top or bottom cell are outside. Under three cells, no
    point is inside (one row without returns)."""
    tan_e = np.asarray(tan_e, np.float64)
    k, w = near3.shape
    if k < 3:
        return tan_e[:1].copy(), np.full((1, w), np.inf, np.float32)
    rows = np.arange(k)[:, None]
    has = np.isfinite(near3)
    last = np.maximum.accumulate(np.where(has, rows, -k - reach - 1), axis=0)  # nearest return at or above
    first = np.minimum.accumulate(np.where(has, rows, 2 * k + reach + 1)[::-1], axis=0)[::-1]  # at or below
    cols = np.arange(w)[None]
    above = np.where(rows[1:] - last[:-1] <= reach, near3[np.clip(last[:-1], 0, k - 1), cols], np.inf)
    below = np.where(first[1:] - rows[:-1] <= reach, near3[np.clip(first[1:], 0, k - 1), cols], np.inf)
    # above[m - 1]: for the points of cell m (rows strictly above it); below[m - 1]: for those of cell m - 1
    out = np.empty((2 * (k - 1), w), np.float32)
    out[0::2] = below
    out[1::2] = above
    elev = np.arctan(tan_e)
    return np.repeat(np.tan(0.5 * (elev[:-1] + elev[1:])), 2), out


def reliable(rings: Rings) -> bool:
    """The rings are fit for visibility tests: not a grid already, and at least :data:`MIN_ASSIGNED` of the
    points have a ring (recoveries without a confidence, from stores made before it was kept, are trusted)."""
    if rings.beams.source == GRID_SOURCE:
        return False
    return rings.confidence.get("assigned", 1.0) >= MIN_ASSIGNED
