"""Training samples: the checks, resizing, augmentation and epoch order both training tasks share.

A sample is a ``(scan (M, 3), gt (N, 3))`` pair of float numpy arrays (the store's ``sample`` stage gives
scan (18000, 3) and gt (180000, 3)). LiDiff's augmentations (reference.md §2.5) move gt and scan together:
yaw U[0, 2π), small rotations clip(σ·N(0, 1), ±clip) rad about x, y, z (R = Rz·Ry·Rx), a scale U[low, high],
y flipped with probability ``flip_prob``; the settings come from the task's config (:mod:`lidpm_model.configs`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from .errors import TrainingDataError


def _rotation_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def augment(points: np.ndarray, rng: np.random.Generator, cfg) -> np.ndarray:
    """LiDiff's training augmentation of one cloud (apply to gt and scan stacked, so they move together);
    ``cfg`` has ``perturb_sigma``, ``perturb_clip``, ``scale_low``, ``scale_high`` and ``flip_prob``."""
    pc = points.astype(np.float64)
    pc = pc @ _rotation_z(rng.uniform() * 2 * np.pi)
    ax, ay, az = np.clip(cfg.perturb_sigma * rng.standard_normal(3), -cfg.perturb_clip, cfg.perturb_clip)
    rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    pc = pc @ (_rotation_z(az) @ ry @ rx)
    pc = pc * rng.uniform(cfg.scale_low, cfg.scale_high)
    if rng.random() < cfg.flip_prob:
        pc[:, 1] = -pc[:, 1]
    return pc.astype(np.float32)


def resize(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Exactly ``n`` points: a random subset without replacement, or random tiling (LiDiff's GT sampling)."""
    m = len(points)
    if m == n:
        return points
    if m > n:
        return points[np.sort(rng.choice(m, size=n, replace=False))]
    perm = rng.permutation(m)
    reps = int(math.ceil(n / m))
    return points[np.tile(perm, reps)[:n]]


def check_sample(i: int, sample) -> tuple[np.ndarray, np.ndarray]:
    """(scan, gt) of sample ``i`` as arrays; :class:`TrainingDataError` unless both are non-empty finite float
    (N, 3) arrays."""
    try:
        scan, gt = sample
    except (TypeError, ValueError):
        raise TrainingDataError(f"sample {i}: expected a (scan, gt) pair") from None
    out = []
    for name, a in (("scan", scan), ("gt", gt)):
        a = np.asarray(a)
        if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0 or not np.issubdtype(a.dtype, np.floating):
            raise TrainingDataError(f"sample {i}: {name} must be a non-empty float (N, 3) array, "
                                    f"got {a.dtype} {a.shape}")
        if not np.isfinite(a).all():
            raise TrainingDataError(f"sample {i}: {name} has NaN or infinite coordinates")
        out.append(a)
    return out[0], out[1]


def augment_pair(scan: np.ndarray, gt: np.ndarray, rng: np.random.Generator, cfg) -> tuple[np.ndarray, np.ndarray]:
    """(scan, gt) augmented jointly (one draw for both) when ``cfg.augment``; unchanged otherwise."""
    if not cfg.augment:
        return scan, gt
    both = augment(np.concatenate([gt, scan]), rng, cfg)
    return both[len(gt):], both[: len(gt)]


def epoch_order(seed: int, epoch: int, n: int) -> np.ndarray:
    """Sample order of ``epoch`` (a pure function of seed and epoch, so resuming needs no saved order)."""
    return np.random.default_rng([seed, epoch, 7]).permutation(n)


def as_sequence(samples) -> Sequence:
    """``samples`` as something with ``len`` and indexing (an iterable is read into a list)."""
    if isinstance(samples, Sequence) or (hasattr(samples, "__len__") and hasattr(samples, "__getitem__")):
        return samples
    if isinstance(samples, Iterable):
        return list(samples)
    raise TrainingDataError(f"training samples must be a sequence of (scan, gt) pairs, got {type(samples).__name__}")
