"""Measured ray drop: which share of a lidar's rays return nothing although a surface was there (pure numpy).

A real spinning lidar misses some rays that hit a surface (dark, wet or glancing surfaces, far targets), and the
share depends on the ring, the range and the angle of incidence. A resimulated scan returns on every ray that
meets the scene; :class:`RayDropModel` holds the measured drop share so that
:func:`lidpm_data.sensors.resample.resample` can drop returns as the real sensor would.

**Measuring** (:func:`measure_ray_drop`), per scan, on its range image (rows = rings top to bottom, columns =
azimuth, each cell the nearest return, ``NaN`` = none), as an image of points ``P (H, W, 3)`` in the sensor frame:

* A missing cell is a **drop** when the surface visibly continues through it: the nearest returns to its left and
  right (within :data:`REACH` cells, the azimuth wraps around) or above and below it (within :data:`REACH` rows)
  returned at consistent ranges, ``|r_a - r_b| <= tol_m + tol_per_step * span * mean(r_a, r_b)`` with ``span``
  the cells between them. Otherwise (sky, beyond range, the edge of an object, the car's own body) the cell saw
  **no surface** and does not count. The dropped ray's point is interpolated linearly between that pair (the
  pair with the smaller relative range difference when both qualify).
* The **incidence angle** of a cell (returned or dropped) is the angle between its ray and the local surface
  normal, ``n = (P[r, c+1] - P[r, c-1]) x (P[r+1, c] - P[r-1, c])`` over the image with the drops filled in
  (one-sided differences at a missing or inconsistent neighbour; unknown, ``NaN``, where a direction has no
  consistent neighbour at all): :func:`incidence_deg`.
* Cells that returned nothing in at least :data:`BLOCKED_SHARE` of the measured scans, in runs of
  :data:`BLOCKED_MIN_RUN` columns or more, are **blocked** (the car's own body hides them from the lowest rings,
  whatever the scene): resimulation never returns there. (Measured from :data:`BLOCKED_MIN_SCANS` scans of one
  width on; on a straight drive this also marks sky straight ahead, where a scene has nothing to return anyway.)
* The drop share is tabulated per ring row x range bin, times a factor per incidence bin, fitted by alternating
  (iterative proportional) updates so that ``P(drop | row, range, incidence) = table[row, range bin] *
  factor[incidence bin]`` reproduces the drops counted in every row x range cell and in every incidence bin. Cells
  of unknown incidence take the factor 1. Sparse table cells shrink toward their row's rate (a prior of
  :data:`PRIOR_RAYS` rays).

**Applying** (:meth:`RayDropModel.probability`): resimulation computes the incidence of each resimulated return the
same way, on the resimulated range image before the drop (:func:`incidence_deg` of the z-buffer's / ray caster's
surface), so measuring and applying share one definition of incidence.

Attaching a measured model to a sensor file::

    model = measure_ray_drop(clouds, n_rows=sensor.n_beams, n_azimuth=sensor.n_azimuth, source="my drive")
    Path("my.yaml").write_text(yaml.safe_dump(with_ray_drop(sensor, model).model_dump(mode="json")))
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from ..errors import DataError
from .dropmodel import (  # noqa: F401  (RayDropModel and its tables re-exported)
    INCIDENCE_EDGES_DEG,
    MAX_DROP,
    RANGE_EDGES_M,
    RayDropModel,
    bin_index,
)

#: How far (cells) a missing cell looks left/right and up/down for the returns that bracket it.
REACH = 3
#: A table cell with few rays shrinks toward its row's rate with this many pseudo-rays.
PRIOR_RAYS = 20.0
#: A cell is blocked (the car's own body, a fixed obstruction) when it returned nothing in at least this share of
#: the measured scans, in runs of at least BLOCKED_MIN_RUN columns; measured from BLOCKED_MIN_SCANS scans on.
BLOCKED_SHARE = 0.9
BLOCKED_MIN_RUN = 3
BLOCKED_MIN_SCANS = 3


# ----------------------------------------------------------------------------- range images
def image_from_points(xyz: np.ndarray, row: np.ndarray, n_rows: int, n_azimuth: int,
                      spread: bool = True) -> np.ndarray:
    """(H, W, 3) float64 image of points (sensor frame, m): per (row, azimuth column) cell its nearest point,
    ``NaN`` where none. Columns as :meth:`~lidpm_data.sensors.Sensor.azimuths_rad` numbers them (from +pi,
    clockwise); rows < 0 are left out.

    ``spread``: one cell per firing, for a laser that fires about once per column but at uneven azimuth steps
    (:func:`~lidpm_data.drive.cones.firings_per_turn`: a KITTI HDL-64E fires 7 times per 7 columns, six steps of
    1.08 columns and one of 0.54, so the floor of the azimuth puts two firings in one cell and leaves another
    empty): along each row, in azimuth order, a point takes its own column or, where the point before took that,
    the next one (``c_i = max(floor(u_i), c_(i-1) + 1)``), moving at most :data:`MAX_SPREAD` columns; a point that
    would move further (more points than columns there: a denser stretch, doubled returns) shares its cell as
    without ``spread``."""
    p = np.asarray(xyz, np.float64)[:, :3]
    cell, idx = image_cells(p, row, n_rows, n_azimuth, spread)
    img = np.full((n_rows * n_azimuth, 3), np.nan)
    img[cell] = p[idx]
    return img.reshape(n_rows, n_azimuth, 3)


def image_cells(xyz: np.ndarray, row: np.ndarray, n_rows: int, n_azimuth: int,
                spread: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(cells, indices) of :func:`image_from_points`: the flat cell (``row * n_azimuth + column``) of every
    filled cell and the index into ``xyz`` of the point it keeps (its nearest)."""
    from ..drive.rangeimage import columns

    p = np.asarray(xyz, np.float64)[:, :3]
    row = np.asarray(row, np.int64)
    ok = np.flatnonzero((row >= 0) & (row < n_rows) & np.isfinite(p).all(axis=1))
    p, row = p[ok], row[ok]
    col = columns(p, n_azimuth)
    if spread and len(p):
        col = _spread_columns(p, row, col, n_azimuth)
    cell = row * n_azimuth + col
    r = np.linalg.norm(p, axis=1)
    order = np.lexsort((r, cell))  # nearest first within each cell
    cell, ok = cell[order], ok[order]
    first = np.ones(len(cell), bool)
    first[1:] = cell[1:] != cell[:-1]
    return cell[first], ok[first]


#: how many columns :func:`image_from_points` moves a point at most to give each firing its own cell
MAX_SPREAD = 2


def _spread_columns(p: np.ndarray, row: np.ndarray, col: np.ndarray, n_azimuth: int) -> np.ndarray:
    """The columns of :func:`image_from_points`'s ``spread`` (the points' own where they would move further than
    :data:`MAX_SPREAD`): per row in azimuth order ``c_i = max(col_i, c_(i-1) + 1)``, as a running maximum of
    ``col_j - j`` (offset per row so that rows do not mix), recomputed without the points that move too far."""
    u = (np.pi - np.arctan2(p[:, 1], p[:, 0])) * (n_azimuth / (2 * np.pi))
    order = np.lexsort((u, row))
    out = col.copy()
    take = order
    big = 4 * (n_azimuth + len(p)) + 8
    for _ in range(4):
        r, c = row[take], col[take]
        start = np.searchsorted(r, r, side="left")  # first index of each point's row within take
        j = np.arange(len(take)) - start
        key = c - j + r * big
        new = np.maximum.accumulate(key) - r * big + j
        far = new - c > MAX_SPREAD
        out[take[~far]] = new[~far] % n_azimuth
        if not far.any():
            break
        out[take[far]] = col[take[far]]
        take = take[~far]
    return out


def _shift(a: np.ndarray, k: int, axis: int, wrap: bool) -> np.ndarray:
    """``out[i] = a[i + k]`` along ``axis`` (NaN beyond the edge unless ``wrap``)."""
    if wrap:
        return np.roll(a, -k, axis=axis)
    out = np.full_like(a, np.nan)
    n = a.shape[axis]
    src = [slice(None)] * a.ndim
    dst = [slice(None)] * a.ndim
    if k >= 0:
        src[axis], dst[axis] = slice(k, n), slice(0, n - k)
    else:
        src[axis], dst[axis] = slice(0, n + k), slice(-k, n)
    out[tuple(dst)] = a[tuple(src)]
    return out


def _nearest_valid(points: np.ndarray, axis: int, sign: int, reach: int) -> tuple[np.ndarray, np.ndarray]:
    """Per cell, the nearest returned point in direction ``sign`` along ``axis`` within ``reach`` cells
    (NaN: none) and its distance in cells (0: none)."""
    wrap = axis == 1
    best = np.full_like(points, np.nan)
    dist = np.zeros(points.shape[:2], np.int64)
    for k in range(1, reach + 1):
        cand = _shift(points, sign * k, axis, wrap)
        take = np.isnan(best[..., 0]) & ~np.isnan(cand[..., 0])
        best[take] = cand[take]
        dist[take] = k
    return best, dist


def classify(points: np.ndarray, reach: int = REACH, tol_m: float = 0.3,
             tol_per_step: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(returned, dropped, filled) for a range image of points ``(H, W, 3)`` (NaN = no return): the cells that
    returned, the missing cells the surface visibly continues through (module docstring) and the image with the
    drops' points interpolated in."""
    points = np.asarray(points, np.float64)
    returned = ~np.isnan(points[..., 0])
    best_err = np.full(returned.shape, np.inf)
    filled = points.copy()
    for axis in (1, 0):
        a, da = _nearest_valid(points, axis, -1, reach)
        b, db = _nearest_valid(points, axis, +1, reach)
        ra, rb = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1)
        span = (da + db).astype(np.float64)
        mean = (ra + rb) / 2.0
        with np.errstate(invalid="ignore"):
            err = np.abs(ra - rb) / np.maximum(mean, 1e-9)
            ok = ~returned & (da > 0) & (db > 0) & (np.abs(ra - rb) <= tol_m + tol_per_step * span * mean)
        better = ok & (err < best_err)
        t = np.where(span > 0, da / np.maximum(span, 1), 0.5)[..., None]
        interp = a + (b - a) * t
        filled[better] = interp[better]
        best_err[better] = err[better]
    dropped = np.isfinite(best_err)
    return returned, dropped, filled


def incidence_deg(points: np.ndarray, tol_per_step: tuple[float, float] = (0.1, 0.35),
                  tol_m: float = 0.3) -> np.ndarray:
    """(H, W) incidence angle (degrees, 0 = the surface faces the ray) of each cell of a range image of points
    ``(H, W, 3)`` (sensor frame; NaN = empty), from the normal of the neighbours' surface (module docstring):
    central differences, one-sided where one neighbour is missing or at an inconsistent range (more than
    ``tol_m + tol_per_step * range`` away in range; ``tol_per_step``: (along the ring, across rings): ground seen
    at a grazing angle changes range fast from ring to ring); NaN where a direction has no consistent
    neighbour."""
    p = np.asarray(points, np.float64)
    r = np.linalg.norm(p, axis=-1)

    def tangent(axis: int) -> np.ndarray:
        wrap = axis == 1
        nb = []
        for sign in (-1, 1):
            q = _shift(p, sign, axis, wrap)
            rq = np.linalg.norm(q, axis=-1)
            with np.errstate(invalid="ignore"):
                ok = np.abs(rq - r) <= tol_m + tol_per_step[1 - axis] * r
            nb.append(np.where(ok[..., None], q, np.nan))
        lo, hi = nb
        lo = np.where(np.isnan(lo), p, lo)
        hi = np.where(np.isnan(hi), p, hi)
        t = hi - lo
        bad = np.isnan(t).any(axis=-1) | (np.linalg.norm(t, axis=-1) == 0)
        t[bad] = np.nan
        return t

    n = np.cross(tangent(1), tangent(0))
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.abs(np.einsum("ijk,ijk->ij", n, p)) / (np.linalg.norm(n, axis=-1) * r)
    return np.degrees(np.arccos(np.clip(c, 0.0, 1.0)))


# ----------------------------------------------------------------------------- counting and fitting
class DropCounts:
    """Accumulated counts over scans: per row x range bin x incidence bin (+1: unknown) the rays and the drops."""

    def __init__(self, n_rows: int, range_edges=RANGE_EDGES_M, incidence_edges=INCIDENCE_EDGES_DEG):
        self.range_edges = tuple(float(v) for v in range_edges)
        self.incidence_edges = tuple(float(v) for v in incidence_edges)
        shape = (n_rows, len(self.range_edges) - 1, len(self.incidence_edges))  # last incidence slot: unknown
        self.rays = np.zeros(shape, np.int64)
        self.drops = np.zeros(shape, np.int64)
        self.scans = 0
        self.missing: np.ndarray | None = None  # (H, W) scans in which each cell returned nothing
        self.width_changed = False

    def add(self, points: np.ndarray, reach: int = REACH) -> None:
        """Count one scan's range image of points ``(H, W, 3)`` (NaN = no return)."""
        points = np.asarray(points, np.float64)
        if points.ndim != 3 or points.shape[2] != 3 or points.shape[0] != self.rays.shape[0]:
            raise DataError(None, f"range image must be ({self.rays.shape[0]}, W, 3), got {points.shape}")
        returned, dropped, filled = classify(points, reach)
        inc = incidence_deg(filled)
        rng = np.linalg.norm(filled, axis=-1)
        ni = len(self.incidence_edges) - 1
        ibin = np.where(np.isfinite(inc), bin_index(self.incidence_edges, np.nan_to_num(inc)), ni)
        rbin = bin_index(self.range_edges, np.nan_to_num(rng))
        row = np.broadcast_to(np.arange(points.shape[0])[:, None], returned.shape)
        ray = returned | dropped
        for mask, acc in ((ray, self.rays), (dropped, self.drops)):
            np.add.at(acc, (row[mask], rbin[mask], ibin[mask]), 1)
        if self.missing is None and not self.width_changed:
            self.missing = np.zeros(returned.shape, np.int64)
        if self.missing is not None and self.missing.shape != returned.shape:
            self.missing, self.width_changed = None, True  # scans of other widths: no blocked cells
        if self.missing is not None:
            self.missing += ~returned
        self.scans += 1

    def blocked(self, share: float = BLOCKED_SHARE, min_run: int = BLOCKED_MIN_RUN,
                min_scans: int = BLOCKED_MIN_SCANS) -> tuple[tuple[tuple[int, int], ...], ...] | None:
        """Per row, the column runs [start, stop) of at least ``min_run`` cells that returned nothing in at least
        ``share`` of the scans (None: fewer than ``min_scans`` scans, or scans of different widths)."""
        if self.missing is None or self.scans < min_scans:
            return None
        out = []
        for row in self.missing >= share * self.scans:
            d = np.diff(np.concatenate([[0], row.astype(np.int8), [0]]))
            starts, stops = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
            out.append(tuple((int(a), int(b)) for a, b in zip(starts, stops, strict=True) if b - a >= min_run))
        return tuple(out)

    def fit(self, source: str = "", iterations: int = 10, prior: float = PRIOR_RAYS) -> RayDropModel:
        """The :class:`RayDropModel` of the counts (module docstring)."""
        rays, drops = self.rays.astype(np.float64), self.drops.astype(np.float64)
        nrows, nr, ni1 = rays.shape
        ni = ni1 - 1
        total_rays, total_drops = rays.sum(), drops.sum()
        if total_rays == 0:
            raise DataError(None, "no rays to measure the ray drop on (every scan empty?)")
        row_rate = (drops.sum(axis=(1, 2)) + prior * total_drops / total_rays) / (rays.sum(axis=(1, 2)) + prior)
        factor = np.ones(ni1)
        d_rr = drops.sum(axis=2)
        table = np.zeros((nrows, nr))
        for _ in range(iterations):
            exposure = (rays * factor[None, None, :]).sum(axis=2)  # expected drops per unit table value
            table = (d_rr + prior * row_rate[:, None]) / (exposure + prior)
            expected = (rays * table[:, :, None]).sum(axis=(0, 1))
            d_i = drops.sum(axis=(0, 1))
            factor[:ni] = np.where(expected[:ni] > 0, (d_i[:ni] + 1.0) / (expected[:ni] + 1.0), 1.0)
            factor[ni] = 1.0
        table = np.clip(table, 0.0, MAX_DROP)
        blocked = self.blocked()
        return RayDropModel(
            n_azimuth=None if blocked is None else int(self.missing.shape[1]), blocked=blocked,
            range_edges_m=self.range_edges, incidence_edges_deg=self.incidence_edges,
            drop=tuple(tuple(round(float(v), 5) for v in row) for row in table),
            incidence_factor=tuple(round(float(v), 4) for v in factor[:ni]),
            rays=int(total_rays), drops=int(total_drops), scans=self.scans, source=source,
        )


def scan_image(scan, n_rows: int | None = None, n_azimuth: int | None = None) -> np.ndarray:
    """A scan as a range image of points ``(H, W, 3)``: an organized ``(H, W, 3)`` array (NaN or an all-zero point
    = no return; its rows kept, its points put into the columns :meth:`~lidpm_data.sensors.Sensor.azimuths_rad`
    numbers, as resimulation does), or a cloud ``(N, >=3)`` / ``(cloud, ring ids or None)`` through
    :func:`lidpm_data.drive.rings.recover_rings` (rows top to bottom; ``n_rows`` / ``n_azimuth``: the grid to
    use, default the recovered one)."""
    if isinstance(scan, tuple):
        xyz, ring = scan
    else:
        xyz, ring = scan, None
    xyz = np.asarray(xyz)
    if xyz.ndim == 3:  # organized: rows as they are, columns renumbered as Sensor.azimuths_rad numbers them
        p = np.asarray(xyz[..., :3], np.float64)
        ok = np.isfinite(p).all(axis=-1) & ~(p == 0).all(axis=-1)
        rows = np.broadcast_to(np.arange(p.shape[0])[:, None], ok.shape)
        return image_from_points(p[ok], rows[ok], p.shape[0] if n_rows is None else n_rows,
                                 p.shape[1] if n_azimuth is None else n_azimuth)
    if xyz.ndim != 2 or xyz.shape[1] < 3:
        raise DataError(None, f"a scan must be N x 3 points or an H x W x 3 image, got shape {xyz.shape}")
    row, h, w = recovered_grid(xyz[:, :3], ring, n_rows, n_azimuth)
    return image_from_points(xyz[:, :3], row, h, w)


def recovered_grid(xyz: np.ndarray, ring, n_rows: int | None = None, n_azimuth: int | None = None
                   ) -> tuple[np.ndarray, int, int]:
    """(row of each point, rows, columns) of a cloud's range image: the rows of
    :func:`lidpm_data.drive.rings.recover_rings` (the file's ring ids where given), and its grid unless ``n_rows``
    / ``n_azimuth`` force one."""
    from ..drive.rings import recover_rings

    rings = recover_rings(xyz, ring)
    return (rings.row, rings.beams.n_beams if n_rows is None else n_rows,
            rings.beams.n_azimuth if n_azimuth is None else n_azimuth)


def measure_ray_drop(scans: Iterable, *, n_rows: int | None = None, n_azimuth: int | None = None,
                     source: str = "", reach: int = REACH, range_edges=RANGE_EDGES_M,
                     incidence_edges=INCIDENCE_EDGES_DEG) -> RayDropModel:
    """Measure a sensor's ray drop from its scans (each as :func:`scan_image` takes it: an organized
    ``(H, W, 3)`` image, a cloud ``(N, >=3)`` in its sensor frame, or ``(cloud, ring ids)``). All scans must
    have the same number of rows (``n_rows``: force it, e.g. to the sensor's ``n_beams``); ``n_azimuth``:
    the columns of clouds' images (default: recovered per scan)."""
    counts: DropCounts | None = None
    for scan in scans:
        img = scan_image(scan, n_rows, n_azimuth)
        if counts is None:
            counts = DropCounts(img.shape[0], range_edges, incidence_edges)
        elif img.shape[0] != counts.rays.shape[0]:
            raise DataError(None, f"scans have {counts.rays.shape[0]} and {img.shape[0]} rings; pass n_rows")
        counts.add(img, reach)
    if counts is None:
        raise DataError(None, "no scans to measure the ray drop on")
    return counts.fit(source)


def drop_probability_image(model: RayDropModel, points: np.ndarray) -> np.ndarray:
    """(H, W) drop probability of each returned cell of a range image of points ``(H, W, 3)`` (sensor frame,
    NaN = no return; NaN out there): by row, range and the cell's incidence (:func:`incidence_deg`); 1 in the
    model's blocked cells."""
    p = np.asarray(points, np.float64)
    if p.shape[0] != model.n_rows:
        raise DataError(None, f"ray-drop model has {model.n_rows} rows, the range image {p.shape[0]}")
    rng = np.linalg.norm(p, axis=-1)
    inc = incidence_deg(p)
    row = np.broadcast_to(np.arange(p.shape[0])[:, None], rng.shape)
    ok = np.isfinite(rng)
    out = np.full(rng.shape, np.nan)
    out[ok] = model.probability(row[ok], rng[ok], inc[ok])
    blocked = model.blocked_mask()
    if blocked is not None:
        if blocked.shape != p.shape[:2]:
            raise DataError(None, f"ray-drop model's blocked cells are {blocked.shape}, the range image {p.shape[:2]}")
        out[blocked & ok] = 1.0
    return out


def with_ray_drop(sensor, model: RayDropModel | None):
    """``sensor`` (a :class:`~lidpm_data.sensors.Sensor`) with ``model`` as its measured ray drop (validated: one
    table row per beam); None removes it. Write it out with ``yaml.safe_dump(s.model_dump(mode="json"))``."""
    from .spec import Sensor

    try:
        return Sensor(**{**sensor.model_dump(), "ray_drop": model})
    except ValueError as exc:
        raise DataError(None, f"ray drop model does not fit sensor {sensor.name!r}: {exc.errors()[0]['msg']}") from None
