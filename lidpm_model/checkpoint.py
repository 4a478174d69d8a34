"""Training checkpoints: plain dicts that load with ``torch.load(path, weights_only=True)``.

Layout (``FORMAT`` / ``VERSION``)::

    {"format": "lidpm-train-checkpoint", "version": 1, ["task": "refine",]
     "config": <TrainConfig as JSON-able dict>, "net_config": <NetConfig dict>,
     "model": <LiDPMNet state dict: partial_enc.*, model.*>, "optimizer": <Adam state dict>,
     "scaler": <GradScaler state dict or {}>, "step": int, "epoch": int, "world_size": int,
     "rng": [per-rank {"torch": uint8 tensor, "numpy": PCG64 state dict}]}

``task`` is absent for the diffusion network and ``"refine"`` for the refinement network
(:mod:`lidpm_model.refine_training`; its ``model`` holds ``model_refine.*`` and ``scaler`` is empty).

An official LiDPM/LiDiff Lightning ``.ckpt`` given to :func:`load_checkpoint` is converted in memory
(:mod:`lidpm_model.upstream`); ``lidpm-data import-checkpoint`` writes the same conversion, with its
``provenance`` entry (source file, sha256, upstream hyper-parameters), as a file of this format.

Only tensors, dicts, lists, str, int, float, bool and None appear (tuples are stored as lists). Writes go to a
temporary file renamed into place, so a crash never leaves a half-written checkpoint under the final name.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from .errors import CheckpointError
from .network import LiDPMNet, NetConfig
from .upstream import import_checkpoint, is_lightning_file

FORMAT = "lidpm-train-checkpoint"
VERSION = 1
REQUIRED = ("format", "version", "config", "net_config", "model", "step")


def plain(obj):
    """``obj`` with tuples turned into lists, recursively (dict keys kept)."""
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


def _load_problem(exc: Exception) -> str:
    """One line for a failed weights-only load. torch's own message advises retrying with
    ``weights_only=False``, which would run whatever code the file holds: never repeated here."""
    import pickle
    import re

    text = str(exc)
    if isinstance(exc, pickle.UnpicklingError) or "Weights only load failed" in text:
        found = re.search(r"(?:Unsupported global: GLOBAL|unsupported GLOBAL|global) ([\w.]+)", text)
        what = f" ({found.group(1)})" if found else ""
        return (f"refused: the file holds Python objects other than tensors and plain containers{what}; lidpm "
                "loads checkpoints with torch's weights-only loader and never runs code from one")
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and "weights_only" not in ln]
    first = lines[0].split(". ")[0].rstrip(".") if lines else type(exc).__name__
    return f"cannot read the checkpoint (truncated or not a lidpm checkpoint?): {first}"


def load_checkpoint(path: str | Path, preset: str | None = None, task: str = "diffusion") -> dict:
    """Read and validate a checkpoint (on CPU). Raises :class:`CheckpointError` for a missing, unreadable or
    truncated file, another format, a checkpoint of another ``task`` (``diffusion`` or ``refine``) or (when
    ``preset`` is given) of another network preset."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "no such checkpoint file")
    if is_lightning_file(path):  # an official LiDPM/LiDiff .ckpt: converted in memory, same checks as the import
        ckpt = import_checkpoint(path).payload
    else:
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises RuntimeError/EOFError/UnpicklingError/... for damaged files
            raise CheckpointError(path, _load_problem(exc)) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(path, f"not a lidpm training checkpoint (expected format {FORMAT!r})")
    missing = [k for k in REQUIRED if k not in ckpt]
    if missing:
        raise CheckpointError(path, f"checkpoint lacks {', '.join(missing)}")
    if ckpt["version"] != VERSION:
        raise CheckpointError(path, f"checkpoint format version {ckpt['version']}, this lidpm reads {VERSION}")
    saved_task = ckpt.get("task", "diffusion")
    if saved_task != task:
        what = {"diffusion": "a diffusion", "refine": "a refinement"}
        raise CheckpointError(path, f"this is {what.get(saved_task, repr(saved_task))} checkpoint, "
                                    f"not {what.get(task, repr(task))} one")
    saved = ckpt["net_config"].get("preset")
    if preset is not None and saved != preset:
        raise CheckpointError(path, f"checkpoint is for network preset {saved!r}, not {preset!r}")
    return ckpt


def net_from_checkpoint(ckpt: dict, path: str | Path | None = None) -> LiDPMNet:
    """A :class:`LiDPMNet` built from the checkpoint's network config with its weights loaded (strict)."""
    try:
        config = NetConfig(**ckpt["net_config"])
    except Exception as exc:
        raise CheckpointError(path, f"bad network config in checkpoint: {exc}") from None
    net = LiDPMNet(config)
    load_weights(net, ckpt["model"], path)
    return net


def load_weights(net: LiDPMNet, state: dict, path: str | Path | None = None) -> None:
    """Load a state dict strictly; shape or key mismatches become one :class:`CheckpointError`."""
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        detail = lines[1] if len(lines) > 1 else lines[0]
        raise CheckpointError(path, f"weights do not fit network preset {net.config.preset!r}: "
                                    f"{detail[:300]}") from None


def load_net(path: str | Path, device: torch.device | str = "cpu", preset: str | None = None) -> LiDPMNet:
    """The trained network of a checkpoint file, in eval mode on ``device``."""
    ckpt = load_checkpoint(path, preset)
    return net_from_checkpoint(ckpt, path).to(device).eval()
