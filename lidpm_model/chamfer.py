"""Chamfer distance as a training loss (LiDiff's refinement loss, ``pytorch3d.loss.chamfer_distance``).

For clouds ``a [P, 3]`` and ``b [Q, 3]``: ``mean_p min_q |a_p - b_q|² + mean_q min_p |b_q - a_p|²`` (squared L2,
mean per direction, the two directions summed), averaged over the batch. The nearest neighbours come from a
scipy cKDTree on CPU copies (no gradient through the search); the distances are then recomputed in torch from
the gathered pairs, so the gradient with respect to both clouds is exact (almost everywhere: where a nearest
neighbour is unique).
"""

from __future__ import annotations

import numpy as np
import torch


def nearest_indices(query: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """For each row of ``query [P, 3]`` the index of its nearest row of ``target [Q, 3]`` (Euclidean)."""
    from scipy.spatial import cKDTree

    if query.shape[0] == 0 or target.shape[0] == 0:
        raise ValueError("chamfer distance of an empty cloud")
    t = target.detach().to("cpu", torch.float64).numpy()
    q = query.detach().to("cpu", torch.float64).numpy()
    _, idx = cKDTree(t).query(q, k=1, workers=1)
    return torch.from_numpy(np.asarray(idx, dtype=np.int64)).to(query.device)


def chamfer_pair(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Chamfer distance of two clouds ``[P, 3]``, ``[Q, 3]`` (a scalar tensor; see module doc)."""
    ab = a - b.index_select(0, nearest_indices(a, b))
    ba = b - a.index_select(0, nearest_indices(b, a))
    return (ab * ab).sum(-1).mean() + (ba * ba).sum(-1).mean()


def chamfer_distance(pred, target) -> torch.Tensor:
    """Batch mean of :func:`chamfer_pair` over ``[B, P, 3]``/``[B, Q, 3]`` tensors or lists of clouds."""
    pairs = [chamfer_pair(p, t) for p, t in zip(pred, target, strict=True)]
    if not pairs:
        raise ValueError("chamfer distance of an empty batch")
    return torch.stack(pairs).mean()
