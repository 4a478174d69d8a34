"""The checkpoint file format: plain dicts that load with ``torch.load(path, weights_only=True)``.

Layout (``FORMAT`` / ``VERSION``)::

    {"format": "lidpm-train-checkpoint", "version": 1, ["task": "refine",]
     "config": <TrainConfig / RefineTrainConfig as JSON-able dict>, "net_config": <NetConfig / RefineConfig dict>,
     "model": <state dict>, "optimizer": <Adam state dict>, "scaler": <GradScaler state dict or {}>,
     "step": int, "epoch": int, "world_size": int,
     "rng": [per-rank {"torch": uint8 tensor, "numpy": PCG64 state dict}],
     ["provenance": dict (imported) or str (bundled)]}

``task`` is absent for the diffusion network (:class:`~lidpm_model.network.LiDPMNet`: ``partial_enc.*``,
``model.*``) and ``"refine"`` for the refinement network (``model_refine.*``). Refinement checkpoints written
before the two training loops became one hold only ``numpy`` in ``rng``. ``lidpm-data import-checkpoint``
(:mod:`lidpm_model.upstream`) writes an official Lightning checkpoint's conversion, with ``provenance``
(source file, sha256, upstream hyper-parameters), as a file of this format; bundled checkpoints carry no
optimizer or RNG state and a ``provenance`` note.

Only tensors, dicts, lists, str, int, float, bool and None appear (tuples are stored as lists). Writes go to a
temporary file renamed into place, so a crash never leaves a half-written checkpoint under the final name.
Reading any checkpoint file is :mod:`lidpm_model.checkpoint`'s.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

FORMAT = "lidpm-train-checkpoint"
VERSION = 1
REQUIRED = ("format", "version", "config", "net_config", "model", "step")
TASKS = ("diffusion", "refine")


def plain(obj):
    """``obj`` with tuples turned into lists and every dict (OrderedDict, Lightning's AttributeDict) into a plain
    dict, recursively (dict keys kept)."""
    if isinstance(obj, dict):
        return {k: plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    return obj


def save_checkpoint(path: str | Path, payload: dict) -> Path:
    """Write ``payload`` atomically (temporary file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        torch.save(plain(payload), tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
