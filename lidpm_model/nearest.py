"""Nearest condition voxel of every voxel, per sample (LiDPM's ``match_part_to_full`` without pykeops).

Distances are squared Euclidean on integer stride-1 voxel coordinates, and only voxels of the same sample are
candidates (upstream separates samples by scaling the batch column). On CPU a scipy cKDTree per sample; on
other devices exact brute force in chunks (float32 differences of integers, exact below 2^24). Ties may
resolve to different (equally near) voxels in the two paths.
"""

from __future__ import annotations

import numpy as np
import torch

CHUNK_ELEMENTS = 1 << 24  # distance entries per brute-force chunk


def nearest_rows(query: torch.Tensor, target: torch.Tensor, batch_size: int) -> torch.Tensor:
    """For each row of ``query`` ``[N, 4]`` (batch, x, y, z) the row of ``target`` ``[M, 4]`` nearest to it
    within the same sample. Every sample present in ``query`` needs a target voxel."""
    if query.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=query.device)
    counts_t = torch.bincount(target[:, 0], minlength=batch_size)
    counts_q = torch.bincount(query[:, 0], minlength=batch_size)
    if bool(((counts_q > 0) & (counts_t == 0)).any()):
        raise ValueError("a sample has voxels but no condition voxel to match")
    if query.device.type == "cpu":
        return _kdtree(query, target, batch_size)
    return _brute_force(query, target, batch_size)


def _sample_slices(batch: torch.Tensor, batch_size: int) -> list[tuple[int, int]]:
    """Row ranges of each sample in rows sorted by batch (as every coordinate set here is)."""
    counts = torch.bincount(batch, minlength=batch_size).tolist()
    starts = np.concatenate([[0], np.cumsum(counts)]).tolist()
    return [(int(starts[b]), int(starts[b + 1])) for b in range(batch_size)]


def _check_sorted(batch: torch.Tensor) -> None:
    if batch.numel() > 1 and bool((batch[1:] < batch[:-1]).any()):
        raise ValueError("coordinates must be sorted by batch index")


def _kdtree(query: torch.Tensor, target: torch.Tensor, batch_size: int) -> torch.Tensor:
    from scipy.spatial import cKDTree

    _check_sorted(query[:, 0])
    _check_sorted(target[:, 0])
    q = query[:, 1:].numpy()
    t = target[:, 1:].numpy()
    out = np.empty(len(q), dtype=np.int64)
    for (q0, q1), (t0, t1) in zip(_sample_slices(query[:, 0], batch_size), _sample_slices(target[:, 0], batch_size),
                                  strict=True):
        if q1 == q0:
            continue
        _, idx = cKDTree(t[t0:t1]).query(q[q0:q1], k=1, workers=-1)
        out[q0:q1] = idx + t0
    return torch.from_numpy(out)


def _brute_force(query: torch.Tensor, target: torch.Tensor, batch_size: int) -> torch.Tensor:
    _check_sorted(query[:, 0])
    _check_sorted(target[:, 0])
    out = torch.empty(query.shape[0], dtype=torch.long, device=query.device)
    qf = query[:, 1:].float()
    tf = target[:, 1:].float()
    for (q0, q1), (t0, t1) in zip(_sample_slices(query[:, 0], batch_size), _sample_slices(target[:, 0], batch_size),
                                  strict=True):
        if q1 == q0:
            continue
        tb = tf[t0:t1]
        step = max(1, CHUNK_ELEMENTS // max(1, tb.shape[0]))
        for s in range(q0, q1, step):
            e = min(q1, s + step)
            d = ((qf[s:e, None, :] - tb[None, :, :]) ** 2).sum(-1)
            out[s:e] = d.argmin(dim=1) + t0
    return out
