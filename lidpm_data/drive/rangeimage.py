"""A scan's range image and the space it observed as empty.

:class:`RangeImage` holds, per ring row and azimuth column of the sensor that took a scan, the horizontal
distance ``rho`` of the nearest return (``inf`` where no point landed). Rows and their rays come from
:mod:`lidpm_data.drive.rings` (the lasers' cones, so parallax of lasers mounted off the origin is modelled).

:meth:`RangeImage.free` tells which query points lie in **observed free space**: the rays of the ring just
above and the ring just below the point both returned farther away than the point (by more than
``margin + margin_per_m * rho``) in the point's column and its two neighbours. Requiring both bracketing rays
keeps ground and walls that lie between two rings (the ray below a ground point hits the ground before it);
taking the nearest return of three columns keeps thin objects and edges; a ray without a return says nothing
(sky and absorbing surfaces alike); points above the top ring or below the bottom one are never free. On the
sensor-agnostic angular grid (:mod:`lidpm_data.drive.angular_grid`), whose cells are not rays, the bracketing
rays are those of the returns themselves: the nearest returns of the point's cell and the cells around it, each
on the ray its own slope gives, the nearest above the point and the nearest below.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .angular_grid import GRID_SOURCE
from .rings import Beams, Rings, recover_rings

#: Points this fraction of their distance (plus a margin) behind both bracketing returns are hidden.
HIDDEN_MARGIN_PER_M = 0.02


def columns(xyz: np.ndarray, n_azimuth: int) -> np.ndarray:
    """Column of each point, as :meth:`~lidpm_data.sensors.Sensor.azimuths_rad` numbers them (from +pi,
    clockwise seen from above)."""
    p = np.asarray(xyz)
    az = np.arctan2(p[:, 1].astype(np.float64), p[:, 0].astype(np.float64))
    col = np.floor((np.pi - az) * (n_azimuth / (2 * np.pi))).astype(np.int64)
    return np.clip(col, 0, n_azimuth - 1)


@dataclass
class RangeImage:
    """Nearest return per (ring row, column): horizontal distance ``rho`` (float32, ``inf`` = no return); on an
    angular grid also its ``slope`` z / rho (float32, NaN = no return; None: at its cell's centre)."""

    beams: Beams
    rho: np.ndarray  # (K, W) float32
    slope: np.ndarray | None = None  # (K, W) float32, angular grids only

    @classmethod
    def from_points(cls, xyz: np.ndarray, rings: Rings | None = None, ring: np.ndarray | None = None,
                    min_range: float = 1.0) -> RangeImage:
        """The range image of a scan in its own sensor frame (``rings``: already recovered; ``ring``: the
        file's ring ids). Points nearer than ``min_range`` (the car itself) are left out. Rings recovered here
        that are not :func:`~lidpm_data.drive.angular_grid.reliable` give way to a fixed angular grid of the
        data's own resolution (:func:`~lidpm_data.drive.angular_grid.grid_rings`)."""
        from ..kernels import nearest_returns, nearest_returns_slopes
        from .angular_grid import grid_rings, reliable

        p = np.asarray(xyz)[:, :3]
        if rings is None:
            rings = recover_rings(p, ring)
            if not reliable(rings):
                rings = grid_rings(p, min_range)
        beams = rings.beams
        az = np.arctan2(p[:, 1], p[:, 0], dtype=np.float64)
        args = (p, az, np.ascontiguousarray(rings.row), beams.n_beams, beams.n_azimuth, float(min_range))
        if beams.source == GRID_SOURCE:
            return cls(beams, *nearest_returns_slopes(*args))
        return cls(beams, nearest_returns(*args))

    @property
    def shape(self) -> tuple[int, int]:
        return self.rho.shape

    def _bracket(self, points: np.ndarray):
        """(horizontal distance, inside the field of view, nearest return of the ray above and of the ray below
        over the point's column and its two neighbours) per point (:func:`lidpm_data.kernels.bracket`)."""
        from ..kernels import bracket, grid_bracket

        p = np.asarray(points)[:, :3]
        az = np.arctan2(p[:, 1], p[:, 0], dtype=np.float64)
        if self.beams.source == GRID_SOURCE:
            return grid_bracket(p, az, *self.kernel_args())
        return bracket(p, az, *self.kernel_args())

    def kernel_args(self) -> tuple:
        """What the kernels' lookups in this image take after the points: for rings
        (:func:`lidpm_data.kernels.bracket`) the rows' slopes, heights and mean height, :meth:`nearest3`, the
        height steps allowed and the rows' slope table; on the angular grid (:func:`lidpm_data.kernels.grid_bracket`)
        its top row's elevation and cell size (degrees), :meth:`nearest3`, those returns' slopes and the cells
        searched on either side of a point's own (:data:`~lidpm_data.drive.angular_grid.REACH_STEPS`)."""
        b = self.beams
        if b.source != GRID_SOURCE:
            return (*b.kernel_tables(), self.nearest3(), 3, *b.slope_table)
        from . import angular_grid as g

        elev = np.degrees(np.arctan(np.asarray(b.tan_e[:2], np.float64)))
        cell = float(elev[0] - elev[1]) if len(elev) > 1 else 1.0
        near3 = self.nearest3()
        return float(elev[0]), cell, near3, self._slope3, max(1, round(g.SUBCELLS * g.REACH_STEPS))

    def nearest3(self) -> np.ndarray:
        """Per cell, the nearest return of the cell and its two neighbouring columns (computed once; on a grid,
        with that return's slope)."""
        if getattr(self, "_near3", None) is None:
            if self.beams.source != GRID_SOURCE:
                self._near3 = np.minimum(np.minimum(self.rho, np.roll(self.rho, 1, axis=1)),
                                         np.roll(self.rho, -1, axis=1))
            else:
                from ..kernels import nearest3_slopes

                slope = self.slope if self.slope is not None else np.repeat(
                    np.asarray(self.beams.tan_e, np.float32)[:, None], self.rho.shape[1], axis=1)
                self._near3, self._slope3 = nearest3_slopes(np.ascontiguousarray(self.rho, np.float32),
                                                            np.ascontiguousarray(slope, np.float32))
        return self._near3

    def free(self, points: np.ndarray, margin: float = 0.3, margin_per_m: float = 0.01) -> np.ndarray:
        """True for the points (this sensor's frame) in the space the scan observed as empty (module
        docstring)."""
        if len(points) == 0:
            return np.zeros(0, bool)
        rho, inside, ra, rb = self._bracket(points)
        reach = rho + margin + margin_per_m * rho
        return inside & (ra > reach) & (rb > reach) & np.isfinite(ra) & np.isfinite(rb)

    def visible(self, points: np.ndarray, margin: float = 0.5, margin_per_m: float = HIDDEN_MARGIN_PER_M,
                drop_unanswered: bool = True, drop_hidden: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(rows kept, those points as float32) of ``points`` (this sensor's frame), decided on the points rounded
        to float32 and bracketed once (:func:`lidpm_data.kernels.keep_visible`: no masks, one copy). Left out:

        * ``drop_unanswered``: the unanswered points, inside the field of view where neither bracketing ray
          returned anything in the point's column or its neighbours: the scan looked that way and got no return
          (sky, the car's own body blocking the lowest lasers, a surface that absorbs the laser);
        * ``drop_hidden``: the hidden points, behind what the scan saw: both bracketing rays (over the point's
          column and its neighbours) returned nearer than the point by more than ``margin + margin_per_m * rho``;
          from this sensor's origin nothing reaches them.

        The same rule as numpy masks: ``tests/_rangeimage_numpy.py``."""
        from ..kernels import keep_visible

        p = np.ascontiguousarray(points, np.float32).reshape(-1, 3)
        return keep_visible(p, *self._bracket(p), float(margin), float(margin_per_m), bool(drop_unanswered),
                            bool(drop_hidden))
