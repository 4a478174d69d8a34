"""Point-cloud files other than a SemanticKITTI tree: .ply, .pcd, .npy, nuScenes .pcd.bin, KITTI .bin.

:func:`read_cloud` returns a :class:`Cloud` whatever the format (.ply and .pcd decoded by
:mod:`lidpm_data.formats.plypcd`, which checks the whole file against its header); :func:`write_cloud` picks the writer
from the suffix (open3d for .ply / .pcd). Non-finite coordinates, and coordinates beyond
:data:`~lidpm_data.formats.kitti.MAX_COORDINATE`, are refused with a :class:`DataError` naming the file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataError
from ..storage import as_path
from .kitti import check_coordinates, read_bin, write_bin

SUFFIXES = (".bin", ".pcd.bin", ".ply", ".pcd", ".npy")


@dataclass
class Cloud:
    """xyz (N, 3) float32, with optional per-point intensity, ring id, raw SemanticKITTI label and time (float64
    seconds since the middle of the scan's time span: :func:`point_times`)."""

    xyz: np.ndarray
    intensity: np.ndarray | None = None
    ring: np.ndarray | None = None
    label: np.ndarray | None = None
    time: np.ndarray | None = None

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


#: Property names a .ply / .pcd may give the intensity (the first present is used).
INTENSITY_NAMES = ("intensity", "intensities", "remission", "reflectance")


#: Field names a .pcd / .ply / PointCloud2 may give the laser (ring) id (the first present is used).
RING_NAMES = ("ring", "channel", "laser_number", "laser_id")
#: Field names a .pcd / .ply / PointCloud2 may give the per-point time (the first present is used): Velodyne's
#: ROS driver ``time`` (s since the sweep began), Ouster's ``t`` (ns since the frame began), Hesai's and
#: others' ``timestamp`` (absolute s or ns), Livox's ``offset_time`` (ns).
TIME_NAMES = ("t", "time", "timestamp", "offset_time", "time_offset", "stamp")


def read_cloud(path) -> Cloud:
    """Read any supported point-cloud file (a local path, or a remote one from :func:`lidpm_data.storage.as_path`:
    the same decoders read its bytes)."""
    path = as_path(path) if isinstance(path, str) else path
    fmt = cloud_format(path)
    if not path.is_file():
        raise DataError(path, "file does not exist")
    if fmt == "kitti":
        pts = read_bin(path, 4)
        return Cloud(pts[:, :3].copy(), pts[:, 3].copy())
    if fmt == "nuscenes":
        pts = read_bin(path, 5)
        return Cloud(pts[:, :3].copy(), pts[:, 3].copy(), _ring(path, pts[:, 4]))
    if fmt == "npy":
        with path.open("rb") as fh:
            return _read_npy(path, fh)
    from .plypcd import decode_pcd, decode_ply

    cols = (decode_ply if fmt == "ply" else decode_pcd)(path, path.read_bytes())
    return cloud_from_fields(path, cols, "property" if fmt == "ply" else "field")


def cloud_from_fields(path, cols: dict[str, np.ndarray], what: str = "field") -> Cloud:
    """A :class:`Cloud` from named per-point columns (a PLY's properties, a PCD's or a PointCloud2's fields):
    x, y, z, and where present intensity (:data:`INTENSITY_NAMES`), ring (or ``channel``), label and time
    (:data:`TIME_NAMES`, in any common unit: :func:`point_times`)."""
    missing = [c for c in "xyz" if c not in cols or cols[c].ndim != 1]
    if missing:
        raise DataError(path, f"no {', '.join(missing)} {what} (found "
                              f"{', '.join(k for k in cols if not k.startswith('_pad')) or 'none'})")
    with np.errstate(over="ignore", invalid="ignore"):  # float64 beyond float32: inf, refused below
        xyz = np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float32)
    check_coordinates(path, xyz)
    inten = next((cols[k] for k in INTENSITY_NAMES if k in cols and cols[k].ndim == 1), None)
    if inten is not None:
        inten = _finite_column(path, inten, "intensity")
    ring_name = next((k for k in RING_NAMES if k in cols and cols[k].ndim == 1), None)
    ring = _ring(path, cols[ring_name]) if ring_name else None
    label = _label(path, cols["label"]) if "label" in cols and cols["label"].ndim == 1 else None
    time_name = next((k for k in TIME_NAMES if k in cols and cols[k].ndim == 1), None)
    time = point_times(path, cols[time_name]) if time_name else None
    return Cloud(xyz, inten, ring, label, time)


def point_times(path, values: np.ndarray) -> np.ndarray | None:
    """Per-point times in seconds since the middle of their span (float64), from values in any common unit:
    the unit (s, ms, us or ns) is the one that makes the span a plausible sweep, 2 ms to 1 s (the units are 1000
    apart, so one fits). None when every point has the same time (a driver that writes none); a span that fits
    no unit is a :class:`DataError` naming the file."""
    v = np.asarray(values).reshape(-1)
    if not len(v):
        return None
    if v.dtype.kind == "f" and not np.isfinite(v).all():
        raise DataError(path, f"{int((~np.isfinite(v)).sum())} of {len(v)} point times are NaN/Inf")
    if v.dtype.kind in "iu":  # integer nanoseconds since 1970 need int64 arithmetic before the float
        rel = (v.astype(np.int64) - np.int64(v.min())).astype(np.float64)
    else:
        rel = v.astype(np.float64) - float(v.min())
    span = float(rel.max())
    if span == 0:
        return None
    for unit in (1.0, 1e-3, 1e-6, 1e-9):
        if 0.002 <= span * unit <= 1.0:
            return (rel - span / 2) * unit
    raise DataError(path, f"point times span {span:g} in the file's unit: no sweep in s, ms, us or ns "
                          "(expected 2 ms to 1 s)")


def _read_npy(path, fh) -> Cloud:
    """A 2-D numeric ``.npy`` array from an open binary file: its header is read and checked against the file's
    size before any data is read (a damaged header could otherwise ask numpy for terabytes, or print numpy's own
    warnings)."""
    import warnings

    from numpy.lib import format as npf

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. numpy's "created on Python 2" note
            version = npf.read_magic(fh)
            read = npf.read_array_header_1_0 if version == (1, 0) else npf.read_array_header_2_0
            shape, fortran, dtype = read(fh)
    except Exception as exc:  # noqa: BLE001 - numpy parses the header with ast / tokenize: any error
        text = str(exc).splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DataError(path, f"not a readable .npy array (header: {text[:120]})") from None
    offset = fh.tell()
    size = fh.seek(0, 2) - offset
    if len(shape) != 2 or shape[1] < 3:
        raise DataError(path, f"array of shape {shape}; expected N x 3 or more columns")
    if dtype.hasobject or dtype.kind not in "fiu":
        raise DataError(path, f"array of dtype {dtype}; expected numbers (float or integer)")
    need = shape[0] * shape[1] * dtype.itemsize
    if size != need:
        raise DataError(path, f"{'truncated' if size < need else 'extra bytes'}: the .npy header announces "
                              f"{shape} {dtype} ({need} bytes), the file holds {size}")
    fh.seek(offset)
    arr = np.frombuffer(fh.read(need), dtype=dtype).reshape(shape, order="F" if fortran else "C")
    with np.errstate(over="ignore", invalid="ignore"):
        xyz = np.ascontiguousarray(arr[:, :3], dtype=np.float32)
    check_coordinates(path, xyz)
    inten = _finite_column(path, arr[:, 3], "intensity") if arr.shape[1] > 3 else None
    ring = _ring(path, arr[:, 4]) if arr.shape[1] > 4 else None
    return Cloud(xyz, inten, ring)


def _finite_column(path: Path, values: np.ndarray, what: str) -> np.ndarray:
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.asarray(values).reshape(-1).astype(np.float32)
    bad = ~np.isfinite(out)
    if bad.any():
        raise DataError(path, f"{int(bad.sum())} of {len(out)} points have a NaN/Inf or out-of-range {what}")
    return out


def _ring(path: Path, values: np.ndarray) -> np.ndarray:
    """Ring ids: whole numbers in 0..65535 (a lidar has at most a few hundred beams)."""
    v = np.asarray(values).reshape(-1)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(v) & (v >= 0) & (v <= 65535) & (v == np.round(v)) if v.dtype.kind == "f" else \
            (v >= 0) & (v <= 65535)
    if not ok.all():
        raise DataError(path, f"{int((~ok).sum())} of {len(v)} ring ids are not whole numbers in 0..65535")
    return v.astype(np.int32)


def _label(path: Path, values: np.ndarray) -> np.ndarray:
    """SemanticKITTI labels (32 bits; a PLY stores them as int32, so negative values are the same bits)."""
    v = np.asarray(values).reshape(-1)
    if v.dtype.kind == "f":
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(v) & (v == np.round(v)) & (v >= -(1 << 31)) & (v < (1 << 32))
        if not ok.all():
            raise DataError(path, f"{int((~ok).sum())} of {len(v)} labels are not 32-bit integers")
        v = v.astype(np.int64)
    return (v.astype(np.int64) & 0xFFFF_FFFF).astype(np.uint32)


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
