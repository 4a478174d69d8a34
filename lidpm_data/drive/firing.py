"""Rings of a scan listed firing by firing (column-major: each column one firing of all lasers, the order most
drivers write, Ouster and Hesai with per-laser azimuth offsets), from the point order and the rings' cones.

Within a column consecutive points step through the lasers in one direction of elevation, then jump back at
the next column. Given the rings found from the geometry (:func:`lidpm_data.drive.cone_clusters.cluster_rings`,
ids ascending in elevation):

* the file is column-major when most steps between consecutive points change the ring and most of those go one
  way (:func:`column_major`);
* **fixed columns** (every column holds all lasers, no-returns kept, as nuScenes writes): the columns start at
  the big jumps back, nearly all the same number of points apart; a point's ring is its position in its column
  (:func:`fixed_columns`), for the points near the origin too;
* **columns with missing returns**: the ring of each point is found by a Viterbi path through the points
  (:func:`lidpm_data.kernels.firing_path`): each point's ring within a couple of rings of its nearest cone, the
  path's cost the summed misses from the cones plus a penalty for every new column, so a point between two
  cones goes where the order of its column puts it.

Geometry in the scan's frame (metres; ``rho`` horizontal distance from the sensor's axis).
"""

from __future__ import annotations

import numpy as np

#: A file is column-major when at least this share of steps between consecutive points changes the ring ...
MIN_CHANGING = 0.6
#: ... and at least this share of those steps goes in one direction.
MIN_ONE_WAY = 0.75
#: Viterbi: rings either side of a point's nearest cone it may take; the cost of a new column (degrees); the
#: most one point's miss counts (degrees).
BAND = 2
COLUMN_PENALTY_DEG = 1.0
MISS_CAP_DEG = 3.0


def column_major(ring: np.ndarray) -> int:
    """+1 or -1 (the direction of elevation within a column) when the points with a ring (``ring`` ids
    ascending in elevation, -1 none) are listed column by column, else 0."""
    r = ring[ring >= 0]
    if len(r) < 100:
        return 0
    d = np.diff(r)
    moving = d[d != 0]
    if len(moving) < MIN_CHANGING * len(d):
        return 0
    up = float(np.mean(moving > 0))
    if up >= MIN_ONE_WAY:
        return 1
    return -1 if up <= 1.0 - MIN_ONE_WAY else 0


def fixed_columns(ring: np.ndarray, direction: int, n_rings: int) -> np.ndarray | None:
    """Each point's position in its column (0 = the first laser fired) when the columns all hold the same
    number of points (at least three quarters of ``n_rings``, at most twice that): the column starts (a jump
    back of more than a quarter of the rings between consecutive points with a ring) are that number apart for
    at least 90 % of the columns. None otherwise."""
    idx = np.flatnonzero(ring >= 0)
    back = direction * np.diff(ring[idx]) < -max(n_rings // 4, 1)
    starts = idx[1:][back]
    if len(starts) < 10:
        return None
    gaps = np.diff(starts)
    size = int(np.bincount(gaps).argmax())
    if not (0.75 * n_rings <= size <= 2 * n_rings) or np.mean(gaps == size) < 0.9:
        return None
    phase = int(np.bincount(starts % size).argmax())
    return ((np.arange(len(ring)) - phase) % size).astype(np.int64)


def firing_ring_ids(xyz: np.ndarray, ring: np.ndarray, tan_e: np.ndarray, height: np.ndarray
                    ) -> tuple[np.ndarray, float] | None:
    """Ring ids of a column-major scan and the share of points with a geometric ring whose ring the order kept
    (the order's agreement with the geometry), or None when the file is not column-major. ``ring``: the
    geometric ring ids, ascending in elevation (-1 none); ``tan_e``, ``height``: their cones. Fixed columns
    give the column position as the id (every point gets one); otherwise the Viterbi path gives ids in the
    geometric numbering (-1 where the geometry gave none)."""
    from ..kernels import firing_path

    direction = column_major(ring)
    if not direction:
        return None
    k = len(tan_e)
    ok = ring >= 0
    pos = fixed_columns(ring, direction, k)
    if pos is not None:
        table = np.zeros((int(pos.max()) + 1, k), np.int64)
        np.add.at(table, (pos[ok], ring[ok]), 1)
        agree = float(table.max(axis=1).sum()) / max(int(ok.sum()), 1)
        if agree >= 0.8:
            return pos, agree
    p = np.asarray(xyz)
    rho = np.hypot(p[ok, 0].astype(np.float64), p[ok, 1].astype(np.float64))
    path = firing_path(rho, p[ok, 2].astype(np.float64), ring[ok].astype(np.int32),
                       np.ascontiguousarray(tan_e, np.float64), np.ascontiguousarray(height, np.float64),
                       direction, np.radians(COLUMN_PENALTY_DEG), np.radians(MISS_CAP_DEG), BAND)
    out = np.full(len(ring), -1, np.int64)
    out[ok] = path
    return out, float(np.mean(path == ring[ok]))
