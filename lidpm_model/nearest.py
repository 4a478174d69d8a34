"""Nearest condition voxel of every voxel, per sample (LiDPM's ``match_part_to_full`` without pykeops).

Distances are squared Euclidean on integer stride-1 voxel coordinates, and only voxels of the same sample are
candidates (upstream separates samples by scaling the batch column).

**Ties.** Coordinates are integers, so a voxel often has two or more equally near condition voxels (9-48 % of
the voxels per stage on a real scan), and which one wins changes the output a lot. The rule here is exact and
the same on every device: among the equally near condition voxels the one with the lowest *priority* wins.
The priority of condition row ``j`` is ``order[j]`` when the caller gives ``order``, else ``j`` itself (the
condition rows of this package are sorted by (batch, x, y, z), so the default is "lowest (x, y, z)").

Upstream calls pykeops ``argKmin(1)`` on the stride-16 encoder output in MinkowskiEngine's internal row order
(the order of its coordinate hash map, not lexicographic). What is known about KeOps' tie rule: its k-min
reduction (keopscore ``KMin_ArgKMin_Reduction``, which ``ArgKMin`` derives from) inserts a new j into the
running k best only when its value is *strictly* smaller, so a scan over j in increasing order keeps the lowest
index among equal minima; the GPU schemes that split j into blocks and merge partial results were not
examined, and no run of KeOps itself was compared. The fixtures of ``upstream_checkpoints`` were computed with
that lowest-index rule. To reproduce upstream, pass the priority of MinkowskiEngine's row order as ``order``
(:meth:`lidpm_model.network.ConditionFeatures.with_row_order`); without it nothing here can know that order.

CPU: a scipy cKDTree per sample, queried for the k nearest (k grows until every row's equally near set is
complete), ties resolved exactly on integer distances. Other devices: brute force in chunks (float32
differences of integers, exact while squared distances stay below 2^24, else float64), first minimum in
priority order. Both give the same rows.
"""

from __future__ import annotations

import numpy as np
import torch

CHUNK_ELEMENTS = 1 << 24  # distance entries per brute-force chunk
KD_NEIGHBOURS = 2  # first k of the k-nearest query; rows whose k-th neighbour is still a tie ask again
KD_WORKERS = 1  # threads per KD-tree query: thread start-up costs more than the queries at these sizes


def nearest_rows(query: torch.Tensor, target: torch.Tensor, batch_size: int,
                 order: torch.Tensor | None = None) -> torch.Tensor:
    """For each row of ``query`` ``[N, 4]`` (batch, x, y, z) the row of ``target`` ``[M, 4]`` nearest to it
    within the same sample; ties go to the lowest ``order`` (default: the lowest row index). Every sample
    present in ``query`` needs a target voxel. Rows of both must be sorted by batch."""
    if query.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=query.device)
    if order is not None and order.shape != (target.shape[0],):
        raise ValueError(f"order must have one entry per target row ({target.shape[0]}), got {tuple(order.shape)}")
    counts_t = torch.bincount(target[:, 0], minlength=batch_size)
    counts_q = torch.bincount(query[:, 0], minlength=batch_size)
    if bool(((counts_q > 0) & (counts_t == 0)).any()):
        raise ValueError("a sample has voxels but no condition voxel to match")
    if query.device.type == "cpu":
        return _kdtree(query, target, batch_size, order)
    return _brute_force(query, target, batch_size, order)


def _sample_slices(batch: torch.Tensor, batch_size: int) -> list[tuple[int, int]]:
    """Row ranges of each sample in rows sorted by batch (as every coordinate set here is)."""
    counts = torch.bincount(batch, minlength=batch_size).tolist()
    starts = np.concatenate([[0], np.cumsum(counts)]).tolist()
    return [(int(starts[b]), int(starts[b + 1])) for b in range(batch_size)]


def _check_sorted(batch: torch.Tensor) -> None:
    if batch.numel() > 1 and bool((batch[1:] < batch[:-1]).any()):
        raise ValueError("coordinates must be sorted by batch index")


def _kdtree(query: torch.Tensor, target: torch.Tensor, batch_size: int,
            order: torch.Tensor | None = None) -> torch.Tensor:
    from scipy.spatial import cKDTree

    _check_sorted(query[:, 0])
    _check_sorted(target[:, 0])
    q = query[:, 1:].numpy().astype(np.int64)
    t = target[:, 1:].numpy().astype(np.int64)
    prio = np.arange(len(t), dtype=np.int64) if order is None else order.cpu().numpy().astype(np.int64)
    out = np.empty(len(q), dtype=np.int64)
    for (q0, q1), (t0, t1) in zip(_sample_slices(query[:, 0], batch_size), _sample_slices(target[:, 0], batch_size),
                                  strict=True):
        if q1 == q0:
            continue
        if t1 - t0 == 1:  # one candidate (the null condition of guidance): every voxel matches it
            out[q0:q1] = t0
            continue
        out[q0:q1] = _kdtree_sample(q[q0:q1], t[t0:t1], prio[t0:t1], cKDTree(t[t0:t1])) + t0
    return torch.from_numpy(out)


def _kdtree_sample(q: np.ndarray, t: np.ndarray, prio: np.ndarray, tree) -> np.ndarray:
    """Nearest target of each query row, ties to the lowest ``prio``: ask the tree for the k nearest and
    widen k for the rows whose k-th neighbour is still as near as the first (their tie set may go on)."""
    out = np.empty(len(q), dtype=np.int64)
    todo = np.arange(len(q))
    k = min(KD_NEIGHBOURS, len(t))
    while todo.size:
        _, idx = tree.query(q[todo], k=k, workers=KD_WORKERS)
        idx = idx.reshape(len(todo), k)
        d = ((q[todo, None, :] - t[idx]) ** 2).sum(-1)  # exact int64 squared distances
        dmin = d.min(1, keepdims=True)
        open_rows = (d[:, -1] == dmin[:, 0]) & (k < len(t))
        cand = np.where(d == dmin, prio[idx], np.iinfo(np.int64).max)
        best = idx[np.arange(len(todo)), cand.argmin(1)]
        done = ~open_rows
        out[todo[done]] = best[done]
        todo = todo[open_rows]
        k = min(2 * k, len(t))
    return out


def _brute_force(query: torch.Tensor, target: torch.Tensor, batch_size: int,
                 order: torch.Tensor | None = None) -> torch.Tensor:
    _check_sorted(query[:, 0])
    _check_sorted(target[:, 0])
    out = torch.empty(query.shape[0], dtype=torch.long, device=query.device)
    span = (torch.cat([query[:, 1:], target[:, 1:]]).amax(0) - torch.cat([query[:, 1:], target[:, 1:]]).amin(0))
    exact32 = int((span.double() ** 2).sum()) < 2**24  # float32 holds every squared distance exactly
    qf = query[:, 1:].to(torch.float32 if exact32 else torch.float64)
    tf = target[:, 1:].to(qf.dtype)
    for (q0, q1), (t0, t1) in zip(_sample_slices(query[:, 0], batch_size), _sample_slices(target[:, 0], batch_size),
                                  strict=True):
        if q1 == q0:
            continue
        # candidates in priority order: argmin returns the first minimum, i.e. the lowest priority among ties
        perm = torch.arange(t1 - t0, device=tf.device) if order is None else \
            torch.argsort(order[t0:t1].to(tf.device), stable=True)
        tb = tf[t0:t1][perm]
        step = max(1, CHUNK_ELEMENTS // max(1, tb.shape[0]))
        for s in range(q0, q1, step):
            e = min(q1, s + step)
            d = ((qf[s:e, None, :] - tb[None, :, :]) ** 2).sum(-1)
            out[s:e] = perm[d.argmin(dim=1)] + t0
    return out
