"""Compiled inner loops (numba) of the z-buffer and of range-image lookups.

**Z-buffer.** :func:`lidpm_data.sensors.resample.zbuffer` states the rule and computes each point's range, elevation,
azimuth and footprint with numpy; the loops here carry out the rest point by point instead of one numpy array
per (point, row, column) entry and a sort of all of them, which on a sequence scene (a scan plus the drive's
map, ~350K points) cost ~0.25 s a scan:

1. :func:`rows`: each point's nearest row and the rows its footprint covers;
2. :func:`splat`: each cell's best key (``[uncovered flag | rank | float32 range bits | point]``, the smallest
   wins), keeping every entry (cell, key, elevation and azimuth offset from the ray) when asked;
3. :func:`front_surface` (``surface="interpolate"``): per cell the entries of the winning class (footprint flag
   and rank), sorted by range, cut at the first gap in range larger than ``gap_m + gap_rel * range``; of those
   the entry nearest to the ray from below and from above, whose ranges are interpolated linearly in elevation.

The arithmetic is the numpy formulation's, operation by operation in float32; the sensor's tables come in as
float64 so comparisons against them are exact, and the results are bit for bit those of the numpy version
(``tests/_zbuffer_numpy.py``).

**Rings and range images.** :func:`rows_above`: for points in a scan's frame, how many of the scan's rings pass
at or above each one (:meth:`lidpm_data.drive.rings.Beams.rows_above`), the search started from a table of the rings'
slopes (:func:`slope_table`; the counts are the binary search's); :func:`bracket`: that, the point's column and
the nearest returns of the rings just above and below it in one pass (the range image's free-space and occlusion
tests); :func:`nearest_returns`: a scan's range image; :func:`keep_visible`: the points the occlusion test keeps,
compacted. **Maps.** :func:`near_in_frame`: the map rows near a pose, in the pose's frame.

Everything is compiled on first use (about 20 s the first time on a 2-core machine) and cached on disk
(``cache=True``, in ``__pycache__`` beside this file or numba's cache directory); each new process then loads
the compiled code in about a second.
"""

from __future__ import annotations

import numpy as np
from numba import njit

NO_WINNER = np.iinfo(np.int64).max
_CLASS_SHIFT = 60
_UNCOVERED = np.int64(1) << 62
_POINT_MASK = 0x1FFFFFFF


@njit(cache=True, error_model="numpy", inline="always")
def _count_below(v, x, strict):
    """Number of values of ascending ``v`` below ``x`` (``strict``) or at most ``x``: numpy's
    ``searchsorted(v, x, 'left' / 'right')``."""
    lo, hi = 0, v.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if v[mid] < x or (not strict and v[mid] == x):
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True, error_model="numpy", inline="always")
def _nearest(e, mids, h, top, bottom):
    if e > top or e < bottom:
        return -1
    return h - 1 - _count_below(mids, np.float64(e), True)


@njit(cache=True, error_model="numpy")
def nearest_rows(e, mids, h, top, bottom):
    """The nearest row of each elevation (:meth:`~lidpm_data.sensors.Sensor.nearest_row`), -1 outside the
    field of view (``top``/``bottom``, float32)."""
    out = np.empty(e.shape[0], np.int32)
    for i in range(e.shape[0]):
        out[i] = _nearest(e[i], mids, h, top, bottom)
    return out


@njit(cache=True, error_model="numpy")
def rows(r, e, a, el_asc, mids, top, bottom, min_range, max_range):
    """Per point (range ``r``, elevation ``e`` and footprint half-angle ``a``, float32): the nearest row
    ``near`` (-1 outside the field of view) and the first and last row ``r0``/``r1`` to visit (``r1 < r0``:
    none): the nearest row united with every row inside ``[e - a, e + a]``. Rows count from the top beam;
    ``el_asc``: the beams' elevations ascending, ``mids`` their midpoints (float64), ``top``/``bottom`` the
    field of view's limits (float32)."""
    n = r.shape[0]
    h = el_asc.shape[0]
    near = np.empty(n, np.int32)
    r0 = np.empty(n, np.int32)
    r1 = np.empty(n, np.int32)
    for i in range(n):
        ei, ai, ri = e[i], a[i], r[i]
        ni = _nearest(ei, mids, h, top, bottom)
        near[i] = ni
        lo = h - _count_below(el_asc, np.float64(np.float32(ei + ai)), False)
        hi = h - 1 - _count_below(el_asc, np.float64(np.float32(ei - ai)), True)
        if lo > hi:
            lo = ni
            hi = ni
        elif ni >= 0:
            lo = min(lo, ni)
            hi = max(hi, ni)
        if not (ri >= min_range and ri <= max_range and ri > 0) or lo < 0:
            lo, hi = 0, -1
        r0[i] = lo
        r1[i] = hi
    return near, r0, r1


@njit(cache=True, error_model="numpy")
def splat(r, e, az, a, cos_e, near, r0, r1, rank, el, az_off, scale, w, prefer_footprint, keep_entries):
    """(each cell's best key, :data:`NO_WINNER` where nothing landed; and with ``keep_entries`` every entry:
    cell, key, elevation offset ``de`` and azimuth offset ``da`` of the point from the cell's ray (radians)).
    ``rank``: per point (uint8) or empty; ``el``/``az_off``: each row's elevation and azimuth offset
    (float32); ``scale``: columns per radian."""
    h = el.shape[0]
    best = np.full(h * w, NO_WINNER, np.int64)
    has_rank = rank.shape[0] > 0
    rbits = r.view(np.int32)  # positive float32: its bits order like the value
    cap = 16 + 2 * r.shape[0] if keep_entries else 0
    n_ent = 0
    ent_cell = np.empty(cap, np.int32)
    ent_key = np.empty(cap, np.int64)
    ent_de = np.empty(cap, np.float32)
    ent_da = np.empty(cap, np.float32)
    half_pixel = np.float32(0.5)
    for i in range(r.shape[0]):
        base = (np.int64(rbits[i]) << 29) | i
        if has_rank:
            base |= np.int64(rank[i]) << _CLASS_SHIFT
        ei, ai, ci = e[i], a[i], cos_e[i]
        if ci < np.float32(0.05):
            ci = np.float32(0.05)
        for row in range(r0[i], r1[i] + 1):
            # the chord of the footprint disk along this beam, in columns, plus the point's own bin
            de = np.float32(el[row] - ei)
            ch = np.float32(ai * ai - de * de)
            if ch < 0:
                ch = np.float32(0.0)
            chord = np.float32(np.float32(np.sqrt(ch)) / ci)
            u = np.float32(np.float32(np.float32(np.float32(np.pi) - np.float32(az[i] - az_off[row])) * scale)
                           - half_pixel)
            half = np.float32(chord * scale)
            f0 = np.int64(np.ceil(np.float32(u - half)))  # columns whose ray crosses the disk: f0..f1
            f1 = np.int64(np.floor(np.float32(u + half)))
            c0, c1 = f0, f1
            if row == near[i]:
                cn = np.int64(np.floor(np.float32(u + half_pixel)))
                c0, c1 = min(f0, cn), max(f1, cn)
            nc = min(max(c1 - c0 + 1, 0), w)
            in_disk = abs(de) <= ai
            if keep_entries and n_ent + nc > cap:
                cap = 2 * cap + nc
                ent_cell = _grow(ent_cell, cap)
                ent_key = _grow(ent_key, cap)
                ent_de = _grow(ent_de, cap)
                ent_da = _grow(ent_da, cap)
            row_start = row * w
            for k in range(nc):
                cu = c0 + k
                key = base
                if prefer_footprint and not (in_disk and cu >= f0 and cu <= f1):
                    key |= _UNCOVERED
                col = cu + w if cu < 0 else (cu - w if cu >= w else cu)
                if col < 0 or col >= w:  # large per-beam azimuth offsets
                    col = cu % w
                cell = row_start + col
                if key < best[cell]:
                    best[cell] = key
                if keep_entries:
                    ent_cell[n_ent] = cell
                    ent_key[n_ent] = key
                    ent_de[n_ent] = de
                    ent_da[n_ent] = np.float32(np.float32(np.float32(u - np.float32(cu)) * cos_e[i]) / scale)
                    n_ent += 1
    return best, ent_cell[:n_ent], ent_key[:n_ent], ent_de[:n_ent], ent_da[:n_ent]


@njit(cache=True, error_model="numpy")
def _grow(arr, cap):
    out = np.empty(cap, arr.dtype)
    out[:arr.shape[0]] = arr
    return out


@njit(cache=True, error_model="numpy", inline="always")
def _by_range(g_r, s, t, out):
    """``out[:t - s]`` = indices ``s..t-1`` ordered by ``g_r`` (stable insertion sort: a cell holds a few)."""
    for m in range(t - s):
        j = s + m
        v = g_r[j]
        k = m
        while k > 0 and g_r[out[k - 1]] > v:
            out[k] = out[k - 1]
            k -= 1
        out[k] = j


@njit(cache=True, error_model="numpy")
def front_surface(best, ent_cell, ent_key, ent_de, ent_da, r, gap_m, gap_rel):
    """(filled cells ascending, the entry nearer to the ray per cell, interpolated range per cell) from
    :func:`splat`'s entries."""
    ncell = best.shape[0]
    class_mask = np.int64(0x7) << _CLASS_SHIFT
    start = np.zeros(ncell + 1, np.int64)
    same = np.empty(ent_cell.shape[0], np.bool_)
    for j in range(ent_cell.shape[0]):
        c = ent_cell[j]
        same[j] = (ent_key[j] & class_mask) == (best[c] & class_mask)
        if same[j]:
            start[c + 1] += 1
    for c in range(ncell):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    g_r = np.empty(start[ncell], np.float32)
    g_j = np.empty(start[ncell], np.int64)
    for j in range(ent_cell.shape[0]):  # gathered per cell in entry order (points ascending)
        if same[j]:
            c = ent_cell[j]
            g_j[fill[c]] = j
            g_r[fill[c]] = r[ent_key[j] & _POINT_MASK]
            fill[c] += 1
    n_out = 0
    for c in range(ncell):
        if best[c] != NO_WINNER:
            n_out += 1
    cells = np.empty(n_out, np.int64)
    winner = np.empty(n_out, np.int64)
    rng = np.empty(n_out, np.float64)
    order = np.empty(64, np.int64)
    inf = np.float32(np.inf)
    o = 0
    for c in range(ncell):
        if best[c] == NO_WINNER:
            continue
        s, t = start[c], start[c + 1]
        if t - s > order.shape[0]:
            order = np.empty(2 * (t - s), np.int64)
        if t - s > 64:
            order[:t - s] = np.argsort(g_r[s:t], kind="mergesort") + s
        else:
            _by_range(g_r, s, t, order)
        lo_ang, hi_ang = inf, inf
        lo_p, hi_p = -1, -1
        lo_off, hi_off = 0.0, 0.0
        prev = 0.0
        for m in range(t - s):
            rj = np.float64(g_r[order[m]])
            if m > 0 and rj - prev > gap_m + gap_rel * prev:
                break  # behind the first gap: occluded
            prev = rj
            j = g_j[order[m]]
            de, da, pj = ent_de[j], ent_da[j], ent_key[j] & _POINT_MASK
            ang = np.float32(np.sqrt(np.float32(np.float32(de * de) + np.float32(da * da))))
            if de >= 0:  # the ray passes above the entry
                if ang < lo_ang or (ang == lo_ang and pj < lo_p):
                    lo_ang, lo_p, lo_off = ang, pj, abs(np.float64(de))
            elif ang < hi_ang or (ang == hi_ang and pj < hi_p):
                hi_ang, hi_p, hi_off = ang, pj, abs(np.float64(de))
        has_lo, has_hi = lo_p >= 0, hi_p >= 0
        if has_lo and has_hi:
            span = lo_off + hi_off
            w_lo = hi_off / span if span > 0 else 0.5
        else:
            w_lo = 1.0 if has_lo else 0.0
        r_lo = np.float64(r[lo_p]) if has_lo else 0.0
        r_hi = np.float64(r[hi_p]) if has_hi else 0.0
        rng[o] = w_lo * r_lo + (1.0 - w_lo) * r_hi
        winner[o] = lo_p if lo_ang <= hi_ang else hi_p
        cells[o] = c
        o += 1
    return cells, winner, rng


#: Bins of the slope table that starts the row search (:func:`slope_table`): about 60 per row of a 64-beam scan.
SLOPE_BINS = 4096


def slope_table(tan_e: np.ndarray, bins: int = SLOPE_BINS) -> tuple[np.ndarray, float, float]:
    """(counts, first slope, bins per unit slope): ``counts[b]`` rows whose ``-tan_e`` is at most the start of
    bin ``b``, the starting guess of :func:`_count_rows`. Rows whose slopes are not in order (never from
    :mod:`lidpm_data.drive.rings`) get a scale of -1: the search is then the binary search it replaces."""
    s = -np.asarray(tan_e, np.float64)
    if len(s) == 0 or not (np.diff(s) >= 0).all() or not np.isfinite(s).all():
        return np.zeros(1, np.int64), 0.0, -1.0
    lo, span = float(s[0]), float(s[-1] - s[0])
    scale = bins / span if span > 0 else 0.0
    edges = lo + np.arange(bins + 2) / scale if scale > 0 else np.full(1, lo)
    return np.searchsorted(s, edges, side="right").astype(np.int64), lo, scale


@njit(cache=True, error_model="numpy", inline="always")
def _count_rows(x, tan_e, counts, lo, scale):
    """Rows whose ``-tan_e`` is at most ``x`` (``tan_e`` descending): the slope table's count at ``x``'s bin,
    moved to the exact count (it is only a starting guess, so the result is the binary search's)."""
    k = tan_e.shape[0]
    if scale < 0:
        lo_i, hi_i = 0, k
        while lo_i < hi_i:
            mid = (lo_i + hi_i) >> 1
            if -tan_e[mid] <= x:
                lo_i = mid + 1
            else:
                hi_i = mid
        return lo_i
    f = (x - lo) * scale
    last = counts.shape[0] - 1
    if not (f >= 0):  # below the first slope, or NaN
        c = 0
    elif f >= last:
        c = counts[last]
    else:
        c = counts[np.int64(f)]
    while c > 0 and -tan_e[c - 1] > x:
        c -= 1
    while c < k and -tan_e[c] <= x:
        c += 1
    return c


@njit(cache=True, error_model="numpy", inline="always")
def _rows_above(ri, zi, tan_e, height, mean_h, max_steps, counts, lo, scale):
    k = tan_e.shape[0]
    x = -(zi - mean_h) / max(ri, 1e-6)
    count = _count_rows(x, tan_e, counts, lo, scale)  # rows whose slope >= (z - h) / rho
    for _ in range(max_steps):  # heights differ between rows by centimetres: a step or two at most
        up = min(max(count - 1, 0), k - 1)  # the last row counted: it must pass at or above the point
        dn = min(count, k - 1)  # the first row not counted: it must pass below the point
        wrong_up = count > 0 and ri * tan_e[up] + height[up] < zi
        wrong_dn = count < k and ri * tan_e[dn] + height[dn] >= zi
        if not (wrong_up or wrong_dn):
            break
        count = count - int(wrong_up) + int(wrong_dn)
    return count


@njit(cache=True, error_model="numpy")
def rows_above(rho, z, tan_e, height, mean_h, max_steps, counts, lo, scale):
    """Per point (horizontal distance ``rho`` and height ``z``, float64), the number of rows whose ray passes
    at or above it (:meth:`~lidpm_data.drive.rings.Beams.rows_above`): found among the rows' slopes (``tan_e``,
    descending; ``counts, lo, scale``: their :func:`slope_table`) with the mean laser height ``mean_h``, then
    moved by the exact heights of the rows next to it, at most ``max_steps`` times."""
    out = np.empty(rho.shape[0], np.int64)
    for i in range(rho.shape[0]):
        out[i] = _rows_above(rho[i], z[i], tan_e, height, mean_h, max_steps, counts, lo, scale)
    return out


@njit(cache=True, error_model="numpy")
def near_in_frame(pts, starts, stops, cx, cy, radius, pose):
    """The points of the row ranges ``[starts[j], stops[j])`` of ``pts`` (float32 (M, 3)) within ``radius``
    (x/y) of ``(cx, cy)``: their row numbers and ``pose @ [p, 1]`` (float64, evaluated per output column as
    ``r0 * x + r1 * y + r2 * z + t``, like :func:`lidpm_data.geometry.transform`)."""
    total = 0
    for j in range(starts.shape[0]):
        total += stops[j] - starts[j]
    index = np.empty(total, np.int64)
    n = 0
    for j in range(starts.shape[0]):
        for i in range(starts[j], stops[j]):
            if np.hypot(np.float64(pts[i, 0]) - cx, np.float64(pts[i, 1]) - cy) < radius:
                index[n] = i
                n += 1
    out = np.empty((n, 3), np.float64)
    for m in range(n):
        i = index[m]
        x, y, z = np.float64(pts[i, 0]), np.float64(pts[i, 1]), np.float64(pts[i, 2])
        for k in range(3):
            out[m, k] = pose[k, 0] * x + pose[k, 1] * y + pose[k, 2] * z + pose[k, 3]
    return index[:n], out



@njit(cache=True, error_model="numpy")
def bracket(p, az, tan_e, height, mean_h, near3, max_steps, counts, lo, scale):
    """For points ``p`` (N, 3) in a scan's frame (float32 or float64, taken as float64) and their azimuth
    ``az = arctan2(y, x)`` (float64):
    horizontal distance ``rho``, whether a ring passes above and one below the point (``inside``), and the
    nearest returns ``near3`` (K, W) of the ring just above and of the ring just below it in the point's column
    (:meth:`lidpm_data.drive.rangeimage.RangeImage.free` and friends; rows as :func:`rows_above`, the column as
    :func:`lidpm_data.drive.rangeimage.columns`)."""
    n = p.shape[0]
    k, w = near3.shape
    rho = np.empty(n, np.float64)
    inside = np.empty(n, np.bool_)
    ra = np.empty(n, np.float32)
    rb = np.empty(n, np.float32)
    per_rad = w / (2 * np.pi)
    for i in range(n):
        ri, zi = np.hypot(np.float64(p[i, 0]), np.float64(p[i, 1])), np.float64(p[i, 2])
        # the rows passing at or above the point: _rows_above written out (as an inlined function ~25 % slower)
        count = _count_rows(-(zi - mean_h) / max(ri, 1e-6), tan_e, counts, lo, scale)
        for _ in range(max_steps):
            up, dn = min(max(count - 1, 0), k - 1), min(count, k - 1)
            wrong_up = count > 0 and ri * tan_e[up] + height[up] < zi
            wrong_dn = count < k and ri * tan_e[dn] + height[dn] >= zi
            if not (wrong_up or wrong_dn):
                break
            count = count - int(wrong_up) + int(wrong_dn)
        col = min(max(np.int64(np.floor((np.pi - az[i]) * per_rad)), 0), w - 1)
        rho[i] = ri
        inside[i] = count >= 1 and count < k
        ra[i] = near3[min(max(count - 1, 0), k - 1), col]
        rb[i] = near3[min(max(count, 0), k - 1), col]
    return rho, inside, ra, rb


@njit(cache=True, error_model="numpy")
def _nearest_returns(p, az, row, n_rows, w, min_range, with_slope):
    img = np.full((n_rows, w), np.inf, np.float32)
    slope = np.full((n_rows, w) if with_slope else (1, 1), np.nan, np.float32)
    per_rad = w / (2 * np.pi)
    for i in range(p.shape[0]):
        if row[i] < 0:
            continue
        ri = np.hypot(np.float64(p[i, 0]), np.float64(p[i, 1]))
        if not ri > min_range:
            continue
        col = min(max(np.int64(np.floor((np.pi - az[i]) * per_rad)), 0), w - 1)
        v = np.float32(ri)
        if v < img[row[i], col]:
            img[row[i], col] = v
            if with_slope:
                slope[row[i], col] = np.float32(np.float64(p[i, 2]) / ri)
    return img, slope


@njit(cache=True, error_model="numpy")
def nearest_returns(p, az, row, n_rows, w, min_range):
    """The range image (``n_rows`` x ``w`` float32, ``inf`` = no return) of points ``p`` (N, 3) with their
    azimuths ``az = arctan2(y, x)`` (float64) and ring rows ``row`` (-1 = none): per cell the smallest
    horizontal distance (float64, stored as float32) of the points farther than ``min_range``; columns as
    :func:`lidpm_data.drive.rangeimage.columns` numbers them."""
    return _nearest_returns(p, az, row, n_rows, w, min_range, False)[0]


@njit(cache=True, error_model="numpy")
def nearest_returns_slopes(p, az, row, n_rows, w, min_range):
    """:func:`nearest_returns` and, per cell, the slope ``z / rho`` of that nearest return (float32, NaN where no
    point landed): where a return's ray points, for grids whose cells are not rays."""
    return _nearest_returns(p, az, row, n_rows, w, min_range, True)


@njit(cache=True, error_model="numpy")
def nearest3_slopes(rho, slope):
    """Per cell of a range image ``rho`` (K, W), the nearest return of the cell and its two neighbouring columns
    (wrapping around the turn) and that return's ``slope`` (the cell's own first, then the column before, then
    the one after, on ties)."""
    k, w = rho.shape
    near = np.empty((k, w), np.float32)
    sl = np.empty((k, w), np.float32)
    for r in range(k):
        for c in range(w):
            best, pick = rho[r, c], c
            for cc in ((c - 1) % w, (c + 1) % w):
                if rho[r, cc] < best:
                    best, pick = rho[r, cc], cc
            near[r, c] = best
            sl[r, c] = slope[r, pick]
    return near, sl


@njit(cache=True, error_model="numpy")
def grid_bracket(p, az, top_deg, cell_deg, near3, slope3, reach):
    """:func:`bracket` on a fixed angular grid whose cells are not rays (rows top down from ``top_deg``, cells
    ``cell_deg`` apart, a cell's row ``round((top_deg - elevation) / cell_deg)``): each point is bracketed by the
    returns whose own rays pass nearest above and nearest below it, among the nearest returns ``near3`` (K, W) of
    the point's cell and the ``reach`` cells on either side in its column, each at its slope ``slope3``. The
    return in the point's own cell brackets it from above or from below by where its ray points. ``inside``: the
    point's cell is neither the top nor the bottom one (nor beyond them); no return on a side: ``inf``."""
    n = p.shape[0]
    k, w = near3.shape
    rho = np.empty(n, np.float64)
    inside = np.empty(n, np.bool_)
    ra = np.empty(n, np.float32)
    rb = np.empty(n, np.float32)
    per_rad = w / (2 * np.pi)
    for i in range(n):
        ri, zi = np.hypot(np.float64(p[i, 0]), np.float64(p[i, 1])), np.float64(p[i, 2])
        si = zi / max(ri, 1e-6)
        cell = np.int64(np.floor((top_deg - np.degrees(np.arctan2(zi, ri))) / cell_deg + 0.5))
        col = min(max(np.int64(np.floor((np.pi - az[i]) * per_rad)), 0), w - 1)
        rho[i] = ri
        inside[i] = cell >= 1 and cell < k - 1
        best_up, best_dn = np.inf, -np.inf
        up, dn = np.float32(np.inf), np.float32(np.inf)
        for c in range(max(cell - reach, 0), min(cell + reach, k - 1) + 1):
            r = near3[c, col]
            if not r < np.inf:
                continue
            sc = np.float64(slope3[c, col])
            if sc > si:
                if sc < best_up:
                    best_up, up = sc, r
            elif sc > best_dn:
                best_dn, dn = sc, r
        ra[i] = up
        rb[i] = dn
    return rho, inside, ra, rb


@njit(cache=True, error_model="numpy")
def keep_visible(p, rho, inside, ra, rb, margin, margin_per_m, drop_unanswered, drop_hidden):
    """(row numbers kept, those rows of ``p``) of points ``p`` (float32 (N, 3)) with their :func:`bracket`
    outputs, leaving out ``drop_unanswered`` the unanswered points (inside the field of view, no return on
    either bracketing ray) and ``drop_hidden`` the hidden ones (both bracketing returns nearer than
    ``rho - margin - margin_per_m * rho``)."""
    n = p.shape[0]
    index = np.empty(n, np.int64)
    out = np.empty((n, 3), np.float32)
    m = 0
    for i in range(n):
        if inside[i]:
            if drop_unanswered and np.isinf(ra[i]) and np.isinf(rb[i]):
                continue
            lead = rho[i] - margin - margin_per_m * rho[i]
            if drop_hidden and np.float64(ra[i]) < lead and np.float64(rb[i]) < lead:
                continue
        index[m] = i
        out[m, 0], out[m, 1], out[m, 2] = p[i, 0], p[i, 1], p[i, 2]
        m += 1
    return index[:m], out[:m]



# ----------------------------------------------------------------------------- ring recovery
@njit(cache=True, error_model="numpy")
def nearest_cone(rho, z, tan_e, height, mean_h, reach):
    """Per point (horizontal distance ``rho``, height ``z``, float64, scan frame), the ring whose cone
    ``z = rho * tan_e + height`` passes nearest in angle, and that angle (radians, as ``|dz| / rho``). The rings
    are sorted by slope ascending (a few out of order where heights differ): the search starts at the slope of
    the point seen from the mean laser height ``mean_h`` and looks ``reach`` rings either side."""
    n = rho.shape[0]
    k = tan_e.shape[0]
    out = np.empty(n, np.int32)
    res = np.empty(n, np.float64)
    for i in range(n):
        r = max(rho[i], 1e-6)
        s = (z[i] - mean_h) / r
        lo, hi = 0, k
        while lo < hi:
            mid = (lo + hi) >> 1
            if tan_e[mid] < s:
                lo = mid + 1
            else:
                hi = mid
        best, bd = -1, 1e300
        for j in range(max(lo - reach, 0), min(lo + reach + 1, k)):
            d = abs(z[i] - (r * tan_e[j] + height[j])) / r
            if d < bd:
                bd = d
                best = j
        out[i] = best
        res[i] = bd
    return out, res


@njit(cache=True, error_model="numpy")
def firing_path(rho, z, guess, tan_e, height, direction, penalty, cap, band):
    """Ring of each point of a scan listed firing by firing (column-major), the rings' index ascending in
    elevation: the path through the points in file order, each point's ring within ``band`` of its ``guess``,
    that minimises the summed angular misses from the rings' cones (radians, each capped at ``cap``) plus
    ``penalty`` for every step that does not move in ``direction`` (+1 or -1: the firing's order), i.e. for
    every new column. Viterbi over the ``2 * band + 1`` candidate rings of each point."""
    n = rho.shape[0]
    k = tan_e.shape[0]
    w = 2 * band + 1
    back = np.empty((n, w), np.int8)
    prev = np.empty(w)
    cur = np.empty(w)
    inf = 1e300
    for i in range(n):
        r = max(rho[i], 1e-6)
        for q in range(w):
            j = guess[i] - band + q
            if j < 0 or j >= k:
                cur[q] = inf
                back[i, q] = 0
                continue
            c = min(abs(z[i] - (r * tan_e[j] + height[j])) / r, cap)
            if i == 0:
                cur[q] = c
                back[i, q] = 0
                continue
            best, arg = inf, 0
            for p in range(w):
                jp = guess[i - 1] - band + p
                if prev[p] >= inf:
                    continue
                v = prev[p] if direction * (j - jp) > 0 else prev[p] + penalty
                if v < best:
                    best = v
                    arg = p
            cur[q] = best + c
            back[i, q] = arg
        for q in range(w):
            prev[q] = cur[q]
    out = np.empty(n, np.int32)
    q, bm = 0, inf
    for p in range(w):
        if prev[p] < bm:
            bm = prev[p]
            q = p
    for i in range(n - 1, -1, -1):
        out[i] = guess[i] - band + q
        q = back[i, q]
    return out



@njit(cache=True, error_model="numpy")
def band_sharpness(u, v, band, n_bands, base, offsets, bin_tan):
    """For each height offset ``offsets[o]`` and band of points ``b`` (``band``: each point's band, int64), the
    sum of squared counts of the band's slopes ``v - (base[b] + offsets[o]) * u`` in bins of ``bin_tan``
    (:func:`lidpm_data.drive.cone_clusters.block_heights`; ``u = 1 / rho``, ``v = z / rho``). (O, B) float64."""
    n = u.shape[0]
    out = np.zeros((offsets.shape[0], n_bands))
    w = np.empty(n, np.int64)
    lo = np.empty(n_bands, np.int64)
    hi = np.empty(n_bands, np.int64)
    start = np.empty(n_bands + 1, np.int64)
    for o in range(offsets.shape[0]):
        lo[:] = np.iinfo(np.int64).max
        hi[:] = np.iinfo(np.int64).min
        for i in range(n):
            b = band[i]
            wi = np.int64(np.floor((v[i] - (base[b] + offsets[o]) * u[i]) / bin_tan))
            w[i] = wi
            lo[b] = min(lo[b], wi)
            hi[b] = max(hi[b], wi)
        start[0] = 0
        for b in range(n_bands):
            start[b + 1] = start[b] + (hi[b] - lo[b] + 1 if hi[b] >= lo[b] else 0)
        counts = np.zeros(start[n_bands], np.int64)
        for i in range(n):
            b = band[i]
            counts[start[b] + w[i] - lo[b]] += 1
        for b in range(n_bands):
            s = 0.0
            for j in range(start[b], start[b + 1]):
                s += float(counts[j]) * float(counts[j])
            out[o, b] = s
    return out
