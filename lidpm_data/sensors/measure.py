"""A sensor's beam pattern, from its vendor tables or measured from its points (``lidpm-data sensors --from``).

Two sources, both giving a :class:`~lidpm_data.sensors.Sensor`:

- **vendor tables** (:func:`ouster_sensor`): an Ouster metadata json states each beam's altitude and azimuth
  angle and the beam origin's offset from the lidar axis; the sensor's rows are those beams, top first, with the
  height at which each beam's ray meets the sensor's vertical axis (:func:`lidpm_data.formats.ouster.beam_heights_m`).
- **the points** (:func:`measure_sensor`): every scan's rings and cones come from
  :func:`lidpm_data.drive.rings.recover_rings` (the file's ring ids where it has them, else the point order or the
  elevation histogram). The rings of all scans are pooled and each ring's cone ``z = rho * tan_e + height`` is fitted
  again through all its points (``rho``: horizontal distance from the sensor axis, metres). A ring that never sees
  a spread of distances (the ground all around, at one distance) cannot tell its slope from its laser's height:
  it takes the height the well-fitted rings next to it follow (a straight line in ``tan_e`` through the nearest
  ones) and the slope that leaves its points on the cone. The column count is the lasers' firings per turn (the
  median over the scans of :func:`~lidpm_data.drive.cones.firings_per_turn`: 360 degrees over the mean azimuth
  step that skips no firing; a KITTI HDL-64E fires ~2157 times per turn at uneven steps, while its median step
  gives 2005 columns); the range limits are the nearest and furthest return seen (metres).

Everything here is a pure function of arrays and small tables.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import DataError

#: a ring whose pooled points spread less than this in horizontal distance (standard deviation, metres), or that
#: has fewer than MIN_FIT_POINTS points beyond FIT_MIN_RHO, takes its height from its neighbours
MIN_RHO_SPREAD = 1.0
MIN_FIT_POINTS = 50
FIT_MIN_RHO = 2.0
#: well-fitted rings whose heights a badly conditioned ring follows (the nearest, by row)
HEIGHT_NEIGHBOURS = 8
#: heights under this (metres) are lasers on the origin: the sensor is written without beam heights
ON_ORIGIN_M = 0.005
#: a laser's source is within this of the sensor origin (metres)
MAX_LASER_HEIGHT = 0.5


def ouster_sensor(meta, name: str | None = None, min_range: float = 0.0, max_range: float = 120.0):
    """The :class:`~lidpm_data.sensors.Sensor` of an Ouster metadata (:class:`~lidpm_data.formats.ouster.OusterMeta`):
    elevations = beam altitude angles (degrees, top first), azimuth offsets = beam azimuth angles, columns =
    columns per frame, beam heights from the beam origin offset and the lidar -> sensor transform. A
    :class:`DataError` when the altitudes do not strictly decrease (the Sensor model needs rows = beams, top
    first)."""
    from ..formats.ouster import beam_heights_m
    from .spec import Sensor

    alt = np.asarray(meta.altitude_deg, np.float64)
    if np.any(np.diff(alt) >= 0):
        raise DataError(None, f"{meta.prod_line}: beam altitude angles do not strictly decrease")
    return Sensor(name=name or meta.prod_line, elevation_deg=tuple(float(v) for v in alt),
                  n_azimuth=int(meta.columns_per_frame), min_range=float(min_range), max_range=float(max_range),
                  azimuth_offset_deg=tuple(float(v) for v in meta.azimuth_deg),
                  beam_height_m=tuple(float(v) for v in beam_heights_m(meta)),
                  description=f"{meta.prod_line} {meta.lidar_mode}: vendor beam tables (metadata json, firmware "
                              f"{meta.firmware or 'unknown'})")


@dataclass(frozen=True)
class RingFit:
    """Per ring row (top first): the cone slope and laser height (metres), its points, and whether its own
    points fixed both (False: the height came from its neighbours)."""

    tan_e: np.ndarray
    height: np.ndarray
    counts: np.ndarray
    fitted: np.ndarray  # bool


def _line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares (slope, intercept) of y on x (intercept = mean where x does not spread)."""
    if len(x) < 2 or np.ptp(x) < 1e-12:
        return 0.0, float(np.mean(y)) if len(y) else 0.0
    a, b = np.polyfit(x, y, 1)
    return float(a), float(b)


def fit_rings(rho: np.ndarray, z: np.ndarray, row: np.ndarray, n_rows: int) -> RingFit:
    """Each row's cone through its pooled points (``rho``, ``z`` metres; ``row`` -1 = none), see the module
    docstring: least squares over the points beyond FIT_MIN_RHO, refitted without the points further than 4
    median residuals; rows that cannot fix their height take it from the nearest well-fitted rows."""
    rho, z, row = np.asarray(rho, np.float64), np.asarray(z, np.float64), np.asarray(row, np.int64)
    tan_e, height = np.zeros(n_rows), np.zeros(n_rows)
    counts = np.bincount(row[row >= 0], minlength=n_rows)[:n_rows]
    fitted = np.zeros(n_rows, bool)
    order = np.argsort(row, kind="stable")
    bounds = np.searchsorted(row[order], np.arange(n_rows + 1))
    members = [order[bounds[k]:bounds[k + 1]] for k in range(n_rows)]
    for k, idx in enumerate(members):
        far = idx[rho[idx] > FIT_MIN_RHO]
        if len(far) < MIN_FIT_POINTS or np.std(rho[far]) < MIN_RHO_SPREAD:
            continue
        a, b = _line(rho[far], z[far])
        res = np.abs(z[far] - (a * rho[far] + b))
        keep = far[res <= 4.0 * max(float(np.median(res)), 1e-6)]
        if len(keep) >= MIN_FIT_POINTS and np.std(rho[keep]) >= MIN_RHO_SPREAD:
            a, b = _line(rho[keep], z[keep])
        if abs(b) <= MAX_LASER_HEIGHT:
            tan_e[k], height[k], fitted[k] = a, b, True
    good = np.flatnonzero(fitted)
    for k in np.flatnonzero(~fitted):
        idx = members[k]
        if not len(idx):
            continue
        if len(good):
            near = good[np.argsort(np.abs(good - k), kind="stable")[:HEIGHT_NEIGHBOURS]]
            c1, c0 = _line(tan_e[near], height[near]) if len(near) >= 3 else (0.0, float(np.median(height[near])))
        else:
            c1, c0 = 0.0, 0.0
        use = idx[rho[idx] > 0.5] if np.any(rho[idx] > 0.5) else idx
        r, zz = np.maximum(rho[use], 1e-6), z[use]
        a = float(np.median(zz / r))
        for _ in range(5):  # the slope and the height it implies, to a fixed point
            h = c0 + c1 * a
            a = float(np.median((zz - h) / r))
        tan_e[k], height[k] = a, c0 + c1 * a
    return RingFit(tan_e, height, counts, fitted)


def _columns(per: list) -> int:
    """The sensor's columns: the median over the scans of the firings per turn of their lasers
    (:func:`~lidpm_data.drive.cones.firings_per_turn`; each scan's median azimuth step where that cannot be
    measured)."""
    from ..drive.cones import firings_per_turn

    n = [firings_per_turn(x, r.row) for x, r in per]
    n = [v if np.isfinite(v) else float(r.beams.n_azimuth) for v, (_, r) in zip(n, per, strict=True)]
    return int(np.clip(round(float(np.median(n))), 64, 8192))


@dataclass(frozen=True)
class Measured:
    """What :func:`measure_sensor` found: the sensor and how (per ring fit, scans used, ring sources)."""

    sensor: object
    rings: RingFit
    scans: int
    sources: tuple[str, ...]


def measure_sensor(scans, name: str = "measured") -> Measured:
    """The beam pattern of a sensor from its scans: ``scans`` an iterable of (xyz (N, 3) metres in the sensor
    frame, ring ids (N,) or None). Rings per scan from :func:`~lidpm_data.drive.rings.recover_rings`; scans whose
    ring count differs from the most common one are left out (a scan that saw no return on some laser). A
    :class:`DataError` when no scan shows two rings."""
    from ..drive.rings import Beams, recover_rings

    per = []
    for xyz, ring in scans:
        xyz = np.asarray(xyz, np.float64)[:, :3]
        ok = np.isfinite(xyz).all(axis=1) & (np.linalg.norm(xyz, axis=1) > 0)
        xyz = xyz[ok]
        ring = None if ring is None else np.asarray(ring)[ok]
        if len(xyz) < 100:
            continue
        rings = recover_rings(xyz, ring)
        per.append((xyz, rings))
    if not per:
        raise DataError(None, "no scan with 100 or more returns to measure")
    counts = np.array([r.beams.n_beams for _, r in per])
    k = int(np.bincount(counts).argmax())
    per = [(x, r) for x, r in per if r.beams.n_beams == k]
    xyz = np.concatenate([x for x, _ in per])
    row = np.concatenate([r.row for _, r in per]).astype(np.int64)
    rho = np.hypot(xyz[:, 0], xyz[:, 1])
    fit = fit_rings(rho, xyz[:, 2], row, k)
    n_az = _columns(per)
    dist = np.linalg.norm(xyz, axis=1)
    heights = bool(np.abs(fit.height).max() > ON_ORIGIN_M)
    sources = tuple(sorted({r.beams.source for _, r in per}))
    beams = Beams(fit.tan_e, fit.height, n_az, "measured")
    sensor = beams.as_sensor(name, heights=heights, max_range=float(np.ceil(dist.max() * 100) / 100))
    if sensor.n_beams != k:
        raise DataError(None, f"{k} rings measured but only {sensor.n_beams} distinct elevations")
    sensor = sensor.model_copy(update={
        "min_range": float(np.floor(dist.min() * 100) / 100),
        "description": f"measured from {len(per)} scans ({', '.join(sources)}; {int(fit.fitted.sum())} of {k} rings "
                       f"fitted on their own points, the rest follow their neighbours' laser heights)"})
    return Measured(sensor, fit, len(per), sources)


def sensor_yaml(sensor) -> str:
    """The YAML :func:`~lidpm_data.sensors.load_sensor_file` reads back (every :class:`Sensor` field)."""
    import yaml

    return yaml.safe_dump(sensor.model_dump(mode="json"), sort_keys=False, default_flow_style=None, width=120)
