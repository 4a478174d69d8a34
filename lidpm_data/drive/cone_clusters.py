"""Rings of a scan from its geometry alone, whatever the order of its points: clusters of the points'
elevation, split finely, joined where two clusters never share an azimuth column, each fitted as its laser's
cone (:func:`lidpm_data.drive.rings.fit_cones`) and every point given to the cone nearest to it.

1. **Common laser height.** Many sensors' lasers sit a few centimetres above or below the frame's origin
   (Ouster: ~36 mm, the sensor frame's origin is below the optical centre); seen from the origin a ring's
   elevation then changes with range. The height ``h0`` that makes the histogram of the slopes
   ``(z - h0) / rho`` sharpest (largest sum of squared counts) is searched on a subsample, coarse then fine;
   then each band of elevation its own (:func:`block_heights`: HDL-64E's upper and lower blocks).
2. **Elevation peaks.** Peaks of that histogram (0.01 degree bins) whose prominence is at least half their
   height: rings spread by noise split into several peaks (never the other way round for rings further
   apart than a few bins).
3. **Joining.** Each point goes to its nearest cluster; two clusters neighbouring in elevation are one ring
   when they are seldom seen in the same azimuth column (a laser returns at most once per column; two lasers
   return together wherever both hit something): the pair sharing the fewest columns (fewer than
   :data:`JOIN_SHARE` of the smaller one's columns) is joined first, again until no pair qualifies.
4. **Cones.** Every ring is fitted as its cone and the points are given to the nearest cone, twice.

All geometry is in the scan's frame: metres, ``rho`` the horizontal distance from the sensor's vertical axis.
"""

from __future__ import annotations

import numpy as np

from ..errors import DataError

#: Two clusters are one ring when they share fewer than this share of the smaller one's azimuth columns.
JOIN_SHARE = 0.5
#: Points nearer than this (metres, horizontally) get no ring from the geometry (the car's own body).
MIN_RHO = 1.0
#: Histogram bin (degrees) of the elevation peaks.
PEAK_BIN_DEG = 0.01
#: Laser heights are searched within this distance of the origin (metres).
MAX_HEIGHT_SPAN = 0.4
#: Width of the bands of elevation that get their own laser height (degrees), and how much sharper (sum of
#: squared counts) a band's own height must make its slopes than the common height to be kept.
BAND_DEG = 1.5
BAND_GAIN = 1.15


def _sharpness(u: np.ndarray, v: np.ndarray, h: float, bin_tan: float) -> float:
    """Sum of squared counts of the slopes ``v - h * u`` in bins of ``bin_tan``."""
    w = v - h * u
    c = np.bincount(np.floor(w / bin_tan - np.floor(np.min(w) / bin_tan)).astype(np.int64))
    return float(np.dot(c, c))


def _sharpest(u: np.ndarray, v: np.ndarray, lo: float, hi: float) -> tuple[float, float]:
    """The height in ``[lo, hi]`` (0.02 m steps, then 2 mm around the best) making the slopes ``v - h * u``
    sharpest (0.02 degree bins), and that sharpness."""
    bin_tan = np.tan(np.radians(0.02))
    best = max(np.arange(lo, hi + 1e-9, 0.02), key=lambda h: _sharpness(u, v, h, bin_tan))
    fine = np.arange(best - 0.02, best + 0.02 + 1e-9, 0.002)
    score = [_sharpness(u, v, h, bin_tan) for h in fine]
    j = int(np.argmax(score))
    return float(fine[j]), float(score[j])


def common_height(rho: np.ndarray, z: np.ndarray, span: float = MAX_HEIGHT_SPAN, n: int = 8000) -> float:
    """The laser height (metres) that makes the points' slopes ``(z - h) / rho`` cluster most tightly: the
    sum of squared counts of 0.02 degree bins, searched in 0.02 m steps over ``[-span, span]`` then 2 mm
    steps around the best; on ``n`` points spread over the scan."""
    idx = np.arange(0, len(rho), max(len(rho) // n, 1))
    return _sharpest(1.0 / rho[idx], z[idx] / rho[idx], -span, span)[0]


def block_heights(rho: np.ndarray, z: np.ndarray, h0: float, n: int = 8000) -> tuple[np.ndarray, np.ndarray]:
    """Laser heights by band of elevation, for sensors whose lasers sit in blocks mounted at different heights
    (HDL-64E: upper block ~0.21 m, lower ~0.12 m above the origin): the slopes ``(z - h0) / rho`` (of ``n``
    points spread over the scan) are cut into bands :data:`BAND_DEG` wide; each band gets the height that makes
    its slopes sharpest (as :func:`common_height`, all bands at once), kept only where it sharpens them by
    :data:`BAND_GAIN` over ``h0`` (a band of rings at one distance, the ground, cannot tell its height).
    Returns the bands' lower edges (slopes seen from ``h0``, ascending) and heights."""
    idx = np.arange(0, len(rho), max(len(rho) // n, 1))
    u = np.ascontiguousarray(1.0 / rho[idx], np.float64)
    v = np.ascontiguousarray(z[idx] / rho[idx], np.float64)
    s = v - h0 * u
    width = np.tan(np.radians(BAND_DEG))
    lo = float(s.min())
    band = np.floor((s - lo) / width).astype(np.int64)
    nb = int(band.max()) + 1
    edges = lo + width * np.arange(nb)
    if nb < 2:
        return edges, np.array([h0])
    from ..kernels import band_sharpness

    bin_tan = np.tan(np.radians(0.02))

    def scores(base: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """(offsets, bands) sharpness of each band's slopes seen from its ``base`` height plus each offset."""
        return band_sharpness(u, v, band, nb, np.ascontiguousarray(base, np.float64),
                              np.ascontiguousarray(offsets, np.float64), bin_tan)

    zero = np.zeros(nb)
    coarse = np.arange(-MAX_HEIGHT_SPAN, MAX_HEIGHT_SPAN + 1e-9, 0.02)
    best = coarse[np.argmax(scores(zero, coarse), axis=0)]
    fine = np.arange(-0.02, 0.02 + 1e-9, 0.002)
    table = scores(best, fine)
    h = best + fine[np.argmax(table, axis=0)]
    base = scores(zero, np.array([h0]))[0]
    keep = (table.max(axis=0) > BAND_GAIN * base) & (np.bincount(band, minlength=nb) >= 100)
    h = np.concatenate([[h0], np.where(keep, h, h0), [h0]])
    # a block of lasers spans several bands: a band whose height its neighbours do not share keeps h0
    return edges, np.median(np.stack([h[:-2], h[1:-1], h[2:]]), axis=0)


def elevation_peaks(elev_deg: np.ndarray) -> np.ndarray:
    """Ascending elevations (degrees) of the histogram peaks (:data:`PEAK_BIN_DEG` bins, smoothed over 3)
    whose prominence is at least half their height and that hold at least 3 points."""
    from scipy.signal import find_peaks

    lo = float(elev_deg.min()) - 5 * PEAK_BIN_DEG
    counts = np.bincount(((elev_deg - lo) / PEAK_BIN_DEG).astype(np.int64)).astype(np.float64)
    smooth = np.convolve(np.concatenate([counts, np.zeros(3)]), np.ones(3) / 3.0, mode="same")
    peaks, props = find_peaks(smooth, prominence=0)
    keep = (props["prominences"] >= 0.5 * smooth[peaks]) & (smooth[peaks] >= 1.0)
    return lo + (peaks[keep] + 0.5) * PEAK_BIN_DEG


def join_clusters(ring: np.ndarray, az: np.ndarray, k: int, n_columns: int) -> tuple[np.ndarray, int]:
    """Join neighbouring clusters (ids ``0..k-1`` ascending in elevation, -1 none) that are one ring: the pair
    sharing the smallest share of azimuth columns (``n_columns`` per turn) first, while that share is under
    :data:`JOIN_SHARE`. Returns the new ids (ascending in elevation) and their number."""
    ok = ring >= 0
    col = (np.floor((az[ok] + np.pi) / (2 * np.pi) * n_columns).astype(np.int64)) % n_columns
    occ = np.zeros((k, n_columns), bool)
    occ[ring[ok], col] = True
    rows = list(occ)
    members = [[j] for j in range(k)]

    def share(a: np.ndarray, b: np.ndarray) -> float:
        return float((a & b).sum()) / max(min(int(a.sum()), int(b.sum())), 1)

    pair = [share(rows[j], rows[j + 1]) for j in range(k - 1)]
    while pair:
        j = int(np.argmin(pair))
        if pair[j] >= JOIN_SHARE:
            break
        rows[j] = rows[j] | rows.pop(j + 1)
        members[j] += members.pop(j + 1)
        pair.pop(j)
        if j < len(pair):
            pair[j] = share(rows[j], rows[j + 1])
        if j > 0:
            pair[j - 1] = share(rows[j - 1], rows[j])
    new = np.empty(k, np.int64)
    for g, mem in enumerate(members):
        new[mem] = g
    return np.where(ring >= 0, new[np.maximum(ring, 0)], -1), len(members)


def cluster_rings(xyz: np.ndarray):
    """Ring ids (ascending in elevation, -1 for points nearer than :data:`MIN_RHO`) and their
    :class:`~lidpm_data.drive.rings.ConeFit` from the geometry alone (module docstring)."""
    from ..kernels import nearest_cone
    from .cones import azimuth_columns, fit_cones

    p = np.asarray(xyz)[:, :3]
    x, y, z = (p[:, i].astype(np.float64) for i in range(3))
    rho = np.hypot(x, y)
    near = ~(rho > MIN_RHO) | ~np.isfinite(z)
    if (~near).sum() < 100:
        raise DataError(None, f"{int((~near).sum())} points beyond {MIN_RHO} m: too few to find the scan's rings")
    az = np.arctan2(y, x)
    rho_f, z_f = np.where(near, 1.0, rho), np.where(near, 0.0, z)
    far = rho_f > 2.0
    h0 = common_height(rho_f[far], z_f[far])
    edges, heights = block_heights(rho_f[far], z_f[far], h0)
    h_pt = heights[np.clip(np.searchsorted(edges, (z_f[far] - h0) / rho_f[far], "right") - 1, 0, len(edges) - 1)]
    el_pt = np.degrees(np.arctan((z_f[far] - h_pt) / rho_f[far]))
    elev = elevation_peaks(el_pt)
    if len(elev) < 2:
        raise DataError(None, "the scan shows fewer than two rings: cannot build its range image")
    tan_e = np.tan(np.radians(elev))
    # each peak's height: the mean height of the points that make it (within a bin of it)
    j = np.clip(np.searchsorted(elev, el_pt), 1, len(elev) - 1)
    j -= (el_pt - elev[j - 1]) < (elev[j] - el_pt)
    on = np.abs(el_pt - elev[j]) <= PEAK_BIN_DEG
    height = np.bincount(j[on], h_pt[on], len(elev)) / np.maximum(np.bincount(j[on], minlength=len(elev)), 1)
    height = np.where(np.bincount(j[on], minlength=len(elev)) > 0, height, h0)

    def nearest(t: np.ndarray, h: np.ndarray) -> np.ndarray:
        ring = nearest_cone(rho_f, z_f, t, h, float(h.mean()), 3)[0].astype(np.int64)
        ring[near] = -1
        return ring

    ring = nearest(tan_e, height)
    n_columns = azimuth_columns(p, ring)  # the split clusters sample their azimuths as their rings do
    ring, k = join_clusters(ring, az, len(elev), n_columns)
    fit = None
    for _ in range(2):
        fit = _sorted_fit(fit_cones(p, ring, rho), ring)
        ring = nearest(fit.tan_e, fit.height)
        ring, k2 = join_clusters(ring, az, len(fit.ids), n_columns)
        if k2 == len(fit.ids):
            break
    fit = fit_cones(p, ring, rho)
    return ring, fit


def _sorted_fit(fit, ring: np.ndarray):
    """The fit's cones in ascending order of elevation at 20 m (the order :func:`nearest_cone` searches)."""
    order = np.argsort(fit.tan_e + fit.height / 20.0, kind="stable")
    return type(fit)(fit.ids[order], fit.tan_e[order], fit.height[order], fit.counts[order],
                     fit.fit_share[order], fit.order_share[order])
