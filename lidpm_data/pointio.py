"""Point-cloud files other than a SemanticKITTI tree: .ply, .pcd (open3d), .npy, nuScenes .pcd.bin, KITTI .bin.

:func:`read_cloud` returns a :class:`Cloud` whatever the format; :func:`write_cloud` picks the writer
from the suffix. Non-finite coordinates are refused with a :class:`DataError` naming the file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import DataError
from .kitti import read_bin, write_bin

SUFFIXES = (".bin", ".pcd.bin", ".ply", ".pcd", ".npy")


@dataclass
class Cloud:
    """xyz (N, 3) float32, with optional per-point intensity, ring id and raw SemanticKITTI label."""

    xyz: np.ndarray
    intensity: np.ndarray | None = None
    ring: np.ndarray | None = None
    label: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.xyz)

    def as_kitti(self) -> np.ndarray:
        """float32 N x 4 (x, y, z, intensity; 0 where unknown)."""
        inten = np.zeros(len(self), np.float32) if self.intensity is None else self.intensity
        return np.concatenate([self.xyz, inten[:, None]], axis=1).astype(np.float32)


def cloud_format(path: str | Path) -> str:
    name = Path(path).name.lower()
    if name.endswith(".pcd.bin"):
        return "nuscenes"
    for suf, fmt in ((".bin", "kitti"), (".ply", "ply"), (".pcd", "pcd"), (".npy", "npy")):
        if name.endswith(suf):
            return fmt
    raise DataError(path, f"unknown point-cloud format; supported: {', '.join(SUFFIXES)}")


def _check_finite(path: Path, xyz: np.ndarray) -> None:
    bad = ~np.isfinite(xyz).all(axis=1)
    if bad.any():
        raise DataError(path, f"{int(bad.sum())} of {len(xyz)} points have NaN/Inf coordinates")


def read_cloud(path: str | Path) -> Cloud:
    """Read any supported point-cloud file."""
    path = Path(path)
    fmt = cloud_format(path)
    if not path.is_file():
        raise DataError(path, "file does not exist")
    if fmt == "kitti":
        pts = read_bin(path, 4)
        return Cloud(pts[:, :3].copy(), pts[:, 3].copy())
    if fmt == "nuscenes":
        pts = read_bin(path, 5)
        return Cloud(pts[:, :3].copy(), pts[:, 3].copy(), pts[:, 4].astype(np.int32))
    if fmt == "npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except Exception as exc:  # noqa: BLE001
            raise DataError(path, f"not a readable .npy array: {exc}") from None
        if arr.ndim != 2 or arr.shape[1] < 3:
            raise DataError(path, f"array of shape {arr.shape}; expected N x 3 or more columns")
        xyz = np.ascontiguousarray(arr[:, :3], dtype=np.float32)
        _check_finite(path, xyz)
        inten = arr[:, 3].astype(np.float32) if arr.shape[1] > 3 else None
        ring = arr[:, 4].astype(np.int32) if arr.shape[1] > 4 else None
        return Cloud(xyz, inten, ring)
    import open3d as o3d

    pcd = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pcd.point:
        raise DataError(path, f"no point positions could be read (empty or malformed .{fmt} file)")
    xyz = pcd.point.positions.numpy().astype(np.float32)
    _check_finite(path, xyz)
    inten = None
    for key in ("intensity", "intensities", "remission", "reflectance"):
        if key in pcd.point:
            inten = pcd.point[key].numpy().reshape(-1).astype(np.float32)
            break
    ring = pcd.point["ring"].numpy().reshape(-1).astype(np.int32) if "ring" in pcd.point else None
    label = pcd.point["label"].numpy().reshape(-1).astype(np.uint32) if "label" in pcd.point else None
    return Cloud(xyz, inten, ring, label)


def write_cloud(path: str | Path, cloud: Cloud | np.ndarray) -> Path:
    """Write a cloud; the suffix picks the format. Written atomically (temp file + rename)."""
    path = Path(path)
    if not isinstance(cloud, Cloud):
        arr = np.asarray(cloud, dtype=np.float32)
        cloud = Cloud(arr[:, :3], arr[:, 3] if arr.shape[1] > 3 else None)
    fmt = cloud_format(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "kitti":
        write_bin(path, cloud.as_kitti())
        return path
    if fmt == "nuscenes":
        ring = np.zeros(len(cloud), np.float32) if cloud.ring is None else cloud.ring.astype(np.float32)
        data = np.concatenate([cloud.as_kitti(), ring[:, None]], axis=1).astype(np.float32)
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
        data.tofile(tmp)
        os.replace(tmp, path)
        return path
    tmp = path.with_name(f".tmp{os.getpid()}.{path.name}")
    if fmt == "npy":
        cols = [cloud.xyz]
        if cloud.intensity is not None or cloud.ring is not None:
            cols.append((cloud.intensity if cloud.intensity is not None else np.zeros(len(cloud)))[:, None])
        if cloud.ring is not None:
            cols.append(cloud.ring[:, None])
        with open(tmp, "wb") as fh:
            np.save(fh, np.concatenate(cols, axis=1).astype(np.float32))
        os.replace(tmp, path)
        return path
    import open3d as o3d

    pcd = o3d.t.geometry.PointCloud()
    pcd.point.positions = o3d.core.Tensor(np.ascontiguousarray(cloud.xyz, dtype=np.float32))
    if cloud.intensity is not None:
        pcd.point.intensity = o3d.core.Tensor(cloud.intensity.astype(np.float32)[:, None])
    if cloud.ring is not None:
        pcd.point.ring = o3d.core.Tensor(cloud.ring.astype(np.int32)[:, None])
    if cloud.label is not None:  # open3d's PLY writer takes no uint32: store the same 32 bits as int32
        pcd.point.label = o3d.core.Tensor(np.ascontiguousarray(cloud.label, dtype=np.uint32).view(np.int32)[:, None])
    if not o3d.t.io.write_point_cloud(str(tmp), pcd):
        raise DataError(path, "open3d could not write the file")
    os.replace(tmp, path)
    return path
