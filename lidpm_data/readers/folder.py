"""A folder of consecutive point-cloud files as one drive (sequence ``00``).

The files (``.bin``, ``.pcd``, ``.ply``, ``.npy``, nuScenes ``.pcd.bin``) directly in the folder, in natural name
order (``2.pcd`` before ``10.pcd``), are the scans. No labels unless the files carry a ``label`` field, no poses
(``build --poses kiss-icp`` estimates them); ring ids and per-point times where the files have them (a ring /
channel field, a ``.pcd.bin``'s ring column; a t / time / timestamp field in any common unit).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from ..errors import DataError
from ..formats import kitti
from ..formats.pointio import SUFFIXES, Cloud, cloud_format, read_cloud
from ..storage import as_path, file_size
from .base import Dataset, Drive, DriveInfo, Scan

NAME = "folder"


def natural_key(p) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def is_cloud_file(p) -> bool:
    name = p.name.lower()
    return not name.startswith(".") and any(name.endswith(s) for s in SUFFIXES) and p.is_file()


def cloud_files(folder) -> list:
    """The point-cloud files directly in ``folder``, in natural name order (hidden files skipped)."""
    return sorted((p for p in folder.iterdir() if is_cloud_file(p)), key=natural_key)


def file_scan_ids(files: list) -> list[str]:
    """Six-digit scan ids: the files' own numbers when every stem is a distinct number, else 0, 1, 2, ..."""
    stems = [f.name.split(".")[0] for f in files]
    if all(s.isdigit() for s in stems) and len({int(s) for s in stems}) == len(stems):
        return [f"{int(s):06d}" for s in stems]
    return [f"{i:06d}" for i in range(len(files))]


def point_count(path) -> int:
    """The number of points of a scan file from its size or header (without reading the points)."""
    fmt = cloud_format(path)
    if fmt in ("kitti", "nuscenes"):
        return file_size(path) // (16 if fmt == "kitti" else 20)
    if fmt == "npy":
        try:
            with path.open("rb") as f:
                return int(np.lib.format.read_array_header_1_0(f)[0][0]) if np.lib.format.read_magic(f) == (1, 0) \
                    else int(np.lib.format.read_array_header_2_0(f)[0][0])
        except Exception as exc:  # noqa: BLE001 - any unreadable header is the file's problem
            raise DataError(path, f"not a readable .npy array: {exc}") from None
    from ..formats.plypcd import MAX_HEADER, pcd_points, ply_points

    with path.open("rb") as f:  # the count is in the header: the points are read (and checked) with the scan
        head = f.read(MAX_HEADER + 1024)
    return (ply_points if fmt == "ply" else pcd_points)(path, head)


def scan_of_cloud(cloud: Cloud) -> Scan:
    return Scan(cloud.xyz, cloud.intensity, cloud.ring, cloud.time, cloud.label)


@dataclass
class FolderDrive(Drive):
    """The files of a folder in natural order."""

    def read(self, i: int) -> Scan:
        return scan_of_cloud(read_cloud(self.sources[i]))

    def point_bound(self) -> int:
        return max((point_count(f) for f in self.sources), default=1)


def detect(root) -> bool:
    root = as_path(root)
    return root.is_dir() and bool(cloud_files(root))


def open_dataset(root, sequences: list[str] | None = None) -> Dataset:
    root = as_path(root)
    files = cloud_files(root)
    if not files:
        raise DataError(root, f"no point-cloud files ({', '.join(SUFFIXES)}) here")
    found = kitti.select_sequences(["00"], sequences, root)
    first = read_cloud(files[0])  # what the files carry (every file of a drive is alike)
    info = DriveInfo(reader=NAME, name=str(root.name), pose_source="none",
                     time_source="per point" if first.time is not None else "none",
                     ring_source="file (ring field)" if first.ring is not None else "recovered",
                     label_source="dataset (label field)" if first.label is not None else "none",
                     labels_mark_motion=first.label is not None)
    drives = {s: FolderDrive(sequence=s, scan_ids=file_scan_ids(files), info=info, path=root, sources=files)
              for s in found}
    return Dataset(NAME, root, drives)

