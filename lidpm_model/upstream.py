"""Official LiDPM / LiDiff weights: PyTorch-Lightning ``.ckpt`` files read without running pickle code.

The released files (LiDPM ``v1.0-weights``; LiDiff ``diff_net.ckpt``, ``refine_net.ckpt``) are Lightning
checkpoints: a zip written by ``torch.save`` whose ``data.pkl`` holds ``state_dict``, ``hyper_parameters`` (the
upstream config, possibly pickled as Lightning's ``AttributeDict``), ``epoch``, ``global_step``, optimizer states,
... ``torch.load(weights_only=True)`` refuses them because of that ``AttributeDict`` reference, and
``weights_only=False`` would run whatever the pickle names. Here instead:

1. the pickle's opcodes are scanned (:mod:`pickletools`, nothing is executed) and every global it names must be
   in :data:`ALLOWED_GLOBALS` (tensor rebuilding, storages, ``OrderedDict``, Lightning's ``AttributeDict``);
   anything else (``os.system``, ``builtins.eval``, ...) is refused with one line naming it;
2. the file is then read with ``torch.load(weights_only=True)``, with ``AttributeDict`` mapped to a plain
   ``OrderedDict`` (torch's allow-list enforces the same again);
3. the kind is detected from the state-dict keys (``partial_enc.*`` + ``model.*`` with ``instance_norm``: LiDPM;
   with ``bn``: LiDiff's diffusion network; ``model_refine.*``: LiDiff's refinement network) and the channel ratio
   ``cr`` from the stem's kernel shape; the network of that kind and ``cr`` is built and every key and shape is
   checked (missing, unexpected and mis-shaped keys are listed);
4. the result is a checkpoint of this project's format (:mod:`lidpm_model.checkpoint_format`) with ``provenance``
   (source file name, sha256, Lightning version, epoch, step, upstream hyper-parameters) and the formulation and
   schedule taken from the hyper-parameters (LiDPM: ``lidpm``; LiDiff: ``lidiff``, its ``reg_weight``).

Nothing here writes files; :func:`lidpm_model.checkpoint_format.save_checkpoint` does, atomically. Every reader
takes a path or an open binary file (read from its start): :func:`lidpm_model.checkpoint.read_checkpoint` opens a
file once and hands the open file here.
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import pickletools
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import torch

from .checkpoint_format import FORMAT, VERSION, plain
from .configs import RefineTrainConfig, TrainConfig
from .errors import CheckpointError
from .network import PRESETS, LiDPMNet, NetConfig, count_parameters
from .refine import REFINE_PRESETS, RefineConfig, RefineNet

KINDS = ("lidpm", "lidiff", "lidiff-refine")
LIGHTNING_MARK = b"pytorch-lightning_version"

ATTRIBUTE_DICTS = (
    "pytorch_lightning.utilities.parsing.AttributeDict",
    "lightning_fabric.utilities.data.AttributeDict",
    "lightning.fabric.utilities.data.AttributeDict",
)
_STORAGES = ("Float", "Double", "Half", "BFloat16", "Long", "Int", "Short", "Char", "Byte", "Bool")
ALLOWED_GLOBALS = frozenset(
    ["collections.OrderedDict", "torch._utils._rebuild_tensor_v2", "torch._utils._rebuild_parameter"]
    + [f"torch.{s}Storage" for s in _STORAGES]
    + list(ATTRIBUTE_DICTS)
)
"""Globals a Lightning checkpoint of these models may name: all of them rebuild tensors or plain dicts."""


# ----------------------------------------------------------------------------- safe reading
Source = str | Path | BinaryIO
"""A checkpoint to read: a path, or a binary file open on one (read from its start)."""


@contextlib.contextmanager
def _opened(source: Source) -> Iterator[BinaryIO]:
    """``source`` as a binary file at offset 0 (a path is opened here and closed after)."""
    if isinstance(source, (str, Path)):
        with open(source, "rb") as f:
            yield f
    else:
        source.seek(0)
        yield source


def _pickle_member(zf: zipfile.ZipFile, path: Path | None) -> str:
    names = [n for n in zf.namelist() if n.endswith("/data.pkl") or n == "data.pkl"]
    if len(names) != 1:
        raise CheckpointError(path, "not a PyTorch checkpoint (no data.pkl in the zip)")
    return names[0]


def _read_pickle_bytes(f: BinaryIO, path: Path | None) -> bytes:
    try:
        f.seek(0)
        with zipfile.ZipFile(f) as zf:
            return zf.read(_pickle_member(zf, path))
    except CheckpointError:
        raise
    except (zipfile.BadZipFile, OSError, EOFError, KeyError, ValueError) as exc:
        raise CheckpointError(path, f"cannot read the checkpoint (truncated or not a PyTorch zip file): "
                                    f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                              ) from None


def is_lightning_file(source: Source) -> bool:
    """Whether ``source`` is a zip checkpoint whose pickle holds Lightning's ``pytorch-lightning_version`` key
    (read as bytes; nothing is unpickled). False for anything else, damaged files included."""
    try:
        with _opened(source) as f, zipfile.ZipFile(f) as zf:
            names = [n for n in zf.namelist() if n.endswith("/data.pkl") or n == "data.pkl"]
            return len(names) == 1 and LIGHTNING_MARK in zf.read(names[0])
    except (zipfile.BadZipFile, OSError, EOFError, KeyError, ValueError):
        return False


_STRING_OPS = {"SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE", "SHORT_BINSTRING", "BINSTRING", "STRING"}
_PUT_OPS = {"PUT", "BINPUT", "LONG_BINPUT"}
_GET_OPS = {"GET", "BINGET", "LONG_BINGET"}


def pickle_globals(data: bytes, path: Path | None = None) -> list[str]:
    """Every global (``module.name``) the pickle ``data`` refers to, found by reading its opcodes only.
    ``STACK_GLOBAL`` operands are resolved from the strings pushed before it (directly or through the memo);
    one that cannot be resolved is refused."""
    found: list[str] = []
    memo: dict[int, object] = {}
    recent: list[object] = []  # values of the last pushes (strings, or None for anything else)
    next_memo = 0
    try:
        for op, arg, _ in pickletools.genops(data):
            name = op.name
            if name == "GLOBAL" or name == "INST":
                module, _, attr = str(arg).partition(" ")
                found.append(f"{module}.{attr}")
                recent.append(None)
            elif name == "STACK_GLOBAL":
                if len(recent) < 2 or not all(isinstance(v, str) for v in recent[-2:]):
                    raise CheckpointError(path, "refused: the pickle names a global that cannot be checked "
                                                "without running it (nothing was executed)")
                found.append(f"{recent[-2]}.{recent[-1]}")
                recent.append(None)
            elif name in _STRING_OPS:
                recent.append(arg if isinstance(arg, str) else bytes(arg).decode("utf-8", "replace"))
            elif name in _PUT_OPS:
                memo[int(arg)] = recent[-1] if recent else None
            elif name == "MEMOIZE":
                memo[next_memo] = recent[-1] if recent else None
                next_memo += 1
            elif name in _GET_OPS:
                recent.append(memo.get(int(arg)))
            elif op.stack_after:
                recent.append(None)
            del recent[:-4]
    except CheckpointError:
        raise
    except Exception as exc:  # pickletools raises ValueError for malformed or truncated pickles
        raise CheckpointError(path, f"cannot read the checkpoint (damaged pickle): {exc}") from None
    return found


def check_globals(path: Path, data: bytes) -> None:
    """Refuse a pickle that names any global outside :data:`ALLOWED_GLOBALS` (one line, nothing executed)."""
    bad = sorted({g for g in pickle_globals(data, path) if g not in ALLOWED_GLOBALS})
    if bad:
        raise CheckpointError(path, f"refused: the checkpoint's pickle names {', '.join(bad[:3])}"
                                    f"{' and more' if len(bad) > 3 else ''}, which a LiDPM/LiDiff checkpoint "
                                    f"never holds (nothing was executed)")


def read_lightning(path: str | Path, file: BinaryIO | None = None) -> dict:
    """The dict of a Lightning checkpoint, read safely (see the module docstring) from ``path`` or, when given,
    from ``file`` open on it (``path`` then only names it in errors); raises :class:`CheckpointError` with one
    line for a missing, truncated, damaged or refused file."""
    path = Path(path)
    if file is None:
        if not path.is_file():
            raise CheckpointError(path, "no such checkpoint file")
        with open(path, "rb") as f:
            return read_lightning(path, f)
    check_globals(path, _read_pickle_bytes(file, path))
    aliases = [(collections.OrderedDict, name) for name in ATTRIBUTE_DICTS]
    try:
        file.seek(0)
        with torch.serialization.safe_globals(aliases):
            ckpt = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as exc:  # the zip's tensor records can be truncated even when data.pkl is intact
        raise CheckpointError(path, f"cannot read the checkpoint (truncated or damaged?): {_torch_problem(exc)}"
                              ) from None
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise CheckpointError(path, "not a Lightning checkpoint (no state_dict)")
    return ckpt


def _torch_problem(exc: Exception) -> str:
    """The problem in one of torch.load's errors, without its advice on how to load the file anyway."""
    text = str(exc).strip()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    mark = "WeightsUnpickler error:"
    detail = next((ln.split(mark, 1)[1].strip() for ln in lines if mark in ln), None)
    detail = detail or next((ln for ln in lines if "weights_only" not in ln), None) or type(exc).__name__
    return detail.split(" Please use ")[0].split(". Re-running")[0][:200]


def sha256_file(source: Source) -> str:
    """SHA-256 (hex) of a file's bytes (a path, or an open file read from its start)."""
    h = hashlib.sha256()
    with _opened(source) as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ----------------------------------------------------------------------------- kinds and networks
def detect_kind(state: dict, path: Path | None = None) -> str:
    """``lidpm``, ``lidiff`` or ``lidiff-refine`` from the state-dict keys."""
    keys = list(state)
    if any(k.startswith("model_refine.") for k in keys):
        return "lidiff-refine"
    if any(k.startswith("partial_enc.") for k in keys) and any(k.startswith("model.") for k in keys):
        if any(".instance_norm." in k for k in keys):
            return "lidpm"
        if any(".bn." in k for k in keys):
            return "lidiff"
    raise CheckpointError(path, "not a LiDPM or LiDiff checkpoint: its state_dict has neither partial_enc.*/model.* "
                                "(diffusion) nor model_refine.* (refinement) keys")


def detect_cr(state: dict, kind: str, path: Path | None = None) -> float:
    """Channel ratio from the stem's kernel ``[27, 3, 32*cr]``."""
    key = "model_refine.stem.0.kernel" if kind == "lidiff-refine" else "partial_enc.stem.0.kernel"
    w = state.get(key)
    if not isinstance(w, torch.Tensor) or w.ndim != 3:
        raise CheckpointError(path, f"{kind} checkpoint lacks {key} (a [27, 3, C] kernel)")
    return w.shape[2] / 32


def _diffusion_net(kind: str, cr: float) -> LiDPMNet:
    norm = "instance" if kind == "lidpm" else "batch"
    preset = next((name for name, p in PRESETS.items() if p.cr == cr), f"cr{cr:g}")
    return LiDPMNet(NetConfig(preset=preset, cr=cr, norm=norm))


def _refine_net(cr: float, up_factor: int) -> RefineNet:
    preset = next((name for name, p in REFINE_PRESETS.items() if p.cr == cr), f"refine-cr{cr:g}")
    return RefineNet(RefineConfig(preset=preset, cr=cr, up_factor=up_factor))


def build_network(kind: str, cr: float, up_factor: int = 6):
    """The project's network for an upstream ``kind`` at channel ratio ``cr`` (weights untrained);
    ``up_factor`` is the refinement network's k (3k outputs)."""
    if kind in ("lidpm", "lidiff"):
        return _diffusion_net(kind, cr)
    if kind == "lidiff-refine":
        return _refine_net(cr, up_factor)
    raise ValueError(f"unknown kind {kind!r}; choose one of {', '.join(KINDS)}")


def detect_up_factor(state: dict, hp: dict, path: Path | None = None) -> int:
    """k of the refinement head ``model_refine.last.2.weight`` ``[3k, 20]`` (and ``train.up_factor``, if given)."""
    w = state.get("model_refine.last.2.weight")
    if not isinstance(w, torch.Tensor) or w.ndim != 2 or w.shape[0] % 3:
        raise CheckpointError(path, "refinement checkpoint lacks model_refine.last.2.weight of shape [3k, 20]")
    k = w.shape[0] // 3
    declared = _section(hp, "train").get("up_factor")
    if declared is not None and int(declared) != k:
        raise CheckpointError(path, f"hyper-parameters say up_factor {declared}, the head has {3 * k} outputs")
    return k


def check_state(state: dict, reference: dict, kind: str, path: Path | None = None) -> None:
    """Every key of ``reference`` present with the same shape, no other key; else one line listing them."""
    missing = [k for k in reference if k not in state]
    unexpected = [k for k in state if k not in reference]
    shapes = [f"{k} {tuple(state[k].shape)} != {tuple(v.shape)}" for k, v in reference.items()
              if k in state and (not isinstance(state[k], torch.Tensor) or state[k].shape != v.shape)]
    if not (missing or unexpected or shapes):
        return

    def listed(what: str, items: list[str]) -> str:
        return f"{len(items)} {what} ({', '.join(items[:4])}{', ...' if len(items) > 4 else ''})"

    parts = [listed(w, i) for w, i in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", shapes))
             if i]
    raise CheckpointError(path, f"weights do not fit the {kind} network: {'; '.join(parts)}")


# ----------------------------------------------------------------------------- conversion
@dataclass
class Imported:
    """A converted upstream checkpoint: ``payload`` in this project's format, plus what the summary shows."""

    kind: str
    cr: float
    parameters: int
    payload: dict

    def summary(self) -> list[str]:
        p = self.payload["provenance"]
        cfg = self.payload["config"]
        norm = self.payload["net_config"].get("norm", "batch")  # the refinement network is BatchNorm only
        lines = [f"kind: {self.kind} (channel ratio {self.cr:g}, {norm} norm)",
                 f"parameters: {self.parameters:,}",
                 f"source: {p['source']} sha256 {p['sha256']}",
                 f"upstream: Lightning {p['lightning_version']}, epoch {p['epoch']}, step {p['global_step']}"]
        if self.kind != "lidiff-refine":
            form = {"lidpm": "lidpm (x_t = sqrt(ᾱ_t)·x_0 + sqrt(1−ᾱ_t)·ε, LiDPM)",
                    "lidiff": "lidiff (x_t = x_0 + sqrt(1−ᾱ_t)·ε, LiDiff's local noise)"}[cfg["formulation"]]
            lines.append(f"formulation: {form}")
            lines.append(f"schedule: linear β {cfg['beta_start']:g} → {cfg['beta_end']:g}, T = {cfg['t_steps']}")
            lines.append(f"points: {cfg['n_points']} (condition {cfg['n_cond']}), guidance "
                         f"{p['sampler']['guidance']:g}, {p['sampler']['description']}")
        else:
            k = self.payload["net_config"]["up_factor"]
            lines.append(f"refinement: {k} offsets per point ({k}x upsampling, Tanh-bounded to ±1 m), "
                         f"trained on {cfg['n_points']}-point clouds")
        return lines


def _section(hp: dict, name: str) -> dict:
    v = hp.get(name)
    return v if isinstance(v, dict) else {}


def _refine_config(cr: float, hp: dict, path: Path | None) -> dict:
    """RefineTrainConfig dict from LiDiff's config_refine.yaml hyper-parameters (reference.md §8.2)."""
    data, train = _section(hp, "data"), _section(hp, "train")
    fields = dict(preset="refine-paper" if cr == 1.0 else "refine-tiny",
                  n_points=int(data.get("num_points", 180_000)), batch_size=int(train.get("batch_size", 8)),
                  lr=float(train.get("lr", 1e-4)))
    try:
        return RefineTrainConfig(**fields).model_dump(mode="json")
    except Exception as exc:
        raise CheckpointError(path, f"unusable hyper-parameters: {str(exc).splitlines()[0]}") from None


def _diffusion_config(kind: str, cr: float, hp: dict, path: Path | None) -> tuple[dict, dict]:
    """(TrainConfig dict, sampler defaults) from upstream hyper-parameters (reference.md §8)."""
    data, train, diff = _section(hp, "data"), _section(hp, "train"), _section(hp, "diff")
    func = diff.get("beta_func", "linear")
    if func != "linear":
        raise CheckpointError(path, f"hyper-parameters ask for a {func!r} β schedule; lidpm implements 'linear'")
    n_points = int(data.get("num_points", 180_000))
    dup = int(data.get("duplication_factor", 10))
    fields = dict(
        preset="paper" if cr == 1.0 else "tiny",
        formulation="lidpm" if kind == "lidpm" else "lidiff",
        n_points=n_points, n_cond=n_points // dup,
        batch_size=int(train.get("batch_size", 2)),
        lr=float(train.get("lr", 1e-4)),
        uncond_prob=float(train.get("uncond_prob", 0.1)),
        beta_start=float(diff.get("beta_start", 3.5e-5)),
        beta_end=float(diff.get("beta_end", 0.007)),
        t_steps=int(diff.get("t_steps", 1000)),
    )
    if kind == "lidpm":
        fields.update(beta1=float(train.get("beta1", 0.9)), beta2=float(train.get("beta2", 0.999)),
                      adam_eps=float(train.get("eps", 1e-8)), seed=int(train.get("seed", 42)))
        sampler = {"guidance": float(train.get("uncond_w", 6.0)), "steps": 20, "t0": 300,
                   "description": "DPM-Solver++ 20 steps from t0 = 300 on the truncated schedule (LiDPM)"}
    else:
        fields.update(reg_weight=float(diff.get("reg_weight", 5.0)), batch_scaling=False, scale_condition=False)
        steps = int(diff.get("s_steps", 50))
        sampler = {"guidance": float(train.get("uncond_w", 6.0)), "steps": steps,
                   "description": f"DPM-Solver++ {steps} steps from t = {fields['t_steps'] - 1} on x_init + N(0, I), "
                                  "offsets from x_init (LiDiff)"}
    try:
        return TrainConfig(**fields).model_dump(), sampler
    except Exception as exc:
        raise CheckpointError(path, f"unusable hyper-parameters: {str(exc).splitlines()[0]}") from None


def convert(ckpt: dict, path: str | Path, kind: str = "auto", sha256: str | None = None) -> Imported:
    """Convert a Lightning checkpoint dict (from :func:`read_lightning`) read from ``path`` (``sha256``: of the
    file's bytes, computed from ``path`` when not given)."""
    path = Path(path)
    state = ckpt["state_dict"]
    if not isinstance(state, dict) or not state:
        raise CheckpointError(path, "the checkpoint's state_dict is empty or not a dict")
    found = detect_kind(state, path)
    if kind not in ("auto", found):
        raise CheckpointError(path, f"this is a {found} checkpoint, not {kind} (see --kind)")
    cr = detect_cr(state, found, path)
    hp = plain(ckpt.get("hyper_parameters") or {})
    if not isinstance(hp, dict):
        raise CheckpointError(path, f"hyper_parameters is a {type(hp).__name__}, not a dict")
    up_factor = detect_up_factor(state, hp, path) if found == "lidiff-refine" else 6
    try:
        net = build_network(found, cr, up_factor)
    except ValueError as exc:
        raise CheckpointError(path, f"channel ratio {cr:g} (from the stem's kernel) gives no valid network: {exc}"
                              ) from None
    reference = net.state_dict()
    check_state(state, reference, found, path)
    model = {k: state[k].detach().clone().contiguous() for k in reference}
    provenance = {
        "source": path.name, "sha256": sha256 or sha256_file(path), "size": path.stat().st_size, "kind": found,
        "cr": cr,
        "lightning_version": str(ckpt.get("pytorch-lightning_version", "unknown")),
        "epoch": ckpt.get("epoch"), "global_step": ckpt.get("global_step"),
        "hparams_name": ckpt.get("hparams_name"), "hyper_parameters": hp,
    }
    payload: dict = {"format": FORMAT, "version": VERSION, "net_config": net.config.model_dump(), "model": model,
                     "step": int(ckpt.get("global_step") or 0), "epoch": int(ckpt.get("epoch") or 0),
                     "world_size": 1, "provenance": provenance}
    if found == "lidiff-refine":
        payload["task"] = "refine"
        payload["config"] = _refine_config(cr, hp, path)
    else:
        payload["config"], provenance["sampler"] = _diffusion_config(found, cr, hp, path)
    return Imported(found, cr, count_parameters(net), payload)


def import_checkpoint(path: str | Path, kind: str = "auto", file: BinaryIO | None = None) -> Imported:
    """Read (safely) and convert an upstream Lightning checkpoint (from ``file`` open on ``path`` when given:
    the file is read, hashed and converted without being opened again); nothing is written."""
    if kind not in ("auto", *KINDS):
        raise CheckpointError(None, f"unknown kind {kind!r}; use auto, {', '.join(KINDS)}")
    if file is None:
        path = Path(path)
        if not path.is_file():
            raise CheckpointError(path, "no such checkpoint file")
        with open(path, "rb") as f:
            return import_checkpoint(path, kind, f)
    return convert(read_lightning(path, file), path, kind, sha256_file(file))
