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


def cloud_format(path) -> str:
    """The format of a cloud file from its name (a local path, a string or a remote path: anything with a name)."""
    name = (path.name if hasattr(path, "name") else Path(path).name).lower()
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


_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
_MAX_HEADER = 1 << 16


def _header(path: Path, data: bytes, end: bytes, kind: str) -> tuple[list[str], int]:
    """(header lines, byte offset of the data) of a PLY / PCD file; a DataError when there is none."""
    stop = data.find(end, 0, _MAX_HEADER) if end else -1
    if stop < 0:
        raise DataError(path, f"not a {kind} file (no header end found)")
    eol = data.find(b"\n", stop + len(end))
    offset = len(data) if eol < 0 else eol + 1
    return data[:offset].decode("ascii", "replace").splitlines(), offset


def _count_lines(body: bytes) -> int:
    return sum(1 for ln in body.splitlines() if ln.strip())


def expected_points(path: str | Path) -> int:
    """The number of points the header of a .ply / .pcd file announces, after checking that the file holds
    that much data: a truncated file, or a header that counts more points than the data has, is refused
    (open3d reads such files with a warning and returns zeros or garbage for the missing points)."""
    path = Path(path)
    fmt = cloud_format(path)
    data = path.read_bytes()
    if fmt == "ply":
        return _ply_points(path, data)
    if fmt == "pcd":
        return _pcd_points(path, data)
    raise DataError(path, "not a .ply or .pcd file")


def _ply_points(path: Path, data: bytes) -> int:
    if not data.startswith(b"ply"):
        raise DataError(path, "not a PLY file (no 'ply' magic)")
    lines, offset = _header(path, data, b"end_header", "PLY")
    fmt, elements = None, []  # [name, count, row bytes or None (list properties)]
    for ln in lines:
        tok = ln.split()
        if not tok:
            continue
        if tok[0] == "format" and len(tok) >= 2:
            fmt = tok[1]
        elif tok[0] == "element" and len(tok) == 3 and tok[2].isdigit():
            elements.append([tok[1], int(tok[2]), 0])
        elif tok[0] == "property" and elements and elements[-1][2] is not None:
            if len(tok) >= 2 and tok[1] == "list":
                elements[-1][2] = None
            elif len(tok) >= 3 and tok[1] in _PLY_SIZES:
                elements[-1][2] += _PLY_SIZES[tok[1]]
            else:
                raise DataError(path, f"PLY header: unknown property line {ln.strip()!r}")
    vertex = next((e for e in elements if e[0] == "vertex"), None)
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian") or vertex is None:
        raise DataError(path, "PLY header without a format line or a vertex element")
    n = vertex[1]
    body = len(data) - offset
    if fmt == "ascii":
        have = _count_lines(data[offset:])
        need = sum(e[1] for e in elements)
        if have < need:
            raise DataError(path, f"truncated: the PLY header announces {need} data lines, the file holds {have}")
        return n
    need = 0
    for name, count, row in elements:  # fixed-size elements up to the vertex data must be complete
        if row is None:
            break
        need += count * row
        if name == "vertex":
            break
    else:
        need = -1
    if need >= 0 and body < need:
        raise DataError(path, f"truncated: the PLY header announces {n} points ({need} bytes of data), "
                              f"the file holds {body} bytes")
    if all(e[2] is not None for e in elements):
        total = sum(e[1] * e[2] for e in elements)
        if body < total:
            raise DataError(path, f"truncated: the PLY header announces {total} bytes of data, the file holds {body}")
    return n


def _pcd_points(path: Path, data: bytes) -> int:
    import struct

    head = data[:_MAX_HEADER]
    at = head.find(b"\nDATA ")
    if at < 0 and not head.startswith(b"DATA "):
        raise DataError(path, "not a PCD file (no DATA line in the header)")
    lines, offset = _header(path, data, b"DATA " if at < 0 else b"\nDATA ", "PCD")
    fields: dict[str, list[str]] = {}
    for ln in lines:
        tok = ln.split()
        if tok and not tok[0].startswith("#"):
            fields[tok[0].upper()] = tok[1:]
    try:
        sizes = [int(v) for v in fields["SIZE"]]
        counts = [int(v) for v in fields.get("COUNT", ["1"] * len(sizes))]
        n = int(fields["POINTS"][0]) if "POINTS" in fields else \
            int(fields["WIDTH"][0]) * int(fields.get("HEIGHT", ["1"])[0])
        mode = fields["DATA"][0].lower()
    except (KeyError, IndexError, ValueError):
        raise DataError(path, "PCD header lacks SIZE, POINTS/WIDTH or DATA") from None
    row = sum(s * c for s, c in zip(sizes, counts, strict=False))
    body = len(data) - offset
    if mode == "ascii":
        have = _count_lines(data[offset:])
        if have < n:
            raise DataError(path, f"truncated: the PCD header announces {n} points, the file holds {have} lines")
    elif mode == "binary":
        if body < n * row:
            raise DataError(path, f"truncated: the PCD header announces {n} points ({n * row} bytes), "
                                  f"the file holds {body} bytes")
    elif mode == "binary_compressed":
        if body < 8:
            raise DataError(path, "truncated: no compressed-size words after the PCD header")
        packed, unpacked = struct.unpack("<II", data[offset:offset + 8])
        if body - 8 < packed or unpacked != n * row:
            raise DataError(path, f"truncated or inconsistent compressed PCD data ({body - 8} of {packed} bytes, "
                                  f"{unpacked} unpacked for {n} points of {row} bytes)")
    else:
        raise DataError(path, f"PCD DATA {mode!r}: expected ascii, binary or binary_compressed")
    return n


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

    n = expected_points(path)  # the data must be all there before open3d is trusted with it
    pcd = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in pcd.point:
        if n == 0:
            return Cloud(np.zeros((0, 3), np.float32))
        raise DataError(path, f"no point positions could be read (empty or malformed .{fmt} file)")
    xyz = pcd.point.positions.numpy().astype(np.float32)
    if len(xyz) != n:
        raise DataError(path, f"the header announces {n} points, open3d read {len(xyz)}")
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
    """Write a cloud; the suffix picks the format. Written atomically (temp file + rename); a failed write
    (a full disk) leaves no temporary file."""
    path = Path(path)
    try:
        return _write_cloud(path, cloud)
    except OSError:
        for tmp in (path.with_name(f".{path.name}.tmp{os.getpid()}"), path.with_name(f".tmp{os.getpid()}.{path.name}")):
            tmp.unlink(missing_ok=True)
        raise


def _write_cloud(path: Path, cloud: Cloud | np.ndarray) -> Path:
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
