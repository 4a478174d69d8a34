"""Reading checkpoints of every kind the project loads, each file opened once.

* this project's checkpoints (:mod:`lidpm_model.checkpoint_format`: training runs' ``checkpoints/last.pt``,
  ``lidpm-data import-checkpoint`` outputs, the bundled models) load with ``torch.load(weights_only=True)``;
* an official LiDPM/LiDiff Lightning ``.ckpt`` is read with the safe reader of :mod:`lidpm_model.upstream` and
  converted in memory (the same checks as the import, its ``provenance`` with the file's sha256).

:func:`read_checkpoint` opens the file once and does all of it (the Lightning check, the read and the hash) on
that one open file; :func:`load_checkpoint` adds the validation (format, version, task, preset). The networks
are built from a checkpoint's ``net_config`` with strict weight loading (:func:`network_from_checkpoint`).
What a model is (its card) is :mod:`lidpm_model.card`'s; a model loaded once for sampling is
:mod:`lidpm_model.loader`'s.
"""

from __future__ import annotations

import hashlib
import io
import pickle
import re
from pathlib import Path

import torch
from torch import nn

from .checkpoint_format import FORMAT, REQUIRED, VERSION, save_checkpoint
from .errors import CheckpointError
from .network import LiDPMNet, NetConfig
from .refine import RefineConfig, RefineNet
from .upstream import import_checkpoint, is_lightning_file

__all__ = ["FORMAT", "VERSION", "save_checkpoint", "read_checkpoint", "check_checkpoint", "load_checkpoint",
           "network_from_checkpoint", "net_from_checkpoint", "load_weights", "load_net", "load_problem"]

TASK_NAMES = {"diffusion": "a diffusion", "refine": "a refinement", "onepass": "a one-pass completer"}


def load_problem(exc: Exception) -> str:
    """One line for a failed weights-only load. torch's own message advises retrying with
    ``weights_only=False``, which would run whatever code the file holds: never repeated here."""
    text = str(exc)
    if isinstance(exc, pickle.UnpicklingError) or "Weights only load failed" in text:
        found = re.search(r"(?:Unsupported global: GLOBAL|unsupported GLOBAL|global) ([\w.]+)", text)
        what = f" ({found.group(1)})" if found else ""
        return (f"refused: the file holds Python objects other than tensors and plain containers{what}; lidpm "
                "loads checkpoints with torch's weights-only loader and never runs code from one")
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and "weights_only" not in ln]
    first = lines[0].split(". ")[0].rstrip(".") if lines else type(exc).__name__
    return f"cannot read the checkpoint (truncated or not a lidpm checkpoint?): {first}"


def read_checkpoint(path: str | Path) -> object:
    """The payload of a checkpoint file (on CPU), the file opened once: this project's format as stored, an
    official Lightning ``.ckpt`` converted in memory. Raises :class:`CheckpointError` for a missing, unreadable,
    truncated or refused file; what the payload holds is not checked here (see :func:`load_checkpoint`)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "no such checkpoint file")
    key = _file_key(path)
    with open(path, "rb") as file:
        f = io.BytesIO(file.read())
    _DIGESTS[key] = _digest(f.getbuffer())  # what the file holds, known without opening it again
    if is_lightning_file(f):  # an official LiDPM/LiDiff .ckpt: converted in memory, same checks as the import
        return import_checkpoint(path, file=f).payload
    f.seek(0)
    try:
        return torch.load(f, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises RuntimeError/EOFError/UnpicklingError/... for damaged files
        raise CheckpointError(path, load_problem(exc)) from None


#: Content digests of the checkpoint files this process has read, by (path, mtime, size).
_DIGESTS: dict[tuple[str, int, int], str] = {}


def _file_key(path: Path) -> tuple[str, int, int]:
    st = path.stat()
    return str(path.resolve()), st.st_mtime_ns, st.st_size


def _digest(data) -> str:
    return hashlib.blake2b(data, digest_size=16).hexdigest()


def file_digest(path: str | Path) -> str:
    """A content digest of a checkpoint file (blake2b, 16 bytes, hex): what a model is, wherever its file lies.
    A file :func:`read_checkpoint` has read in this process (unchanged since) is not opened again."""
    path = Path(path)
    key = _file_key(path)
    if key not in _DIGESTS:
        with open(path, "rb") as f:
            _DIGESTS[key] = hashlib.file_digest(f, lambda: hashlib.blake2b(digest_size=16)).hexdigest()
    return _DIGESTS[key]


def check_checkpoint(ckpt: object, path: str | Path | None, preset: str | None = None,
                     task: str | tuple[str, ...] = "diffusion") -> dict:
    """``ckpt`` if it is a valid checkpoint of ``task`` (``diffusion``, ``refine`` or ``onepass``; a tuple: any of
    them) and, when given, of network ``preset``; else one :class:`CheckpointError` naming ``path`` and the
    problem."""
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(path, f"not a lidpm training checkpoint (expected format {FORMAT!r})")
    missing = [k for k in REQUIRED if k not in ckpt]
    if missing:
        raise CheckpointError(path, f"checkpoint lacks {', '.join(missing)}")
    if ckpt["version"] != VERSION:
        raise CheckpointError(path, f"checkpoint format version {ckpt['version']}, this lidpm reads {VERSION}")
    saved_task = ckpt.get("task", "diffusion")
    tasks = (task,) if isinstance(task, str) else tuple(task)
    if saved_task not in tasks:
        wanted = " or ".join(TASK_NAMES.get(t, repr(t)) for t in tasks)
        raise CheckpointError(path, f"this is {TASK_NAMES.get(saved_task, repr(saved_task))} checkpoint, "
                                    f"not {wanted} one")
    saved = ckpt["net_config"].get("preset")
    if preset is not None and saved != preset:
        raise CheckpointError(path, f"checkpoint is for network preset {saved!r}, not {preset!r}")
    return ckpt


def load_checkpoint(path: str | Path, preset: str | None = None, task: str | tuple[str, ...] = "diffusion") -> dict:
    """Read (:func:`read_checkpoint`) and validate (:func:`check_checkpoint`) a checkpoint file."""
    return check_checkpoint(read_checkpoint(path), path, preset, task)


def network_from_checkpoint(ckpt: dict, path: str | Path | None = None) -> nn.Module:
    """The network of a validated checkpoint (:class:`LiDPMNet`, the one-pass completer's too, or
    :class:`RefineNet` for ``task: refine``),
    built from its ``net_config`` with its weights loaded (strict), on CPU in training mode."""
    refine = ckpt.get("task") == "refine"
    try:
        net: nn.Module = RefineNet(RefineConfig(**ckpt["net_config"])) if refine else LiDPMNet(
            NetConfig(**ckpt["net_config"]))
    except Exception as exc:
        what = "refinement network" if refine else "network"
        raise CheckpointError(path, f"bad {what} config in checkpoint: {exc}") from None
    load_weights(net, ckpt["model"], path)
    return net


def net_from_checkpoint(ckpt: dict, path: str | Path | None = None) -> LiDPMNet:
    """The diffusion network of a checkpoint (see :func:`network_from_checkpoint`)."""
    return network_from_checkpoint(ckpt, path)  # type: ignore[return-value]


def load_weights(net: nn.Module, state: dict, path: str | Path | None = None) -> None:
    """Load a state dict strictly; shape or key mismatches become one :class:`CheckpointError`."""
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        detail = lines[1] if len(lines) > 1 else lines[0]
        raise CheckpointError(path, f"weights do not fit network preset {net.config.preset!r}: "
                                    f"{detail[:300]}") from None


def load_net(path: str | Path, device: torch.device | str = "cpu", preset: str | None = None,
             task: str = "diffusion") -> nn.Module:
    """The trained network of a checkpoint file, in eval mode on ``device``."""
    ckpt = load_checkpoint(path, preset, task)
    return network_from_checkpoint(ckpt, path).to(device).eval()
