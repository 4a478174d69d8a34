"""Fusing an observed scan with a completion of it: the source a new sensor is resimulated from.

A completion adds to what the sensor saw and never replaces it. :func:`fuse` keeps **every observed point**
(full density, with its labels) and adds the completed points that lie in space the scan did not observe.
A completed point is dropped when

* an observed point lies within ``near_radius`` of it (that surface is already there, measured), or
* it lies in **observed free space**: a ray of the source sensor passed through it and returned farther away, or
* the model is not confident of it (``confident``: :func:`lidpm_data.drive.confidence.confident_mask`, tested on
  the points that pass the first two tests).

The free-space test runs against the source scan's own range image, built from the points themselves
(:func:`scan_range_image`). Its beam pattern (:func:`source_beams`) is a given sensor or the scan's own rings
(:mod:`lidpm_data.drive.rings`: the ring ids, the point order of a file listed ring by ring, or elevation peaks);
the azimuth resolution is the median angular step between neighbouring points of a ring. A completed point
at elevation ``e`` and range ``r``:

* above the top beam or below the bottom one (by more than half the outer beam gap) is unobserved: kept;
* within ``on_beam`` × the beam gap of a beam is tested against that beam alone; between two beams it is
  tested against both (a point between rings is in free space only when the rays above *and* below it went
  past it, so ground and walls between rings are kept);
* is in free space when every tested beam returned, in the point's column and its two neighbours, farther
  than ``r + free_margin + free_margin_per_m · r``. A ray without a return says nothing (no-returns are
  absorbing surfaces and sky alike), so the point is kept.

Before those tests a completed point whose ``snap_k`` nearest observed points (all within ``snap_radius``) lie
on a plane is projected onto that plane (:func:`snap_to_observed`, ``snap``): where the scan measured a surface
around a completed point, the point keeps the model's position along it (the gap it fills between rings) and
the scan's across it. Fewer than half of the tiny model's kept points lie within 0.1 m of the truth, off the
surface's 0.1-0.2 m voxels as often as on them; on four synthetic worlds (two never tuned on) the snapped fused
scene beats the raw scan on IoU 0.2 and 0.1, where without it two of the four lost
(docs/completion-and-resimulation.md).

Labels of added points are the ``completed_labels`` given (the drive's labelled map where it agrees:
:func:`lidpm_data.drive.confidence.vote_labels`), else 0 (unlabelled): never the nearest observed point's, which
is a guess (a car's label on the road behind it). Intensity: the nearest observed point's. Everything here is
a pure function of numpy arrays (``scipy.spatial.cKDTree`` for the neighbour search).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..errors import DataError
from ..sensors import Sensor


class FusionConfig(BaseModel):
    """How a completion is fused with its observed scan (saved beside every fused output)."""

    model_config = ConfigDict(extra="forbid")

    near_radius: float = Field(0.1, ge=0, description="drop completed points this close to an observed one (m)")
    free_margin: float = Field(0.3, ge=0, description="free space starts this far before an observed return (m)")
    free_margin_per_m: float = Field(0.01, ge=0, description="extra free-space margin per metre of range")
    on_beam: float = Field(0.25, gt=0, le=0.5, description="within this fraction of the beam gap a point is "
                                                           "tested against the nearest beam alone")
    min_range: float = Field(1.0, ge=0, description="observed points nearer than this build no range image (m)")
    snap: bool = Field(True, description="project a completed point onto the observed surface around it where that "
                                         "surface is a plane (the model's error across the surface removed)")
    snap_k: int = Field(10, ge=3, description="observed points that make the plane around a completed point")
    snap_radius: float = Field(0.6, gt=0, description="all snap_k of them within this distance (m), else no snap")
    snap_flatness: float = Field(0.05, gt=0, le=1, description="a plane: the neighbours' smallest variance at "
                                                                "most this share of the middle one")


#: :func:`snap_to_observed`: the neighbours of a plane spread at least this share of their largest variance in
#: their second direction (points of one ring, on a line, define no plane).
MIN_SPREAD = 0.05


def snap_to_observed(points: np.ndarray, observed: np.ndarray, cfg: FusionConfig | None = None,
                     tree=None) -> tuple[np.ndarray, np.ndarray]:
    """``points`` (float32 copy) with each one whose ``snap_k`` nearest ``observed`` points all lie within
    ``snap_radius`` and on a plane (smallest eigenvalue of their covariance <= ``snap_flatness`` x the middle
    one, the middle >= :data:`MIN_SPREAD` x the largest) projected onto the plane through their mean along its
    normal; and which points moved. ``tree``: a ``cKDTree`` of ``observed`` the caller already has."""
    from scipy.spatial import cKDTree

    cfg = cfg or FusionConfig()
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    obs = np.asarray(observed, np.float64)[:, :3]
    out = pts.copy()
    moved = np.zeros(len(pts), bool)
    if len(pts) == 0 or len(obs) < cfg.snap_k:
        return out.astype(np.float32), moved
    tree = cKDTree(obs) if tree is None else tree
    dist, idx = tree.query(pts, k=cfg.snap_k, distance_upper_bound=cfg.snap_radius)
    full = np.isfinite(dist).all(axis=1)
    nb = obs[idx[full]]  # (M, k, 3)
    centre = nb.mean(axis=1)
    dev = nb - centre[:, None]
    w, v = np.linalg.eigh(np.einsum("mki,mkj->mij", dev, dev) / cfg.snap_k)  # ascending eigenvalues
    # a plane: thin across (smallest variance) and spread along two directions (not one ring's line of points)
    flat = (w[:, 0] <= cfg.snap_flatness * w[:, 1]) & (w[:, 1] >= MIN_SPREAD * w[:, 2])
    normal = v[:, :, 0]
    p = pts[full]
    projected = p - ((p - centre) * normal).sum(axis=1, keepdims=True) * normal
    out[full] = np.where(flat[:, None], projected, p)
    moved[np.flatnonzero(full)[flat]] = True
    return out.astype(np.float32), moved


@dataclass
class Fused:
    """An observed scan plus the completed points it did not observe (observed points first)."""

    xyz: np.ndarray  # (N + A, 3) float32, the scan's frame
    labels: np.ndarray | None  # (N + A,) uint32 when the scan had labels (added points: given, else 0)
    intensity: np.ndarray | None  # (N + A,) float32 when the scan had intensity (added points: nearest observed)
    observed: np.ndarray  # (N + A,) bool
    stats: dict  # observed, completion, near, free, unconfident, added counts, kept_share

    def __len__(self) -> int:
        return len(self.xyz)


# ----------------------------------------------------------------------------- the source beam pattern
def source_beams(xyz: np.ndarray, ring: np.ndarray | None = None, sensor: Sensor | None = None,
                 min_range: float = 1.0) -> Sensor:
    """The beam pattern of the sensor that recorded ``xyz``: ``sensor`` when given, else the scan's rings
    (:func:`lidpm_data.drive.rings.recover_rings`: the ring ids, the point order, or elevation peaks), each as its
    elevation seen at 20 m."""
    if sensor is not None:
        return sensor
    from .rings import recover_rings

    p = np.asarray(xyz, np.float64)
    if (np.linalg.norm(p, axis=1) > min_range).sum() < 100:
        raise DataError(None, f"{int((np.linalg.norm(p, axis=1) > min_range).sum())} points beyond {min_range} m: "
                              "too few to find the scan's beam pattern")
    return recover_rings(p, ring).beams.as_sensor("scan", heights=False, max_range=1e4)


def _columns(xyz: np.ndarray, n_azimuth: int) -> np.ndarray:
    """Column of each point, as :meth:`Sensor.azimuths_rad` numbers them (from +pi, clockwise)."""
    p = np.asarray(xyz, np.float64)
    az = np.arctan2(p[:, 1], p[:, 0])
    col = np.floor((np.pi - az) * n_azimuth / (2 * np.pi)).astype(np.int64)
    return np.clip(col, 0, n_azimuth - 1)


def scan_range_image(xyz: np.ndarray, beams: Sensor, min_range: float = 1.0) -> np.ndarray:
    """(rows, columns) nearest observed range per cell of ``beams``; ``inf`` where no point landed."""
    p = np.asarray(xyz, np.float64)
    r = np.linalg.norm(p, axis=1)
    rows = beams.nearest_row(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
    ok = (rows >= 0) & (r > min_range)
    img = np.full(beams.n_beams * beams.n_azimuth, np.inf)
    np.minimum.at(img, rows[ok] * beams.n_azimuth + _columns(p[ok], beams.n_azimuth), r[ok])
    return img.reshape(beams.n_beams, beams.n_azimuth)


def free_space_mask(points: np.ndarray, image: np.ndarray, beams: Sensor, cfg: FusionConfig) -> np.ndarray:
    """True for the points that lie in the observed free space of ``image`` (see the module docstring)."""
    p = np.asarray(points, np.float64)
    if len(p) == 0:
        return np.zeros(0, bool)
    r = np.linalg.norm(p, axis=1)
    e = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
    el = beams.elevations_rad()  # descending
    h, w = image.shape
    # the beam just above (row a) and just below (row a + 1) of each point
    below = np.searchsorted(-el, -e, side="left")  # first row whose elevation is <= e
    a = below - 1
    above_gap, below_gap = beams.half_gaps_rad()
    top = el[0] + above_gap[0]
    bottom = el[-1] - below_gap[-1]
    inside = (e <= top) & (e >= bottom)
    ra = np.clip(a, 0, h - 1)
    rb = np.clip(below, 0, h - 1)
    gap = np.where((a >= 0) & (below < h), el[ra] - el[rb], 2 * np.where(a < 0, above_gap[0], below_gap[-1]))
    near_a = (a >= 0) & (el[ra] - e <= cfg.on_beam * gap)
    near_b = (below < h) & (e - el[rb] <= cfg.on_beam * gap)
    use_a = (a >= 0) & ~near_b
    use_b = (below < h) & ~near_a
    col = _columns(p, w)
    reach = r + cfg.free_margin + cfg.free_margin_per_m * r

    def ref(row: np.ndarray) -> np.ndarray:  # nearest return over the column and its two neighbours
        return np.minimum(np.minimum(image[row, (col - 1) % w], image[row, col]), image[row, (col + 1) % w])

    ref_a, ref_b = ref(ra), ref(rb)
    free_a = np.where(use_a, ref_a > reach, True)
    free_b = np.where(use_b, ref_b > reach, True)
    seen = np.where(use_a, np.isfinite(ref_a), True) & np.where(use_b, np.isfinite(ref_b), True)
    return inside & (use_a | use_b) & free_a & free_b & seen


# ----------------------------------------------------------------------------- the fusion
def fuse(
    observed: np.ndarray,
    completion: np.ndarray,
    cfg: FusionConfig | None = None,
    *,
    labels: np.ndarray | None = None,
    intensity: np.ndarray | None = None,
    ring: np.ndarray | None = None,
    sensor: Sensor | None = None,
    confident: np.ndarray | None = None,
    completed_labels: np.ndarray | None = None,
) -> Fused:
    """The observed scan (all points) plus the completed points it did not observe; both in the scan frame
    (origin = the source sensor). ``ring``/``sensor`` tell the source beam pattern (else found from the points).
    ``confident``: per completed point, whether the model is confident of it (None: every point);
    ``completed_labels``: per completed point, its label (None: 0 for every added point)."""
    from scipy.spatial import cKDTree

    cfg = cfg or FusionConfig()
    obs = np.asarray(observed, np.float32)[:, :3]
    comp = np.asarray(completion, np.float32).reshape(-1, 3)
    for name, arr in (("labels", labels), ("intensity", intensity), ("ring ids", ring)):
        if arr is not None and len(arr) != len(obs):
            raise DataError(None, f"{len(arr)} {name} for {len(obs)} observed points")
    for name, arr in (("confidence flags", confident), ("completed labels", completed_labels)):
        if arr is not None and len(arr) != len(comp):
            raise DataError(None, f"{len(arr)} {name} for {len(comp)} completed points")
    if len(obs) == 0:
        raise DataError(None, "the observed scan is empty: nothing to fuse with")
    tree = cKDTree(obs) if len(comp) else None  # one tree for the snap and the near test
    snapped = np.zeros(len(comp), bool)
    if cfg.snap:
        comp, snapped = snap_to_observed(comp, obs, cfg, tree=tree)
    dist, nearest = tree.query(comp, k=1) if len(comp) else (np.zeros(0), np.zeros(0, np.int64))
    near = dist <= cfg.near_radius
    beams = source_beams(obs, ring, sensor, cfg.min_range)
    free = free_space_mask(comp, scan_range_image(obs, beams, cfg.min_range), beams, cfg) & ~near
    candidate = ~near & ~free
    add = candidate if confident is None else candidate & np.asarray(confident, bool)
    xyz = np.concatenate([obs, comp[add]])
    added_labels = (np.zeros(int(add.sum()), np.uint32) if completed_labels is None
                    else np.asarray(completed_labels, np.uint32)[add])
    lab = None if labels is None else np.concatenate([np.asarray(labels, np.uint32), added_labels])
    inten = None if intensity is None else np.concatenate([np.asarray(intensity, np.float32),
                                                           np.asarray(intensity, np.float32)[nearest[add]]])
    flag = np.concatenate([np.ones(len(obs), bool), np.zeros(int(add.sum()), bool)])
    n_cand, n_add = int(candidate.sum()), int(add.sum())
    stats = {"observed": len(obs), "completion": len(comp), "near": int(near.sum()), "free": int(free.sum()),
             "unconfident": n_cand - n_add, "added": n_add, "kept_share": round(n_add / n_cand, 4) if n_cand else 1.0,
             "labelled": int((added_labels != 0).sum()), "snapped": int(snapped[add].sum()),
             "source_beams": beams.n_beams,
             "source_columns": beams.n_azimuth}
    return Fused(xyz, lab, inten, flag, stats)
