"""Which laser (ring) recorded each point of a spinning-lidar scan, and where each ring's rays go.

A spinning lidar fires a fixed fan of lasers while it turns; every return lies on the cone of its laser. With
the laser's source a little above or below the sensor origin (HDL-64E: 0.12-0.21 m, KITTI), the points of
ring ``k`` satisfy ``z = rho * tan_e[k] + height[k]`` (``rho`` = horizontal distance from the sensor's
vertical axis), so their elevation seen from the origin changes with range. :class:`Beams` holds that model
for every ring, rows sorted from the top ring down.

Ring ids come, in this order, from (:func:`recover_rings`):

1. the file's ring column (nuScenes ``.pcd.bin``, a ``.npy`` with a ring column);
2. the **point order**, when the file lists the scan ring by ring, each ring one turn of the sensor (KITTI
   ``.bin`` / ``.pcd``, the synthetic scanner): the azimuth, unwrapped along the file order, turns once per
   ring (:func:`ring_ids_from_order`); accepted when every ring fits its cone (median residual below
   :data:`CONE_FIT_DEG`);
3. the **firing order**, when the file lists the scan column by column, each column one firing of all lasers
   (most drivers; :mod:`lidpm_data.drive.firing`), from the rings of 4. and the order of the points in each
   column;
4. the **geometry** alone (:func:`lidpm_data.drive.cone_clusters.cluster_rings`, source "elevation peaks"):
   peaks of the histogram of the points' elevations seen from the lasers' common height, joined where two
   never share an azimuth column, each fitted as its cone.

Every recovery comes with its confidence (:attr:`Rings.confidence`): the share of points given a ring, the
median angular miss of the points from their rings' cones, and for the firing order the share of points whose
ring the order and the geometry agree on. Two lidars in one file are recovered one at a time when the file
says which lidar measured each point (``lidar``).

Everything here is a pure function of numpy arrays.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from ..errors import DataError
from .cones import (  # noqa: F401  (re-exported: the cone model is part of rings' API)
    CONE_FIT_DEG,
    FIT_MIN_RHO,
    MAX_LASER_HEIGHT,
    ORDER_REJECT_DEG,
    ConeFit,
    azimuth_columns,
    azimuths,
    fit_cones,
    horizontal_distance,
)

#: A file in ring order holds at least this many points per turn on average.
MIN_RING_POINTS = 32


@dataclass(frozen=True)
class Beams:
    """The rings of one scan, top to bottom: ring row ``k``'s ray at horizontal distance ``rho`` is at height
    ``rho * tan_e[k] + height[k]``; ``n_azimuth`` columns per turn."""

    tan_e: np.ndarray  # (K,) float64
    height: np.ndarray  # (K,) float64
    n_azimuth: int
    source: str  # "ring ids", "point order", "elevation peaks", "sensor", "firing order" or "angular grid"

    @property
    def n_beams(self) -> int:
        return len(self.tan_e)

    def elevation_deg(self, rho: float = 20.0) -> np.ndarray:
        """Each row's elevation seen from the origin at horizontal distance ``rho`` (degrees)."""
        return np.degrees(np.arctan(self.tan_e + self.height / float(rho)))

    def row_heights(self, rho: np.ndarray) -> np.ndarray:
        """(N, K) height of every row's ray at each horizontal distance (for tests and small inputs)."""
        return np.asarray(rho, np.float64)[:, None] * self.tan_e[None] + self.height[None]

    def rows_above(self, rho: np.ndarray, z: np.ndarray) -> np.ndarray:
        """For each point, the number of rows whose ray passes at or above it (so the row just above the point
        is that number minus one, the row just below it that number). The rows' heights at the point's distance
        are sorted top to bottom wherever the model is used (beyond a couple of metres); the count is found
        among the rays' slopes with the mean laser height, then corrected by the exact heights of the rows next
        to it."""
        from ..kernels import rows_above

        rho = np.ascontiguousarray(rho, np.float64).reshape(-1)
        z = np.ascontiguousarray(z, np.float64).reshape(-1)
        return rows_above(rho, z, *self.kernel_tables(), 3, *self.slope_table)

    def kernel_tables(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The rows' slopes and heights (float64, contiguous) and the mean laser height, as the kernels take
        them."""
        return (np.ascontiguousarray(self.tan_e, np.float64), np.ascontiguousarray(self.height, np.float64),
                float(self.height.mean()))

    @functools.cached_property
    def slope_table(self) -> tuple[np.ndarray, float, float]:
        """:func:`lidpm_data.kernels.slope_table` of the rows' slopes (computed once)."""
        from ..kernels import slope_table

        return slope_table(self.tan_e)

    def as_sensor(self, name: str = "scan", heights: bool = True, max_range: float = 120.0):
        """The :class:`~lidpm_data.sensors.Sensor` of these rings: each ring's cone as a beam elevation and the
        height of its laser's source (``heights=False``: lasers on the origin, elevations as seen at 20 m)."""
        from ..sensors import Sensor

        if heights:
            el, hh = np.degrees(np.arctan(self.tan_e)), self.height
        else:
            el, hh = self.elevation_deg(20.0), np.zeros(self.n_beams)
        order = np.argsort(-el, kind="stable")
        el, hh = el[order], hh[order]
        keep = np.concatenate([[True], -np.diff(el) > 1e-4])
        return Sensor(name=name, elevation_deg=tuple(float(v) for v in el[keep]), n_azimuth=self.n_azimuth,
                      beam_height_m=tuple(float(v) for v in hh[keep]) if heights else None,
                      min_range=0.0, max_range=max_range, description=f"beam pattern of a scan ({self.source})")

    @staticmethod
    def of_sensor(sensor) -> Beams:
        """The exact model of a :class:`~lidpm_data.sensors.Sensor` (lasers on the origin)."""
        el = sensor.elevations_rad()
        return Beams(np.tan(el), sensor.beam_heights(), int(sensor.n_azimuth), "sensor")


@dataclass(frozen=True)
class Rings:
    """Ring row of every point (0 = the top ring, -1 = none) and the scan's :class:`Beams`. ``as_recorded``:
    the rings fit their lasers' cones (the points are where the sensor measured them, not motion-compensated);
    always False for rings from elevation peaks, which cannot tell. ``confidence``: ``assigned`` (share of
    points with a row), ``residual_deg`` (median angular miss of the points beyond ``FIT_MIN_RHO`` from their
    row's cone, degrees) and, for the firing order, ``order_agreement`` (share of the points with a geometric
    ring whose ring the order kept). Rings of two lidars (``recover_rings(..., lidar=...)``): the rows of each
    lidar follow those of the one before, ``beams`` holds both lidars' cones in that order (not one sensor's
    model: build range images one lidar at a time)."""

    row: np.ndarray  # (N,) int32
    beams: Beams
    as_recorded: bool = False
    confidence: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- ring ids
def turns_from_order(xyz: np.ndarray, jitter_deg: float = 10.0) -> tuple[np.ndarray, float] | None:
    """How far the sensor had turned at each point since the first one (in turns), for a scan listed in the
    order it was measured, and the turning direction (+1 counter-clockwise, -1 clockwise seen from above);
    None for fewer than 100 points.

    The direction is the sign of the median azimuth step; every step is taken forward in that direction (a
    backward step larger than ``jitter_deg`` is a forward step past the end of a ring, a smaller one jitter)."""
    az = azimuths(xyz)
    if len(az) < 100:
        return None
    step = np.diff(az)
    direction = 1.0 if np.median(step) >= 0 else -1.0
    fwd = np.mod(direction * step, 2 * np.pi)
    fwd[fwd > 2 * np.pi - np.deg2rad(jitter_deg)] -= 2 * np.pi
    return np.concatenate([[0.0], np.cumsum(fwd)]) / (2 * np.pi), direction


def ring_ids_from_order(xyz: np.ndarray, min_rings: int = 8, jitter_deg: float = 10.0,
                        start_slack_deg: float = 2.0) -> np.ndarray | None:
    """Ring ids from the point order of a scan listed ring by ring, one turn per ring (:func:`turns_from_order`),
    or None when the points do not turn at least ``min_rings - 1`` times. Ring ``k`` holds the points ``k`` to
    ``k + 1`` turns after the first point (a ring may start up to ``start_slack_deg`` before the first point's
    azimuth). A ring without any return leaves no id (the ids are ring indices of the file, in its order)."""
    turned = turns_from_order(xyz, jitter_deg)
    if turned is None:
        return None
    ring = np.floor(turned[0] + start_slack_deg / 360.0).astype(np.int64)
    tail = ring == ring[-1]  # the last ring's end within the start slack is no ring of its own
    if ring[-1] > 0 and tail.sum() < 0.02 * len(ring) / (ring[-1] + 1):
        ring[tail] = ring[-1] - 1
    if ring[-1] + 1 < min_rings:
        return None
    return ring


# ----------------------------------------------------------------------------- cone fits
# ----------------------------------------------------------------------------- the whole recovery
def _rows(xyz: np.ndarray, ring: np.ndarray, source: str, fit: ConeFit | None = None,
          extra: dict | None = None) -> Rings:
    fit = fit if fit is not None else fit_cones(xyz, ring)
    ids, tan_e, height = fit.ids, fit.tan_e, fit.height
    if len(ids) < 2:
        raise DataError(None, "the scan shows fewer than two rings: cannot build its range image")
    order = np.argsort(-(tan_e + height / 20.0), kind="stable")  # top ring first (at 20 m)
    rank = np.empty(len(ids), np.int64)
    rank[order] = np.arange(len(ids))
    lut = np.full(int(ids.max()) + 2, -1, np.int64)
    lut[ids] = rank
    row = np.where(ring >= 0, lut[np.clip(ring, 0, None)], -1).astype(np.int32)
    n_az = azimuth_columns(xyz, row, in_order=source == "point order")
    recorded = source != "elevation peaks" and fit.recorded()
    beams = Beams(tan_e[order], height[order], n_az, source)
    return Rings(row, beams, recorded, {**confidence(xyz, row, beams), **(extra or {})})


def confidence(xyz: np.ndarray, row: np.ndarray, beams: Beams) -> dict:
    """``assigned``: share of points with a row; ``residual_deg``: median angular miss (degrees) of the points
    beyond ``FIT_MIN_RHO`` from their row's cone (nan when there are none)."""
    p = np.asarray(xyz)
    rho = horizontal_distance(p)
    ok = (row >= 0) & (rho > FIT_MIN_RHO)
    r = row[ok]
    miss = np.abs(p[ok, 2] - (rho[ok] * beams.tan_e[r] + beams.height[r])) / rho[ok]
    return {"assigned": float(np.mean(row >= 0)) if len(row) else 0.0,
            "residual_deg": float(np.degrees(np.median(miss))) if len(miss) else float("nan")}


def recover_rings(xyz: np.ndarray, ring: np.ndarray | None = None, lidar: np.ndarray | None = None) -> Rings:
    """Ring rows and beam model of a scan (see the module docstring for the order of the methods). ``xyz``:
    (N, >=3) in the sensor's frame (metres); ``ring``: the file's ring ids; ``lidar``: which lidar measured each
    point (small non-negative integers; each lidar's points in its own sensor frame), recovered one lidar at a
    time."""
    p = np.asarray(xyz)[:, :3]
    if ring is not None:
        ring = np.asarray(ring).astype(np.int64)
        if len(ring) != len(p):
            raise DataError(None, f"{len(ring)} ring ids for {len(p)} points")
    if lidar is not None:
        return _per_lidar(p, ring, np.asarray(lidar))
    if ring is not None:
        return _rows(p, ring, "ring ids")
    ordered = ordered_ring_ids(p)
    if ordered is not None:
        return _rows(p, ordered[0], "point order", ordered[1])
    from .cone_clusters import cluster_rings
    from .firing import firing_ring_ids

    geo, fit = cluster_rings(p)
    lut = np.full(int(fit.ids.max()) + 2, -1, np.int64)
    lut[fit.ids] = np.arange(len(fit.ids))
    geo = np.where(geo >= 0, lut[np.maximum(geo, 0)], -1)  # indices into the fit, ascending in elevation
    fired = firing_ring_ids(p, geo, fit.tan_e, fit.height)
    if fired is not None:
        return _rows(p, fired[0], "firing order", extra={"order_agreement": fired[1]})
    return _rows(p, geo, "elevation peaks", fit)


def _per_lidar(p: np.ndarray, ring: np.ndarray | None, lidar: np.ndarray) -> Rings:
    """:func:`recover_rings` of each lidar's points, rows numbered lidar after lidar (:class:`Rings`)."""
    if len(lidar) != len(p):
        raise DataError(None, f"{len(lidar)} lidar ids for {len(p)} points")
    row = np.full(len(p), -1, np.int32)
    tan_e, height, parts, n_az, recorded, conf = [], [], [], 0, True, {}
    offset = 0
    for k in np.unique(lidar):
        m = lidar == k
        r = recover_rings(p[m], None if ring is None else ring[m])
        row[m] = np.where(r.row >= 0, r.row + offset, -1)
        offset += r.beams.n_beams
        tan_e.append(r.beams.tan_e)
        height.append(r.beams.height)
        parts.append(r.beams.source)
        n_az = max(n_az, r.beams.n_azimuth)
        recorded &= r.as_recorded
        w = float(m.mean())
        for key, v in r.confidence.items():
            conf[key] = conf.get(key, 0.0) + w * v
    conf["lidars"] = len(parts)
    source = parts[0] if len(set(parts)) == 1 else "elevation peaks" if "elevation peaks" in parts else parts[0]
    return Rings(row, Beams(np.concatenate(tan_e), np.concatenate(height), n_az, source), recorded, conf)


def ordered_ring_ids(xyz: np.ndarray) -> tuple[np.ndarray, ConeFit] | None:
    """Ring ids from the point order (:func:`ring_ids_from_order`) with the points at each seam that fit the
    neighbouring ring's cone better moved to it, and their cone fit; None when the file is not in ring order
    (too few turns, or rings that do not fit cones)."""
    p = np.asarray(xyz)[:, :3]
    ring = ring_ids_from_order(p)
    if ring is None or len(p) < MIN_RING_POINTS * (int(ring[-1]) + 1):
        return None  # too many turns for their points: not ring by ring (a firing-order file's stray azimuths)
    rho = horizontal_distance(p)
    ring = _repair_seams(p, ring, fit_cones(p, ring, rho), rho)
    fit = fit_cones(p, ring, rho)
    return (ring, fit) if fit.ordered() else None


def _repair_seams(xyz: np.ndarray, ring: np.ndarray, fit: ConeFit, rho: np.ndarray, window: int = 64) -> np.ndarray:
    """Ring ids counted by turns misplace the points near a seam: a ring whose first return comes before the
    file's first point (in sweep order: a top ring with no return where the sweep begins) lands in the ring
    before it, and the last points of a ring within the start slack land in the next one. Near each seam (the
    ``window`` points on either side of every change of id) points move to the neighbouring ring when its cone
    fits them much better; the file order keeps each ring contiguous, so only a run of points next to the seam
    moves."""
    p = np.asarray(xyz, np.float64)
    rho = np.maximum(rho, 1e-6)
    lut = {int(r): k for k, r in enumerate(fit.ids)}
    slope = np.array([fit.tan_e[lut[r]] if r in lut else np.nan for r in range(int(ring.max()) + 2)])
    height = np.array([fit.height[lut[r]] if r in lut else np.nan for r in range(int(ring.max()) + 2)])

    def miss(ids: np.ndarray, idx: np.ndarray) -> np.ndarray:
        ids = np.clip(ids, 0, len(slope) - 1)
        return np.abs(p[idx, 2] - (rho[idx] * slope[ids] + height[ids])) / rho[idx]

    out = ring.copy()
    seams = np.flatnonzero(np.diff(ring) != 0) + 1  # first index of each new id
    for s in seams:
        lo, hi = max(s - window, 0), min(s + window, len(ring))
        idx = np.arange(lo, hi)
        before, after = ring[s - 1], ring[s]
        own = miss(ring[idx], idx)
        other = miss(np.where(idx < s, after, before), idx)
        better = np.nan_to_num(other, nan=np.inf) < 0.5 * np.nan_to_num(own, nan=np.inf)
        b = better[: s - lo]  # just before the seam, fitting the next ring: it began before the first point
        if b.size and b[-1]:
            k = len(b) - np.argmin(b[::-1]) if not b.all() else 0
            out[lo + k:s] = after
        a = better[s - lo:]  # just after the seam, fitting the ring before: its end within the start slack
        if a.size and a[0]:
            k = np.argmin(a) if not a.all() else len(a)
            out[s:s + k] = before
    return out
