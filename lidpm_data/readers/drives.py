"""Drives a store is built from: SemanticKITTI sequences, or any folder of consecutive point-cloud files.

A folder that holds point-cloud files (``.bin``, ``.pcd``, ``.ply``, ``.npy``, nuScenes ``.pcd.bin``) and no
SemanticKITTI layout is one sequence, ``00``, its scans the files in natural name order (``2.pcd`` before
``10.pcd``); it has no labels and no poses (``build --poses kiss-icp`` estimates them). Both kinds of sequence
answer the same questions (:class:`CloudSequence` mirrors :class:`~lidpm_data.formats.kitti.Sequence`).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DataError
from ..formats import kitti
from ..formats.pointio import SUFFIXES, cloud_format, read_cloud
from ..storage import RemotePath, as_path


def natural_key(p: Path) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def cloud_files(folder: Path) -> list[Path]:
    """The point-cloud files directly in ``folder``, in natural name order (hidden files skipped)."""
    def is_cloud(p: Path) -> bool:
        name = p.name.lower()
        return p.is_file() and not name.startswith(".") and any(name.endswith(s) for s in SUFFIXES)

    return sorted((p for p in folder.iterdir() if is_cloud(p)), key=natural_key)


def file_scan_ids(files: list[Path]) -> list[str]:
    """Six-digit scan ids: the files' own numbers when every stem is a distinct number, else 0, 1, 2, ..."""
    stems = [f.name.split(".")[0] for f in files]
    if all(s.isdigit() for s in stems) and len({int(s) for s in stems}) == len(stems):
        return [f"{int(s):06d}" for s in stems]
    return [f"{i:06d}" for i in range(len(files))]


def read_scan_points(path) -> np.ndarray:
    """One scan file as float32 (N, 4): x, y, z, intensity (0 where the file has none)."""
    return read_scan(path)[0]


def read_scan(path) -> tuple[np.ndarray, np.ndarray | None]:
    """One scan file as float32 (N, 4) (x, y, z, intensity, 0 where the file has none) and its ring ids when
    the file has them (nuScenes ``.pcd.bin``, clouds with a ring field), else None."""
    if cloud_format(path) == "kitti":
        return kitti.read_bin(path), None
    if isinstance(path, RemotePath):
        raise DataError(path, "only KITTI .bin scans can be read from object storage")
    cloud = read_cloud(path)
    return cloud.as_kitti(), cloud.ring


def point_count(path: Path) -> int:
    """The number of points of a scan file from its size or header (without reading the points)."""
    fmt = cloud_format(path)
    if fmt in ("kitti", "nuscenes"):
        return path.stat().st_size // (16 if fmt == "kitti" else 20)
    if fmt == "npy":
        try:
            return int(np.load(path, mmap_mode="r", allow_pickle=False).shape[0])
        except Exception as exc:  # noqa: BLE001 - any unreadable header is the file's problem
            raise DataError(path, f"not a readable .npy array: {exc}") from None
    from ..formats.plypcd import MAX_HEADER, pcd_points, ply_points

    with open(path, "rb") as f:  # the count is in the header: the points are read (and checked) with the scan
        head = f.read(MAX_HEADER + 1024)
    return (ply_points if fmt == "ply" else pcd_points)(path, head)


@dataclass
class CloudSequence:
    """A folder of consecutive point-cloud files taken as one sequence (no labels, no poses)."""

    path: Path
    files: list[Path]
    sequence: str = "00"
    scan_ids: list[str] = field(default_factory=list)
    calib: dict | None = None
    camera_poses: np.ndarray | None = None
    has_labels: bool = False
    instantaneous: bool = False

    def __len__(self) -> int:
        return len(self.files)

    @property
    def tr(self) -> np.ndarray | None:
        return None

    @property
    def poses(self) -> np.ndarray | None:
        return None

    def scan_path(self, i: int) -> Path:
        return self.files[i]

    def label_path(self, i: int) -> None:
        return None

    def max_points(self) -> int:
        return max((point_count(f) for f in self.files), default=1)

    def read_scan(self, i: int) -> np.ndarray:
        return read_scan_points(self.files[i])


def _is_cloud_folder(root) -> bool:
    return isinstance(root, Path) and root.is_dir() and not any(
        (root / d).is_dir() for d in ("sequences", "dataset/sequences", "velodyne")) and bool(cloud_files(root))


def list_sequences(root) -> list[str]:
    """The sequences of a dataset root: a SemanticKITTI tree's, or ``['00']`` for a folder of cloud files."""
    root = as_path(root)
    if _is_cloud_folder(root):
        return ["00"]
    return kitti.list_sequences(root)


def open_sequence(root, sequence: str):
    """One sequence of a dataset root (a :class:`~lidpm_data.formats.kitti.Sequence` or a :class:`CloudSequence`)."""
    root = as_path(root)
    if _is_cloud_folder(root):
        if kitti.normalize_sequence_id(sequence) != "00":
            raise DataError(root, f"is a folder of point-cloud files (sequence 00), not sequence {sequence}")
        files = cloud_files(root)
        return CloudSequence(root, files, scan_ids=file_scan_ids(files))
    seq = kitti.open_sequence(root, sequence)
    seq.instantaneous = declared_instantaneous(seq.path)
    return seq


def declared_instantaneous(sequence_dir) -> bool:
    """True for a synthetic sequence written without ``--sweep`` (its scans were taken at one instant, so they
    must not be deskewed); False for anything else (a real sensor sweeps)."""
    cfg = sequence_dir / "synth" / "config.json"
    if isinstance(cfg, RemotePath) or not Path(cfg).is_file():
        return False
    try:
        return not json.loads(Path(cfg).read_text()).get("config", {}).get("sweep", False)
    except (OSError, ValueError, AttributeError):
        return False
