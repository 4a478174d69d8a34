"""A sensor-agnostic stand-in for a scan's rings: a spherical grid of fixed angular steps, measured from the
data's own resolution, for the range image's visibility tests when the rings cannot be trusted (issue 30).

The grid's rows are rays from the origin (lasers on the origin) at a fixed elevation step, from the highest
point's elevation down: :data:`SUBCELLS` cells per step of the scan's vertical resolution, the median elevation
step between points that are neighbours in elevation within one azimuth bin (steps under :data:`MIN_STEP_DEG`, two
returns of one ring, left out). The columns per turn are measured as for rings
(:func:`lidpm_data.drive.rings.azimuth_columns`). :func:`reliable` says when a recovery's rings are good enough
(:attr:`lidpm_data.drive.rings.Rings.confidence`).

A cell is not a ray: it holds the returns of whatever beams passed within half a cell of its centre, above a
point in it as well as below. The range image's tests therefore bracket a point on the grid by the returns
themselves (:func:`lidpm_data.kernels.grid_bracket`): each cell keeps its nearest return's slope, and among the
returns of the point's own cell and the cells around it (at most :data:`REACH_STEPS` steps away, empty cells
between beams skipped) the one whose ray passes nearest above the point and the one nearest below it are its two
rays, as the rings just above and below it would be. Bracketed by whole cells instead, a ground point whose cell
held only the beam just above it took that beam's farther return for the ray below and was "seen through"; and
bracketed by the cells next to its own (skipping its own cell's beam), a far point got the beams two apart, a
bracket wide enough that the rays under a far mover's trail hit the ground in front of it: on the synthetic
drives the trail left at 40-80 m was 0.5-0.6 points above the ring-based map's; with the returns' own rays it is
within 0.01 of it in every distance band (``benchmarks/bench_labelfree_map.py --grid``).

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
#: How far from a point's own cell (in measured steps, on either side) the returns that bracket it are looked for.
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


def reliable(rings: Rings) -> bool:
    """The rings are fit for visibility tests: not a grid already, and at least :data:`MIN_ASSIGNED` of the
    points have a ring (recoveries without a confidence, from stores made before it was kept, are trusted)."""
    if rings.beams.source == GRID_SOURCE:
        return False
    return rings.confidence.get("assigned", 1.0) >= MIN_ASSIGNED
