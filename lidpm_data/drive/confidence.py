"""Which completed points to trust, and which label a completed point gets.

A completion of a scan adds points the scan did not measure; many of them are wrong (the bundled tiny model puts
only about a quarter of them within 0.1 m of the true surface). :func:`confident_mask` keeps a completed point
only where the model is **confident**, when

* it lies within ``surface_radius`` of an observed point: it continues a surface the scan measured (the space
  between two rings of a wall or of the road), or
* at least ``min_agree`` of the other completions of the same scan (samples drawn with other seeds) have a
  point within ``agree_radius`` of it: the model puts that surface there whatever its noise.

A completed point that fails both is left out of the fused scene and of the sequence scene. With one sample
(``samples = 1``) only the first test applies. ``keep = "all"`` keeps every completed point (the fusion's own
near / free-space tests still apply).

The defaults were chosen on the demo world (``lidpm-data demo``, synthetic world seed 0) against its ground
truth with ``evaluate``'s metrics, and checked on a second world (seed 5) that was not looked at while choosing.
On two more worlds (41, 43) the kept points lost IoU 0.1 to the raw scan until the fusion projected them onto
the observed surface around them (:func:`lidpm_data.drive.fusion.snap_to_observed`): see
docs/completion-and-resimulation.md.

Labels (:func:`vote_labels`): a completed point takes the label of the drive's labelled map where the map
agrees around it: the ``k`` nearest map points within ``radius`` vote, and the winning label needs at least
``min_agreement`` of the ``k`` votes (a missing neighbour is a vote for no label). Anything less is written as
0 (unlabelled), never guessed from the nearest observed point. Pure functions of numpy arrays
(``scipy.spatial.cKDTree`` for the neighbour search).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

UNLABELLED = 0


class ConfidenceConfig(BaseModel):
    """Which completed points enter the fused scene and the sequence scene (saved with every completion run)."""

    model_config = ConfigDict(extra="forbid")

    keep: Literal["confident", "all"] = Field("confident", description="confident: only the completed points that "
                                                                       "pass the rule; all: every completed point")
    samples: int = Field(2, ge=1, le=8, description="completions per scan (seeds seed, seed + 1, ...) whose "
                                                    "agreement is tested; 1 = the surface test alone")
    surface_radius: float = Field(0.14, ge=0, description="a completed point this close to an observed point is "
                                                          "confident (m)")
    agree_radius: float = Field(0.03, ge=0, description="another sample agrees when it has a point this close (m)")
    min_agree: int = Field(1, ge=1, description="other samples that must agree")


class LabelConfig(BaseModel):
    """How completed points are labelled from the drive's labelled map (saved with every completion run)."""

    model_config = ConfigDict(extra="forbid")

    k: int = Field(8, ge=1, le=64, description="nearest map points that vote")
    radius: float = Field(0.5, gt=0, description="only map points this close vote (m)")
    min_agreement: float = Field(0.75, gt=0, le=1, description="share of the k votes the winning label needs; "
                                                               "below it the point is unlabelled (0)")


def nearest_distance(points: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Distance from each point to its nearest reference point (``inf`` without reference points)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, np.float64).reshape(-1, 3)
    ref = np.asarray(reference, np.float64).reshape(-1, 3)
    if len(pts) == 0 or len(ref) == 0:
        return np.full(len(pts), np.inf)
    return cKDTree(ref).query(pts, k=1)[0]


def agreement_count(points: np.ndarray, others: Sequence[np.ndarray], radius: float) -> np.ndarray:
    """How many of the clouds ``others`` have a point within ``radius`` of each point."""
    count = np.zeros(len(np.asarray(points).reshape(-1, 3)), np.int64)
    for other in others:
        count += nearest_distance(points, other) <= radius
    return count


def confident_mask(points: np.ndarray, observed: np.ndarray, others: Sequence[np.ndarray] = (),
                   cfg: ConfidenceConfig | None = None) -> np.ndarray:
    """True for the completed ``points`` the rule trusts (module docstring); ``others``: the scan's other
    completions (other seeds, same frame). ``keep = "all"``: every point."""
    cfg = cfg or ConfidenceConfig()
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if cfg.keep == "all":
        return np.ones(len(pts), bool)
    ok = nearest_distance(pts, observed) <= cfg.surface_radius
    if len(others):
        ok |= agreement_count(pts, others, cfg.agree_radius) >= cfg.min_agree
    return ok


def vote_labels(points: np.ndarray, map_points: np.ndarray, map_labels: np.ndarray,
                cfg: LabelConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(labels uint32, confidence float32) of ``points`` from the labelled map (same frame): the winning label
    among the ``k`` nearest map points within ``radius``, and its share of the ``k`` votes; a point whose
    confidence is below ``min_agreement`` gets :data:`UNLABELLED`."""
    from scipy.spatial import cKDTree

    cfg = cfg or LabelConfig()
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    ref = np.asarray(map_points, np.float64).reshape(-1, 3)
    lab = np.asarray(map_labels).astype(np.int64)
    if len(lab) != len(ref):
        raise ValueError(f"{len(lab)} map labels for {len(ref)} map points")
    if len(pts) == 0 or len(ref) == 0:
        return np.zeros(len(pts), np.uint32), np.zeros(len(pts), np.float32)
    k = min(cfg.k, len(ref))
    dist, idx = cKDTree(ref).query(pts, k=k, distance_upper_bound=cfg.radius)
    dist, idx = dist.reshape(len(pts), k), idx.reshape(len(pts), k)
    valid = np.isfinite(dist)
    votes = np.where(valid, lab[np.minimum(idx, len(ref) - 1)], -1)  # -1: no neighbour, votes for nothing
    counts = np.zeros((len(pts), k), np.int64)
    for j in range(k):
        counts[:, j] = ((votes == votes[:, j:j + 1]) & valid).sum(axis=1)
    best = counts.argmax(axis=1)
    rows = np.arange(len(pts))
    winner = votes[rows, best]
    confidence = (counts[rows, best] / cfg.k).astype(np.float32)
    sure = valid[rows, best] & (confidence >= cfg.min_agreement)
    labels = np.where(sure, winner, UNLABELLED).astype(np.uint32)
    return labels, np.where(valid[rows, best], confidence, 0).astype(np.float32)
