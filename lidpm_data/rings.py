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
3. peaks of the histogram of the points' elevation angles (:func:`ring_ids_from_elevation`), which only holds
   for sensors whose lasers sit on the origin (their elevations do not vary with range).

Everything here is a pure function of numpy arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import DataError

#: A scan is "as recorded" when its rings fit their cones to this median angular residual (degrees): raw
#: KITTI HDL-64E rings fit to ~0.001 deg; motion-compensated files (KITTI odometry, SemanticKITTI) miss by
#: ~0.1 deg, because deskewing moved the points off their lasers' cones.
CONE_FIT_DEG = 0.08
#: Ring ids from the point order are rejected when the median ring misses its cone by more than this
#: (degrees): the file is not in ring order (rings are ~0.4 deg apart).
ORDER_REJECT_DEG = 0.3
#: Elevation histogram bin for the peak search (degrees) and the closest two rings may be (degrees).
RING_BIN_DEG = 0.01
RING_MIN_GAP_DEG = 0.15
#: Points closer than this (horizontal, metres) do not enter a ring's cone fit (the car's own body).
FIT_MIN_RHO = 2.0


@dataclass(frozen=True)
class Beams:
    """The rings of one scan, top to bottom: ring row ``k``'s ray at horizontal distance ``rho`` is at height
    ``rho * tan_e[k] + height[k]``; ``n_azimuth`` columns per turn."""

    tan_e: np.ndarray  # (K,) float64
    height: np.ndarray  # (K,) float64
    n_azimuth: int
    source: str  # "ring ids", "point order", "elevation peaks" or "sensor"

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
        is that number minus one, the row just below it that number). A binary search over the rows, which are
        sorted top to bottom at every distance the model is used at."""
        rho = np.asarray(rho, np.float64)
        z = np.asarray(z, np.float64)
        lo = np.zeros(len(z), np.int64)
        hi = np.full(len(z), self.n_beams, np.int64)
        while True:
            active = lo < hi
            if not active.any():
                return lo
            mid = (lo + hi) >> 1
            m = np.minimum(mid, self.n_beams - 1)
            above = rho * self.tan_e[m] + self.height[m] >= z
            lo = np.where(active & above, mid + 1, lo)
            hi = np.where(active & ~above, mid, hi)

    def as_sensor(self, name: str = "scan", heights: bool = True, max_range: float = 120.0):
        """The :class:`~lidpm_data.sensors.Sensor` of these rings: each ring's cone as a beam elevation and the
        height of its laser's source (``heights=False``: lasers on the origin, elevations as seen at 20 m)."""
        from .sensors import Sensor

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
    always False for rings from elevation peaks, which cannot tell."""

    row: np.ndarray  # (N,) int32
    beams: Beams
    as_recorded: bool = False


# ----------------------------------------------------------------------------- ring ids
def _azimuth(xyz: np.ndarray) -> np.ndarray:
    p = np.asarray(xyz)
    return np.arctan2(p[:, 1].astype(np.float64), p[:, 0].astype(np.float64))


def turns_from_order(xyz: np.ndarray, jitter_deg: float = 10.0) -> tuple[np.ndarray, float] | None:
    """How far the sensor had turned at each point since the first one (in turns), for a scan listed in the
    order it was measured, and the turning direction (+1 counter-clockwise, -1 clockwise seen from above);
    None for fewer than 100 points.

    The direction is the sign of the median azimuth step; every step is taken forward in that direction (a
    backward step larger than ``jitter_deg`` is a forward step past the end of a ring, a smaller one jitter)."""
    az = _azimuth(xyz)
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
    if ring[-1] + 1 < min_rings:
        return None
    return ring


def ring_ids_from_elevation(xyz: np.ndarray, min_range: float = 1.0) -> np.ndarray:
    """Ring ids as the nearest peak of the elevation histogram (0.01 deg bins, peaks at least 0.15 deg
    apart), -1 for points nearer than ``min_range`` or further than half a gap from any peak."""
    from scipy.signal import find_peaks

    p = np.asarray(xyz, np.float64)
    r = np.linalg.norm(p[:, :3], axis=1)
    e = np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
    use = r > min_range
    if use.sum() < 100:
        raise DataError(None, f"{int(use.sum())} points beyond {min_range} m: too few to find the scan's rings")
    eu = e[use]
    lo, hi = float(eu.min()) - 2 * RING_BIN_DEG, float(eu.max()) + 2 * RING_BIN_DEG
    counts, edges = np.histogram(eu, bins=max(int(np.ceil((hi - lo) / RING_BIN_DEG)), 3), range=(lo, hi))
    smooth = np.convolve(counts, np.ones(3) / 3.0, mode="same")
    peaks, props = find_peaks(smooth, distance=max(1, int(RING_MIN_GAP_DEG / RING_BIN_DEG)), height=0)
    heights = props["peak_heights"]
    if len(peaks):
        peaks = peaks[heights >= max(2.0, 0.05 * float(np.median(heights)))]
    elev = np.sort((edges[peaks] + edges[peaks + 1]) / 2.0)  # ascending
    if len(elev) < 2:
        raise DataError(None, "the scan shows fewer than two rings: cannot build its range image")
    mids = (elev[1:] + elev[:-1]) / 2.0
    ring = np.searchsorted(mids, e).astype(np.int64)
    gaps = np.diff(elev)
    half_lo = np.concatenate([gaps[:1], gaps]) / 2.0
    half_hi = np.concatenate([gaps, gaps[-1:]]) / 2.0
    far = (e < elev[ring] - half_lo[ring]) | (e > elev[ring] + half_hi[ring])
    ring[far | ~use] = -1
    return ring


# ----------------------------------------------------------------------------- cone fits
def fit_cones(xyz: np.ndarray, ring: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per ring id present (ascending): ``(ids, tan_e, height, median residual in degrees)`` of the line
    ``z = rho * tan_e + height`` through the ring's points with ``rho > FIT_MIN_RHO`` (least squares, then
    again without the points further than 4 median residuals). A ring with fewer than 20 such points, or
    all at one distance, gets a cone through the origin (height 0)."""
    p = np.asarray(xyz, np.float64)
    rho = np.hypot(p[:, 0], p[:, 1])
    z = p[:, 2]
    ok = (ring >= 0) & (rho > FIT_MIN_RHO)
    ids = np.unique(ring[ring >= 0])
    tan_e = np.zeros(len(ids))
    height = np.zeros(len(ids))
    resid = np.zeros(len(ids))
    order = np.argsort(ring, kind="stable")
    starts = np.searchsorted(ring[order], ids)
    ends = np.searchsorted(ring[order], ids, side="right")
    for k, (s, t) in enumerate(zip(starts, ends, strict=True)):
        sel = order[s:t]
        sel = sel[ok[sel]]
        if len(sel) == 0:
            all_k = order[s:t]
            tan_e[k] = float(np.median(z[all_k] / np.maximum(rho[all_k], 1e-6)))
            continue
        r, h = rho[sel], z[sel]
        if len(sel) < 20 or float(np.ptp(r)) < 1.0:
            tan_e[k] = float(np.median(h / r))
            resid[k] = float(np.degrees(np.median(np.abs(np.arctan2(h - tan_e[k] * r, r)))))
            continue
        a, b = _line_fit(r, h)
        res = np.abs(h - (a * r + b)) / r
        keep = res <= 4.0 * max(float(np.median(res)), 1e-6)
        if keep.sum() >= 10:
            a, b = _line_fit(r[keep], h[keep])
        tan_e[k], height[k] = a, b
        resid[k] = float(np.degrees(np.median(np.abs(np.arctan(h - (a * r + b)) / r))))
    return ids, tan_e, height, resid


def _line_fit(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    xm, ym = float(x.mean()), float(y.mean())
    dx = x - xm
    a = float(np.dot(dx, y - ym) / max(float(np.dot(dx, dx)), 1e-12))
    return a, ym - a * xm


def azimuth_columns(xyz: np.ndarray, row: np.ndarray) -> int:
    """Columns per turn: 360 degrees over the median azimuth step between neighbouring points of a ring
    (2048 when too few steps can be measured)."""
    az = _azimuth(xyz)
    ok = row >= 0
    order = np.lexsort((az[ok], row[ok]))
    r, a = row[ok][order], az[ok][order]
    same = r[1:] == r[:-1]
    step = np.diff(a)[same]
    step = step[(step > 1e-6) & (step < np.deg2rad(2.0))]
    if len(step) < 10:
        return 2048
    return int(np.clip(round(2 * np.pi / float(np.median(step))), 64, 8192))


# ----------------------------------------------------------------------------- the whole recovery
def _rows(xyz: np.ndarray, ring: np.ndarray, source: str, fit=None) -> Rings:
    ids, tan_e, height, resid = fit if fit is not None else fit_cones(xyz, ring)
    if len(ids) < 2:
        raise DataError(None, "the scan shows fewer than two rings: cannot build its range image")
    order = np.argsort(-(tan_e + height / 20.0), kind="stable")  # top ring first (at 20 m)
    rank = np.empty(len(ids), np.int64)
    rank[order] = np.arange(len(ids))
    lut = np.full(int(ids.max()) + 2, -1, np.int64)
    lut[ids] = rank
    row = np.where(ring >= 0, lut[np.clip(ring, 0, None)], -1).astype(np.int32)
    n_az = azimuth_columns(xyz, row)
    counts = np.bincount(ring[ring >= 0], minlength=int(ids.max()) + 1)[ids]
    recorded = source != "elevation peaks" and counts[resid <= CONE_FIT_DEG].sum() >= 0.95 * counts.sum()
    return Rings(row, Beams(tan_e[order], height[order], n_az, source), bool(recorded))


def recover_rings(xyz: np.ndarray, ring: np.ndarray | None = None) -> Rings:
    """Ring rows and beam model of a scan (see the module docstring for the order of the methods)."""
    p = np.asarray(xyz)[:, :3]
    if ring is not None:
        ring = np.asarray(ring).astype(np.int64)
        if len(ring) != len(p):
            raise DataError(None, f"{len(ring)} ring ids for {len(p)} points")
        return _rows(p, ring, "ring ids")
    ordered = ring_ids_from_order(p)
    if ordered is not None:
        fit = fit_cones(p, ordered)
        if len(fit[0]) >= 2 and float(np.median(fit[3])) <= ORDER_REJECT_DEG:
            return _rows(p, ordered, "point order", fit)
    return _rows(p, ring_ids_from_elevation(p), "elevation peaks")
