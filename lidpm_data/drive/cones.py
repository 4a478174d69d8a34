"""A ring's cone: every return of a spinning lidar's laser lies on ``z = rho * tan_e + height`` (``rho`` the horizontal
distance from the sensor's vertical axis, ``height`` the laser's source above the origin). The fit of those cones
to ring ids (:func:`fit_cones`), how well the points follow them (:class:`ConeFit`) and the azimuth resolution of a
ring (:func:`azimuth_columns`): the primitives every ring recovery of :mod:`lidpm_data.drive.rings` shares."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: A scan is "as recorded" when its rings fit their cones to this median angular residual (degrees): raw
#: KITTI HDL-64E rings fit to ~0.001 deg; motion-compensated files (KITTI odometry, SemanticKITTI) miss by
#: ~0.1 deg, because deskewing moved the points off their lasers' cones.
CONE_FIT_DEG = 0.08
#: Ring ids from the point order are rejected when the median ring misses its cone by more than this
#: (degrees): the file is not in ring order (rings are ~0.4 deg apart).
ORDER_REJECT_DEG = 0.3
#: Points closer than this (horizontal, metres) do not enter a ring's cone fit (the car's own body).
FIT_MIN_RHO = 2.0
#: A ring's laser is within this height of the sensor origin (metres; HDL-64E: 0.12-0.21 m).
MAX_LASER_HEIGHT = 0.5


def azimuths(xyz: np.ndarray) -> np.ndarray:
    """The points' azimuths ``arctan2(y, x)`` (float64 radians)."""
    p = np.asarray(xyz)
    return np.arctan2(p[:, 1].astype(np.float64), p[:, 0].astype(np.float64))


def horizontal_distance(xyz: np.ndarray) -> np.ndarray:
    """The points' distance from the sensor's vertical axis (float64 metres)."""
    p = np.asarray(xyz)
    return np.hypot(p[:, 0].astype(np.float64), p[:, 1].astype(np.float64))


@dataclass(frozen=True)
class ConeFit:
    """Per ring id present (ascending): its cone ``z = rho * tan_e + height`` and how well its points fit."""

    ids: np.ndarray
    tan_e: np.ndarray
    height: np.ndarray
    counts: np.ndarray  # points of each ring
    fit_share: np.ndarray  # fraction of its points within CONE_FIT_DEG of the cone
    order_share: np.ndarray  # fraction within ORDER_REJECT_DEG

    def recorded(self) -> bool:
        """The rings holding 95 % of the points fit their cones (median residual within CONE_FIT_DEG)."""
        return bool(self.counts[self.fit_share >= 0.5].sum() >= 0.95 * self.counts.sum())

    def ordered(self) -> bool:
        """The median ring's median residual is within ORDER_REJECT_DEG (the ids are real rings)."""
        return len(self.ids) >= 2 and bool(np.median(self.order_share) >= 0.5)


def fit_cones(xyz: np.ndarray, ring: np.ndarray, rho: np.ndarray | None = None) -> ConeFit:
    """The cone of every ring (:class:`ConeFit`): least squares through the ring's points with
    ``rho > FIT_MIN_RHO``, then again without the points further than 4 mean residuals. A ring with fewer than
    20 such points, a standard deviation of distance under 0.5 m, or a fitted height beyond ``MAX_LASER_HEIGHT``
    gets the height of the nearest properly fitted ring and its points' mean slope from there. All per-ring
    sums are bincounts (no sorting). ``rho``: the points' horizontal distances, when the caller has them."""
    p = np.asarray(xyz)
    rho = horizontal_distance(p) if rho is None else rho
    z = p[:, 2].astype(np.float64)
    valid = ring >= 0
    present = np.bincount(ring[valid])  # ring ids are small non-negative integers: no sort needed
    ids = np.flatnonzero(present)
    lut = np.full(len(present), -1, np.int64)
    lut[ids] = np.arange(len(ids))
    inv = lut[ring[valid]]
    k = len(ids)
    r_all, z_all = rho[valid], z[valid]
    use = r_all > FIT_MIN_RHO

    def fit(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        g, x, y = inv[mask], r_all[mask], z_all[mask]
        n = np.bincount(g, minlength=k).astype(np.float64)
        sx, sy = np.bincount(g, x, k), np.bincount(g, y, k)
        sxx, sxy = np.bincount(g, x * x, k), np.bincount(g, x * y, k)
        nn = np.maximum(n, 1.0)
        var = np.maximum(sxx / nn - (sx / nn) ** 2, 0.0)
        a = np.where(var > 1e-9, (sxy / nn - sx * sy / nn ** 2) / np.where(var > 1e-9, var, 1.0), 0.0)
        return a, sy / nn - a * sx / nn, n, var

    a, b, n, var = fit(use)
    # too few points, too little spread of distance, or a laser "mounted" further than MAX_LASER_HEIGHT from
    # the origin (a flat road seen by a ring at one distance fits any slope with a matching height)
    plain = (n < 20) | (var < 0.25) | (np.abs(b) > MAX_LASER_HEIGHT)
    counts = np.bincount(inv, minlength=k)
    # a ring at one distance (the ground all around) cannot tell its slope from its height: it takes the height
    # of the nearest ring (in file order) that could, lasers of one block being mounted alike
    fitted = np.flatnonzero(~plain)
    if len(fitted):
        near = fitted[np.clip(np.searchsorted(fitted, np.arange(k)), 0, len(fitted) - 1)]
        prev = fitted[np.clip(np.searchsorted(fitted, np.arange(k)) - 1, 0, len(fitted) - 1)]
        pick = np.where(np.abs(prev - np.arange(k)) < np.abs(near - np.arange(k)), prev, near)
        b = np.where(plain, b[pick], b)
    else:
        b = np.where(plain, 0.0, b)
    mean_slope = np.bincount(inv, (z_all - b[inv]) / np.maximum(r_all, 1e-6), k) / np.maximum(counts, 1)
    a = np.where(plain, mean_slope, a)
    res = np.abs(z_all - (a[inv] * r_all + b[inv])) / np.maximum(r_all, 1e-6)
    mean_res = np.bincount(inv[use], res[use], k) / np.maximum(n, 1.0)
    a2, b2, n2, _ = fit(use & (res <= 4.0 * np.maximum(mean_res[inv], 1e-6)))
    refit = ~plain & (n2 >= 10) & (np.abs(b2) <= MAX_LASER_HEIGHT)
    a, b = np.where(refit, a2, a), np.where(refit, b2, b)
    ang = np.degrees(np.arctan(np.abs(z_all - (a[inv] * r_all + b[inv])) / np.maximum(r_all, 1e-6)))
    counted = use | plain[inv]  # near points of fitted rings do not vote (the car's body, parallax)
    g = inv[counted]
    total = np.maximum(np.bincount(g, minlength=k), 1)
    share = [np.bincount(g[ang[counted] <= t], minlength=k) / total for t in (CONE_FIT_DEG, ORDER_REJECT_DEG)]
    return ConeFit(ids, a, b, counts, share[0], share[1])


def ring_steps(xyz: np.ndarray, row: np.ndarray, in_order: bool = False) -> np.ndarray:
    """The azimuth steps (radians) between neighbouring points of each ring, those between 1e-6 and 2 degrees.
    ``in_order``: the points are listed ring by ring in azimuth order already (no sort needed)."""
    az, row = azimuths(xyz), np.asarray(row)
    ok = row >= 0
    if in_order:
        r, a = row[ok], az[ok]
    else:
        # one float key, row first (azimuths span 2 pi < 8): a plain argsort is ~9x faster than lexsort, and
        # the order of exactly equal keys (a zero step either way) changes no step
        r, a = row[ok], az[ok]
        order = np.argsort(r * 8.0 + a)
        r, a = r[order], a[order]
    same = r[1:] == r[:-1]
    step = np.abs(np.diff(a)[same])
    return step[(step > 1e-6) & (step < np.deg2rad(2.0))]


def azimuth_columns(xyz: np.ndarray, row: np.ndarray, in_order: bool = False) -> int:
    """Columns per turn: 360 degrees over the median azimuth step between neighbouring points of a ring
    (2048 when too few steps can be measured); ``in_order`` as :func:`ring_steps`."""
    step = ring_steps(xyz, row, in_order)
    if len(step) < 10:
        return 2048
    return int(np.clip(round(2 * np.pi / float(np.median(step))), 64, 8192))


#: a step between neighbouring points of a ring longer than this many median steps skips a firing (a drop)
SKIP_STEPS = 1.25


def firings_per_turn(xyz: np.ndarray, row: np.ndarray) -> float:
    """Firings per turn of each laser: 360 degrees over the mean azimuth step between neighbouring points of a
    ring, over the steps that skip no firing (shorter than :data:`SKIP_STEPS` median steps). Equal to
    :func:`azimuth_columns` for a laser that fires at even azimuth steps; more where the firings are uneven (a
    KITTI HDL-64E ring fires 7 times per 6.5 median steps: a half step every 7th firing, ~2157 firings per turn
    against 2005 median steps), which the median step misses. NaN when too few steps can be measured."""
    step = ring_steps(xyz, row)
    if len(step) < 10:
        return float("nan")
    step = step[step < SKIP_STEPS * np.median(step)]
    return float(2 * np.pi / step.mean())
