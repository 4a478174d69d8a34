"""The z-buffer as it was written in numpy before its loops were compiled (:mod:`lidpm_data.kernels`):
one array entry per (point, row, column), reduced with ``np.minimum.at``, the front surface by a sort of all
entries. An independent formulation of the same rule, kept for the tests that compare the two."""

from __future__ import annotations

import numpy as np

from lidpm_data.errors import DataError
from lidpm_data.sensors import Sensor
from lidpm_data.sensors.resample import ResampleResult, _check_inputs, _origin, _point_angles, _result

_NO_WINNER = np.iinfo(np.int64).max


class _SortedCounter:
    """Exact ``searchsorted`` of many queries into a few sorted values through a bin lookup: one gather and
    two compares per query (numpy's binary search is several times slower for 10^5 queries)."""

    def __init__(self, values: np.ndarray):
        v = np.asarray(values, dtype=np.float64)
        gap = float(np.diff(v).min()) if len(v) > 1 else 1.0
        self.width = min(1e-3, gap / 2.0)
        self.lo = float(v[0]) - 2.0 * self.width
        self.n = int(np.ceil((v[-1] - self.lo) / self.width)) + 3
        self.v = v
        if self.n > 4_000_000:  # pathological custom table: plain binary search
            self.lut_lt = self.lut_le = None
            return
        edges = self.lo + self.width * np.arange(self.n)
        self.lut_lt = np.searchsorted(v, edges, side="left").astype(np.int32)
        self.lut_le = np.searchsorted(v, edges, side="right").astype(np.int32)
        self.above = np.append(v, np.inf)  # above[c] = v[c]
        self.below = np.insert(v, 0, -np.inf)  # below[c] = v[c - 1]

    def _bin(self, x: np.ndarray) -> np.ndarray:
        return np.clip(((x - self.lo) * (1.0 / self.width)).astype(np.int32), 0, self.n - 1)

    def count_lt(self, x: np.ndarray) -> np.ndarray:
        """Number of values < x (``searchsorted(v, x, 'left')``)."""
        if self.lut_lt is None:
            return np.searchsorted(self.v, x, side="left")
        c = self.lut_lt[self._bin(x)]
        return c + (self.above[c] < x) - (self.below[c] >= x)

    def count_le(self, x: np.ndarray) -> np.ndarray:
        """Number of values <= x (``searchsorted(v, x, 'right')``)."""
        if self.lut_le is None:
            return np.searchsorted(self.v, x, side="right")
        c = self.lut_le[self._bin(x)]
        return c + (self.above[c] <= x) - (self.below[c] > x)


def _row_lookup(sensor: Sensor) -> tuple[_SortedCounter, _SortedCounter | None, float, float]:
    """Counters over the ascending beam elevations and their midpoints, and the field-of-view limits
    (top and bottom beam plus half their outer gap), all in radians."""
    asc = sensor.elevations_rad()[::-1]
    above, below = sensor.half_gaps_rad()
    mids = _SortedCounter((asc[1:] + asc[:-1]) / 2.0) if len(asc) > 1 else None
    return _SortedCounter(asc), mids, float(asc[-1] + above[0]), float(asc[0] - below[-1])


def _nearest_rows(sensor: Sensor, e: np.ndarray) -> np.ndarray:
    """:meth:`Sensor.nearest_row` through the lookup (same result, several times faster)."""
    _, mids, top, bottom = _row_lookup(sensor)
    below_mid = np.zeros(len(e), np.int32) if mids is None else mids.count_lt(e)
    row = sensor.n_beams - 1 - below_mid
    row[(e > top) | (e < bottom)] = -1
    return row



def _expand(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For counts c_i: parent index i repeated c_i times and the position 0..c_i-1 within each run (int32)."""
    counts = counts.astype(np.int32, copy=False)
    parent = np.repeat(np.arange(len(counts), dtype=np.int32), counts)
    if len(parent) == len(counts):  # every count is 1 (counts are >= 0)
        return parent, np.zeros(len(parent), np.int32)
    starts = np.cumsum(counts, dtype=np.int64).astype(np.int32) - counts
    pos = np.arange(len(parent), dtype=np.int32) - starts[parent]
    return parent, pos



def zbuffer_numpy(xyz, sensor: Sensor, *, surfel_radius=0.05, origin=None, intensity=None, labels=None,
                  ray_drop: float = 0.0, seed: int = 0, prefer_footprint: bool = True, secondary=None,
                  surface: str = "interpolate", surface_gap: tuple[float, float] = (0.3, 0.05)) -> ResampleResult:
    """:func:`lidpm_data.sensors.resample.zbuffer`'s rule (its docstring) on valid inputs, every step an array."""
    xyz = _check_inputs(xyz, intensity, labels)
    secondary = None if secondary is None else np.asarray(secondary)
    radius = np.asarray(surfel_radius, dtype=np.float32)
    o = _origin(sensor, origin)
    h, w = sensor.n_beams, sensor.n_azimuth
    f32 = np.float32  # angles in float32 (1e-7 rad) halve the memory traffic; ranges of winners in float64
    p = np.asarray(xyz, dtype=f32) - o.astype(f32)
    lift = sensor.beam_height_m is not None  # lasers above the origin: each point seen from its beam's source
    if lift:
        heights = sensor.beam_heights().astype(f32)
        rho = np.hypot(p[:, 0], p[:, 1])
        src = np.zeros(len(p), f32)
        for _ in range(2):  # the nearest beam as seen from its own source (heights vary slowly across beams)
            row0 = _nearest_rows(sensor, np.arctan2(p[:, 2] - src, rho))
            src = heights[np.where(row0 >= 0, row0, np.where(p[:, 2] - src > 0, 0, h - 1))]
        p[:, 2] -= src
    r, e, az, a = _point_angles(p, radius)  # the same numpy in both: what the kernels replaced comes after
    in_range = (r >= sensor.min_range) & (r <= sensor.max_range) & (r > 0)

    # rows: the nearest beam (within half a gap) united with every beam inside the footprint [e - a, e + a]
    el = sensor.elevations_rad().astype(f32)
    beams = _row_lookup(sensor)[0]
    near = _nearest_rows(sensor, e)
    r0 = h - beams.count_le(e + a)  # first row (highest beam) inside
    r1 = h - 1 - beams.count_lt(e - a)  # last row inside
    empty = r0 > r1
    has = near >= 0
    r0 = np.where(empty, near, np.where(has, np.minimum(r0, near), r0))
    r1 = np.where(empty, near, np.where(has, np.maximum(r1, near), r1))
    nrows = np.where((empty & ~has) | ~in_range, 0, r1 - r0 + 1)
    pe, k = _expand(nrows)  # one entry per (point, row)
    row = r0[pe] + k
    is_near = row == near[pe]

    # columns of each (point, row): the chord of the footprint disk along that beam, plus the point's own bin
    e_pe, a_pe = e[pe], a[pe]
    de = el[row] - e_pe
    chord = np.sqrt(np.maximum(a_pe * a_pe - de * de, 0)) / np.maximum(np.cos(e_pe), f32(0.05))
    scale = f32(w / (2.0 * np.pi))
    az_row = az[pe]
    if sensor.azimuth_offset_deg is not None:
        az_row = az_row - np.deg2rad(np.asarray(sensor.azimuth_offset_deg)).astype(f32)[row]
    u = (f32(np.pi) - az_row) * scale - f32(0.5)  # column coordinate, column c centred at u = c
    half = chord * scale
    cn = np.floor(u + f32(0.5)).astype(np.int32)
    f0 = np.ceil(u - half).astype(np.int32)  # columns whose ray crosses the disk: f0..f1
    f1 = np.floor(u + half).astype(np.int32)
    c0 = np.where(is_near, np.minimum(f0, cn), f0)
    c1 = np.where(is_near, np.maximum(f1, cn), f1)
    ncols = np.clip(c1 - c0 + 1, 0, w)
    pc, kc = _expand(ncols)
    cu = c0[pc] + kc  # in [-w, 2w): wrap without an integer division
    if len(cu) and (cu.min() < -w or cu.max() >= 2 * w):  # large per-beam azimuth offsets
        col = cu % w
    else:
        col = np.where(cu < 0, cu + w, np.where(cu >= w, cu - w, cu))
    cell = row[pc] * w + col
    point = pe[pc]

    # nearest per cell: key = [fallback flag (bit 62) | rank (bits 60-61) | float32 range bits (monotonic for
    # positive floats; bits 29-59) | point (bits 0-28)]
    key = (r.view(np.int32).astype(np.int64)[point] << 29) | point
    if secondary is not None:
        key |= secondary.astype(np.int64)[point] << 60
    if prefer_footprint:
        covered = (np.abs(de) <= a_pe)[pc] & (cu >= f0[pc]) & (cu <= f1[pc])
        key |= (~covered).astype(np.int64) << 62
    best = np.full(h * w, _NO_WINNER, dtype=np.int64)
    np.minimum.at(best, cell, key)
    cells = np.nonzero(best != _NO_WINNER)[0]
    winner = best[cells] & 0x1FFFFFFF
    if surface == "interpolate":
        winner, rng = _front_surface(surface_gap, best, key, cell, point, r, de[pc],
                                     (u[pc] - cu.astype(f32)) * np.cos(e[point]) / scale, cells)
    elif surface == "nearest":
        rng = r[winner].astype(np.float64) if lift else \
            np.linalg.norm(np.asarray(xyz)[winner].astype(np.float64) - o, axis=1)
    else:
        raise DataError(None, f"unknown surface rule {surface!r}; valid: nearest, interpolate")
    inten = None if intensity is None else np.asarray(intensity)[winner]
    lab = None if labels is None else np.asarray(labels)[winner]
    return _result(sensor, o, "zbuffer", cells, rng, inten, lab, winner, ray_drop, seed)


def _front_surface(gap, best, key, cell, point, r, de, da, cells) -> tuple[np.ndarray, np.ndarray]:
    """``surface="interpolate"`` of :func:`zbuffer`: (the entry nearer to the ray, interpolated range) per
    filled cell. ``de``/``da``: each entry's elevation / azimuth offset from its cell's ray (radians). Per side of
    the ray the front entry nearest to it (angular distance) is picked; the range is linear in elevation
    between the two picks."""
    class_bits = np.int64(0x7) << 60  # footprint flag (bit 62) and rank (bits 60-61)
    same = np.flatnonzero((key & class_bits) == (best[cell] & class_bits))
    rr = r[point[same]]
    order = np.argsort((cell[same].astype(np.int64) << 31) | rr.view(np.int32), kind="stable")
    sc, sr = cell[same][order], rr[order].astype(np.float64)
    new_cell = np.ones(len(sc), bool)
    new_cell[1:] = sc[1:] != sc[:-1]
    jump = np.zeros(len(sc), bool)
    jump[1:] = ~new_cell[1:] & (np.diff(sr) > gap[0] + gap[1] * sr[:-1])
    behind = np.cumsum(jump)
    behind -= np.maximum.accumulate(np.where(new_cell, behind, 0))  # gaps since the cell's nearest entry
    ok = same[order[behind == 0]]
    c, p, de, da = cell[ok], point[ok], de[ok], da[ok]
    ang = np.sqrt(de * de + da * da).astype(np.float32)
    picks, offsets = [], []
    for side in (de >= 0, de < 0):  # entries below the ray (de >= 0: the ray is above them), then above it
        cs, ps = c[side], p[side]
        k2 = (ang[side].view(np.int32).astype(np.int64) << 29) | ps
        b2 = np.full(len(best), _NO_WINNER, dtype=np.int64)
        np.minimum.at(b2, cs, k2)
        won = k2 == b2[cs]  # the picked entry of each cell (keys are unique per cell)
        off = np.zeros(len(best), np.float64)
        off[cs[won]] = np.abs(de[side][won])
        picks.append(b2[cells])
        offsets.append(off[cells])
    (lo, hi), (e_lo, e_hi) = picks, offsets
    has_lo, has_hi = lo != _NO_WINNER, hi != _NO_WINNER
    p_lo, p_hi = np.where(has_lo, lo & 0x1FFFFFFF, 0), np.where(has_hi, hi & 0x1FFFFFFF, 0)
    r_lo, r_hi = r[p_lo].astype(np.float64), r[p_hi].astype(np.float64)
    both = has_lo & has_hi
    span = e_lo + e_hi
    w_lo = np.where(both, np.divide(e_hi, span, out=np.full(len(span), 0.5), where=span > 0), has_lo)
    rng = w_lo * np.where(has_lo, r_lo, 0.0) + (1.0 - w_lo) * np.where(has_hi, r_hi, 0.0)
    a_lo = np.where(has_lo, (lo >> 29).astype(np.int32).view(np.float32), np.inf)
    a_hi = np.where(has_hi, (hi >> 29).astype(np.int32).view(np.float32), np.inf)
    return np.where(a_lo <= a_hi, p_lo, p_hi), rng
