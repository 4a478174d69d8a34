"""Sweep distortion: a spinning lidar measures its scan over one turn while the car moves.

Every point is measured in the sensor frame *at its own time*. A scan's pose is the sensor pose at the scan's
reference time, the middle of the sweep. Per-point times come from the azimuth (:func:`sweep_times`), as the
fraction of the turn since the sweep began, under a :class:`Sweep` convention. The default reads it from the
file: a scan listed ring by ring in the order it was measured (KITTI .bin/.pcd, the synthetic scanner) begins
where its first point is and turns the way its points turn; a real KITTI drive is cut in front of the car at
a slightly different azimuth every scan, so a fixed convention (KISS-ICP's for KITTI: behind the car,
clockwise, :meth:`Sweep.kitti`) misplaces the seam. Between the reference times of consecutive scans the
sensor moves at constant velocity (:func:`scan_motion`: the relative pose to the next scan, one sweep long).

* :func:`deskew` moves each point to where it is in the frame of the reference time (what a map needs);
* :func:`reskew` is its inverse: a point of the reference frame to the sensor frame at the time the sweep
  passes its azimuth (what a resimulated scan of a moving sensor needs, and what a scan's range image is
  indexed by); it needs a resolved convention (the source scan's, :meth:`Sweep.resolved`).

Rotations are interpolated on SO(3) (axis-angle), translations linearly (exact for constant velocity along a
straight line; within millimetres for a car's yaw rate over one sweep).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class Sweep(BaseModel):
    """When each azimuth is measured within a sweep (saved with every map built from deskewed scans)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    direction: Literal["cw", "ccw", "file"] = Field(
        "file", description="turning direction seen from above; 'file': the direction the points turn in, in the "
                            "file's order (a scan listed ring by ring in the order it was measured)")
    start_deg: float | None = Field(
        None, description="azimuth (deg, x forward, y left) where the sweep begins; None: the azimuth of the "
                          "scan's first point (a scan cut where the sensor was when the sweep began)")
    reference: float = Field(0.5, ge=0, le=1, description="fraction of the sweep at the scan's pose time")

    @staticmethod
    def kitti() -> Sweep:
        """KISS-ICP's reading of KITTI: starts behind the car, clockwise (for files not in sensor order)."""
        return Sweep(direction="cw", start_deg=180.0)

    @property
    def is_resolved(self) -> bool:
        return self.direction != "file" and self.start_deg is not None

    def resolved(self, xyz: np.ndarray) -> Sweep:
        """A fixed convention for the scan ``xyz`` (whole, in file order): the direction its points turn in,
        and the start where its rings begin (the median azimuth of the ring starts, for a file in ring order;
        the first point's azimuth otherwise). Used to place points of other scans in this scan's sweep."""
        if self.is_resolved:
            return self
        from .rings import ordered_ring_ids, turns_from_order

        p = np.asarray(xyz)
        az = np.arctan2(p[:, 1].astype(np.float64), p[:, 0].astype(np.float64))
        turned = turns_from_order(p)
        sign = 1.0 if turned is None else turned[1]
        direction = self.direction if self.direction != "file" else ("ccw" if sign > 0 else "cw")
        start = self.start_deg
        if start is None:
            ordered = ordered_ring_ids(p)
            ring = None if ordered is None else ordered[0]
            if ring is not None:
                first = np.flatnonzero(np.diff(ring, prepend=-1) != 0)
                start = float(np.degrees(_circular_median(az[first])))
            else:
                start = float(np.degrees(az[0])) if len(az) else 180.0
        return Sweep(direction=direction, start_deg=start, reference=self.reference)

    @staticmethod
    def from_times(xyz: np.ndarray, times: np.ndarray) -> Sweep:
        """The convention of a scan whose points carry their times (in sweeps since the scan's pose time): the
        direction the azimuth turns in with time, the sweep's start at the azimuth of its earliest points, the
        pose time's fraction of the sweep as the reference."""
        p = np.asarray(xyz)
        t = np.asarray(times, np.float64)
        az = np.arctan2(p[:, 1].astype(np.float64), p[:, 0].astype(np.float64))
        order = np.argsort(t, kind="stable")
        step = np.angle(np.exp(1j * np.diff(az[order])))  # wrapped steps between time-ordered points
        direction = "ccw" if float(np.sum(step)) >= 0 else "cw"
        first = order[: max(1, len(order) // 200)]
        start = float(np.degrees(_circular_median(az[first]))) if len(az) else 180.0
        span = float(t.max() - t.min()) if len(t) else 1.0
        reference = float(np.clip(-t.min() / span, 0.0, 1.0)) if span > 0 else 0.5
        return Sweep(direction=direction, start_deg=start, reference=reference)


def _circular_median(angles: np.ndarray) -> float:
    """Median of angles (radians) around their circular mean."""
    mean = float(np.arctan2(np.sin(angles).mean(), np.cos(angles).mean()))
    return mean + float(np.median(np.angle(np.exp(1j * (angles - mean)))))


def sweep_times(xyz: np.ndarray, sweep: Sweep | None = None) -> np.ndarray:
    """Per point, the time since the scan's reference time, in sweeps (``-reference`` at the sweep's start).

    With the convention read from the file (the default), pass the whole scan in file order: a scan listed
    ring by ring gets, per point, the fraction of its ring's turn since the ring began (the seam where the
    scan was cut differs by a few degrees between rings); any other order gets the azimuth since the first
    point, in the direction the points turn. A fixed convention uses the azimuth alone."""
    p = np.asarray(xyz)
    sweep = sweep or Sweep()
    if sweep.direction == "file" and sweep.start_deg is None:
        from .rings import ordered_ring_ids, turns_from_order

        turned = turns_from_order(p)
        ordered = ordered_ring_ids(p)
        if turned is not None and ordered is not None:
            ring = ordered[0]
            phase = turned[0] - ring  # the turn since the first point, within the point's ring
            first = np.flatnonzero(np.diff(ring, prepend=-1) != 0)
            start = float(np.percentile(phase[first], 10))  # where the sweep began (most rings start there)
            return np.clip(phase - start, 0.0, 1.0) - sweep.reference
    sweep = sweep.resolved(p)
    az = np.arctan2(p[:, 1].astype(np.float64), p[:, 0].astype(np.float64))
    turned = np.deg2rad(sweep.start_deg) - az if sweep.direction == "cw" else az - np.deg2rad(sweep.start_deg)
    return np.mod(turned, 2 * np.pi) / (2 * np.pi) - sweep.reference


def _log_rotation(r: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos))
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle < 1e-9:
        return axis / 2.0
    return axis * (angle / (2.0 * np.sin(angle)))


def _rotation(rotvec: np.ndarray) -> np.ndarray:
    return _rotate(np.eye(3), np.asarray(rotvec, np.float64), np.ones(3)).T


def scan_motion(poses: np.ndarray, i: int, stamps: np.ndarray | None = None, sweep: float | None = None,
                ) -> np.ndarray:
    """The sensor's motion over one sweep around scan ``i`` (4 x 4, in scan ``i``'s frame): the mean of the
    motion from the previous scan and the motion to the next one (both expressed in scan ``i``'s frame), or the
    one of them a scan at either end of the drive has (identity for a single scan). With the scans' ``stamps``
    (seconds) and the ``sweep``'s duration, each neighbour's motion is scaled to one sweep at the mean velocity
    between the two (scans of a drive that are not consecutive); without them, neighbouring scans are a sweep
    apart."""
    poses = np.asarray(poses, np.float64)
    n = len(poses)
    if n < 2:
        return np.eye(4)

    def one_sweep(motion: np.ndarray, a: int, b: int) -> np.ndarray:
        if stamps is None or not sweep:
            return motion
        dt = float(stamps[b]) - float(stamps[a])
        return _fraction(motion, sweep / dt) if dt > 0 else motion

    ahead = one_sweep(np.linalg.inv(poses[i]) @ poses[i + 1], i, i + 1) if i + 1 < n else None
    behind = one_sweep(np.linalg.inv(poses[i - 1]) @ poses[i], i - 1, i) if i > 0 else None
    if ahead is None or behind is None:
        return ahead if ahead is not None else behind
    back_r = behind[:3, :3].T  # from the previous scan's frame into this one's
    rotvec = (_log_rotation(ahead[:3, :3]) + back_r @ _log_rotation(behind[:3, :3])) / 2.0
    out = np.eye(4)
    out[:3, :3] = _rotation(rotvec)
    out[:3, 3] = (ahead[:3, 3] + back_r @ behind[:3, 3]) / 2.0
    return out


def _fraction(motion: np.ndarray, k: float) -> np.ndarray:
    """The fraction ``k`` of a motion at constant velocity: ``k`` times its rotation vector and translation."""
    out = np.eye(4)
    out[:3, :3] = _rotation(k * _log_rotation(motion[:3, :3]))
    out[:3, 3] = k * motion[:3, 3]
    return out


def _rotate(points: np.ndarray, rotvec: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Rotate each point by ``s_i * rotvec`` (Rodrigues, per point)."""
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return points.copy()
    k = rotvec / angle
    th = s * angle
    c, sn = np.cos(th)[:, None], np.sin(th)[:, None]
    kxp = np.cross(k[None], points)
    kdp = (points @ k)[:, None]
    return points * c + kxp * sn + k[None] * kdp * (1.0 - c)


def _pose_apply(points: np.ndarray, motion: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``T(s) @ p`` for the per-point fraction ``s`` of ``motion`` (T(0) = I, T(1) = motion)."""
    rot = _rotate(points, _log_rotation(motion[:3, :3]), s)
    return rot + s[:, None] * motion[:3, 3][None]


def _pose_apply_inverse(points: np.ndarray, motion: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``T(s)^-1 @ p``."""
    shifted = points - s[:, None] * motion[:3, 3][None]
    return _rotate(shifted, -_log_rotation(motion[:3, :3]), s)


def deskew(xyz: np.ndarray, motion: np.ndarray, times: np.ndarray | None = None,
           sweep: Sweep | None = None) -> np.ndarray:
    """Points measured over a sweep (each in the sensor frame at its own time) to the frame of the scan's
    reference time; ``times`` in sweeps since that time (default: from the azimuth, :func:`sweep_times`).
    float64 (N, 3)."""
    p = np.asarray(xyz)[:, :3].astype(np.float64)
    s = sweep_times(p, sweep) if times is None else np.asarray(times, np.float64)
    return _pose_apply(p, np.asarray(motion, np.float64), s)


#: Below this motion over one sweep (metres, degrees) a scan's sweep cannot be told from an instant, and
#: deskewing it changes nothing that matters.
SWEEP_MIN_MOTION = (0.05, 0.2)


def _moves(motion: np.ndarray) -> bool:
    angle = float(np.degrees(np.linalg.norm(_log_rotation(motion[:3, :3]))))
    return float(np.linalg.norm(motion[:3, 3])) >= SWEEP_MIN_MOTION[0] or angle >= SWEEP_MIN_MOTION[1]


def plane_residual(reference: np.ndarray, points: np.ndarray, k: int = 10, near: float = 0.5,
                   clip: float = 0.3) -> float:
    """Mean distance (clipped at ``clip``) of ``points`` to the planes through their ``k`` nearest
    ``reference`` points, over the points whose nearest reference point is within ``near`` (metres)."""
    from scipy.spatial import cKDTree

    dist, nb = cKDTree(reference).query(points, k=min(k, len(reference)))
    ok = dist[:, 0] < near
    if not ok.any():
        return float("nan")
    pts = reference[nb[ok]]
    centre = pts.mean(axis=1)
    cov = np.einsum("lki,lkj->lij", pts - centre[:, None], pts - centre[:, None])
    normal = np.linalg.eigh(cov)[1][:, :, 0]  # the smallest eigenvalue's vector: the plane's normal
    return float(np.minimum(np.abs(np.einsum("li,li->l", points[ok] - centre, normal)), clip).mean())


def pair_says_swept(scan_a: np.ndarray, scan_b: np.ndarray, pose_a: np.ndarray, pose_b: np.ndarray,
                    motion_a: np.ndarray, motion_b: np.ndarray, sweep: Sweep | None = None,
                    ranges: tuple[float, float] = (3.0, 40.0)) -> bool | None:
    """Whether two scans of a drive (a few scans apart, placed by their poses) were measured over a moving sweep,
    judged from the scans themselves: a surface seen at another azimuth in each was measured at another time of
    each sweep, so under the wrong reading (deskewing instantaneous scans, or not deskewing swept ones) the two
    place it apart; they agree better under the right one. True when the scans, deskewed, lie closer to each
    other's surfaces (:func:`plane_residual`) than as given; None when the sensor hardly moves
    (:data:`SWEEP_MIN_MOTION`). Measured on synthetic drives: the right reading agrees 1.3-1.7 times better
    (4 cm against 2.5-3 cm at 10 m/s). A single scan's seam (its first and last columns, a sweep apart) tells
    only where a surface faces the motion there; behind a car driving down a street that is mostly road."""
    if not (_moves(motion_a) or _moves(motion_b)):
        return None

    def placed(xyz, pose, motion, fixed: bool) -> np.ndarray:
        q = np.asarray(xyz)[:, :3].astype(np.float64)
        if fixed:  # the times from the whole scan in file order
            q = _pose_apply(q, np.asarray(motion, np.float64), sweep_times(q, sweep))
        r = np.linalg.norm(np.asarray(xyz)[:, :3], axis=1)
        q = q[(r > ranges[0]) & (r < ranges[1])]
        return q @ pose[:3, :3].T + pose[:3, 3]

    res = {fixed: plane_residual(placed(scan_a, pose_a, motion_a, fixed), placed(scan_b, pose_b, motion_b, fixed))
           for fixed in (False, True)}
    if not all(np.isfinite(v) for v in res.values()):
        return None
    return bool(res[True] < res[False])


def reskew(xyz: np.ndarray, motion: np.ndarray, sweep: Sweep | None = None, iterations: int = 2) -> np.ndarray:
    """Inverse of :func:`deskew`: points of the reference frame to the sensor frame at the time the sweep
    passes each of them (the time is found from the azimuth, refined ``iterations`` times; exact to micrometres
    beyond a few metres, ambiguous for points nearer than the sensor moves in one sweep). float64 (N, 3)."""
    if sweep is None or sweep.direction == "file" or sweep.start_deg is None:
        raise ValueError("reskew needs the source scan's resolved sweep (Sweep.resolved of its points)")
    p = np.asarray(xyz)[:, :3].astype(np.float64)
    motion = np.asarray(motion, np.float64)
    out = p
    for _ in range(max(1, iterations)):
        out = _pose_apply_inverse(p, motion, sweep_times(out, sweep))
    return out
