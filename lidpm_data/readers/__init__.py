"""Drives: the readers of the datasets a store is built from, behind one contract (:mod:`.base`).

:func:`open_dataset` opens a root with a named reader, or (``fmt="auto"``) with the first reader of
:data:`DETECT_ORDER` that recognises its layout. Each reader is one module with ``NAME``, ``detect(root)`` and
``open_dataset(root, sequences, **options)``; readers that need an optional package import it inside and name
the extra that installs it (:data:`EXTRAS`).
"""

from __future__ import annotations

import importlib

from ..errors import DataError
from ..storage import as_path
from .base import Dataset, Drive, DriveInfo, Scan

__all__ = ["Dataset", "Drive", "DriveInfo", "Scan", "READERS", "DETECT_ORDER", "EXTRAS", "open_dataset",
           "reader_names", "detect_format"]

#: reader name -> module (under lidpm_data.readers)
READERS: dict[str, str] = {
    "waymo": "waymo",
    "rosbag": "rosbag",
    "semantickitti": "semantickitti",
    "nuscenes": "nuscenes",
    "posed-pcd": "posed_pcd",
    "folder": "folder",
    "ouster": "ouster",
    "kitti360": "kitti360",
    "argoverse2": "argoverse2",
}
#: the order ``--format auto`` tries the readers in: specific layouts first, a plain folder of clouds last
DETECT_ORDER: tuple[str, ...] = ("ouster", "waymo", "rosbag", "nuscenes", "kitti360", "argoverse2", "semantickitti",
                                 "posed-pcd", "folder")
#: readers whose package is an optional extra: ``pip install "lidpm[EXTRA]"``
EXTRAS: dict[str, str] = {"rosbag": "rosbag"}


def reader_names() -> list[str]:
    return list(READERS)


def _module(name: str):
    return importlib.import_module(f"{__name__}.{READERS[name]}")


def detect_format(root) -> str:
    """The reader that recognises ``root`` (a :class:`DataError` naming what was looked for when none does)."""
    root = as_path(root)
    if not root.exists():
        raise DataError(root, "does not exist")
    for name in DETECT_ORDER:
        if _module(name).detect(root):
            return name
    raise DataError(root, "no dataset layout recognised here (readers: " + ", ".join(DETECT_ORDER) +
                          "); name one with --format, see lidpm-data check --help")


def open_dataset(root, fmt: str = "auto", sequences: list[str] | None = None, storage_options: dict | None = None,
                 **options) -> Dataset:
    """The drives under ``root`` (a local path or an fsspec URL) read by reader ``fmt`` (``auto``: detected),
    restricted to ``sequences`` (None: all). ``options``: reader settings (``scenes``, ``topic``, ...); a
    reader refuses the ones it does not take."""
    root = as_path(root, storage_options)
    name = detect_format(root) if fmt == "auto" else fmt
    if name not in READERS:
        raise DataError(None, f"unknown format {fmt!r}; formats: auto, {', '.join(READERS)}")
    if not root.exists():
        raise DataError(root, "does not exist")
    options = {k: v for k, v in options.items() if v is not None}
    module = _module(name)
    accepted = getattr(module, "OPTIONS", ())
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise DataError(None, f"--{unknown[0]} does not apply to the {name} reader"
                              + (f" (it takes: {', '.join('--' + o for o in accepted)})" if accepted else ""))
    return module.open_dataset(root, sequences, **options)
