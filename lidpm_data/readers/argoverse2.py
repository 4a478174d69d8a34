"""Argoverse 2 sensor logs (Wilson et al., NeurIPS 2021 Datasets and Benchmarks) as drives.

Layout of a log (the av2-api's; a root is one log folder or a split folder of them)::

    LOG/sensors/lidar/<timestamp_ns>.feather        x, y, z (float16, EGO frame, motion compensated to the
                                                    sweep's stamp), intensity u8, laser_number u8, offset_ns i32
    LOG/city_SE3_egovehicle.feather                 timestamp_ns, qw, qx, qy, qz, tx_m, ty_m, tz_m (ego -> city)
    LOG/calibration/egovehicle_SE3_sensor.feather   sensor_name, qw, qx, qy, qz, tx_m, ty_m, tz_m (sensor -> ego)

Quaternions are scalar first (qw, qx, qy, qz), as the av2-api reads them. A sweep merges two VLP-32C: laser
numbers 0-31 are the ``up_lidar``'s, 32-63 the ``down_lidar``'s (mounted upside down, tilted). The drive
contract wants points in a sensor frame, so **the scan's frame is the up_lidar's**: each sweep's points go from
the ego frame to it (``inv(egovehicle_SE3_up_lidar)``), its pose is ``city_SE3_egovehicle(stamp) ·
egovehicle_SE3_up_lidar`` (the ego pose with exactly the sweep's stamp, else a :class:`DataError` naming the file
and stamp; poses relative to the first sweep), ``Scan.origins`` = the up_lidar's origin and the down_lidar's in
that frame, ``Scan.lidar`` = 0 / 1 by laser number, ``Scan.ring`` = the laser number (0-63), ``Scan.time`` =
``offset_ns`` in seconds since the sweep's stamp (its start), kept for reference: the sweeps are already
motion compensated (time source ``compensated``: never deskewed again). Intensity as the files have it (0-255).
No per-point labels (``annotations.feather`` holds 3D boxes). Read with pyarrow (installed with rerun-sdk).

A log is one sequence; a split folder's logs are sequences ``00``, ``01``, ... in sorted log id order; the drive's
name is the log id (``--scenes`` picks logs by id).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from ..errors import DataError
from ..formats import kitti
from ..storage import RemotePath, as_path
from .base import Dataset, Drive, DriveInfo, Scan, check_xyz, pose_matrix, quaternion_matrix, relative_to_first

NAME = "argoverse2"
OPTIONS = ("scenes",)
SENSOR = "2x VLP-32C"
LIDARS = ("up_lidar", "down_lidar")
#: laser numbers from this one on are the down_lidar's
DOWN_FIRST_LASER = 32
N_LASERS = 64

SWEEP_RE = re.compile(r"^(\d+)\.feather$")
POSE_COLUMNS = ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
SWEEP_COLUMNS = ("x", "y", "z", "intensity", "laser_number", "offset_ns")


# ----------------------------------------------------------------------------- feather
def read_feather(path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The named columns of a Feather (Arrow IPC) file as numpy arrays (only those are read); a
    :class:`DataError` naming the file when it is missing, unreadable (truncated, not Feather) or lacks a
    column."""
    try:
        import pyarrow as pa
        import pyarrow.feather as feather
    except ImportError:  # pragma: no cover - pyarrow comes with rerun-sdk
        raise DataError(path, "reading Argoverse 2 needs pyarrow (pip install pyarrow)") from None

    def read(cols):
        if isinstance(path, RemotePath):
            with path.open("rb") as f:
                return feather.read_table(f, columns=cols)
        return feather.read_table(str(path), columns=cols, memory_map=True)

    try:
        try:
            table = read(list(columns))
        except FileNotFoundError:
            raise
        except (pa.ArrowException, KeyError, ValueError):  # a missing column, or a file that cannot be read
            table = read(None)
            missing = [c for c in columns if c not in table.column_names]
            if not missing:
                raise
            raise DataError(path, f"no column {', '.join(missing)} (columns: {', '.join(table.column_names)})") \
                from None
        arrays = {c: table.column(c).to_numpy() for c in columns}
    except DataError:
        raise
    except FileNotFoundError:
        raise DataError(path, "file does not exist") from None
    except (pa.ArrowException, KeyError, ValueError, OSError) as exc:
        if isinstance(exc, OSError) and not isinstance(exc, pa.ArrowException) and exc.errno is not None:
            raise  # the machine's refusal (permissions, a full disk): the command line reports it
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0].split(". ")[0].rstrip(".")
        raise DataError(path, f"not a readable Feather file (truncated or damaged?): {first}") from None
    return arrays


def _se3(path, cols: dict[str, np.ndarray], row: int, what: str) -> np.ndarray:
    vals = np.array([cols[c][row] for c in POSE_COLUMNS], np.float64)
    if not np.isfinite(vals).all():
        raise DataError(path, f"{what}: NaN/Inf in the pose")
    try:
        rot = quaternion_matrix(*vals[:4])
    except DataError as exc:
        raise DataError(path, f"{what}: {exc.problem}") from None
    return pose_matrix(rot, vals[4:])


def sensor_poses(log) -> dict[str, np.ndarray]:
    """``calibration/egovehicle_SE3_sensor.feather`` as {sensor_name: sensor -> ego 4 x 4}."""
    path = log / "calibration" / "egovehicle_SE3_sensor.feather"
    cols = read_feather(path, ("sensor_name", *POSE_COLUMNS))
    names = [str(n) for n in cols["sensor_name"]]
    out = {n: _se3(path, cols, i, n) for i, n in enumerate(names)}
    missing = [n for n in LIDARS if n not in out]
    if missing:
        raise DataError(path, f"no {' / '.join(missing)} row (sensors: {', '.join(names) or 'none'})")
    return out


def ego_poses(log, stamps: list[int]) -> np.ndarray:
    """(S, 4, 4) ego -> city at exactly each of ``stamps`` (ns) from ``city_SE3_egovehicle.feather``."""
    path = log / "city_SE3_egovehicle.feather"
    cols = read_feather(path, ("timestamp_ns", *POSE_COLUMNS))
    ts = np.asarray(cols["timestamp_ns"], np.int64)
    order = np.argsort(ts, kind="stable")
    ts_sorted = ts[order]
    out = []
    for s in stamps:
        k = int(np.searchsorted(ts_sorted, s))
        if k == len(ts_sorted) or ts_sorted[k] != s:
            raise DataError(path, f"no ego pose at the sweep's stamp {s} (sensors/lidar/{s}.feather; the "
                                  f"{len(ts)} poses span {ts_sorted[0] if len(ts) else '-'} ... "
                                  f"{ts_sorted[-1] if len(ts) else '-'})")
        out.append(_se3(path, cols, int(order[k]), f"timestamp {s}"))
    return np.stack(out)


# ----------------------------------------------------------------------------- drives
def is_log(folder) -> bool:
    return folder.is_dir() and (folder / "sensors" / "lidar").is_dir()


def _subfolders(root) -> list:
    """The entries of ``root`` that may be log folders: names without a dot (log ids have none; a folder of
    clouds costs no look-up per file, which on object storage is a request each)."""
    return [d for d in root.iterdir() if "." not in d.name]


def detect(root) -> bool:
    """An Argoverse 2 log (``sensors/lidar/``) or a folder of them."""
    root = as_path(root)
    if not root.is_dir():
        return False
    return is_log(root) or any(is_log(d) for d in _subfolders(root))


@dataclass
class Argoverse2Drive(Drive):
    """One log: its lidar sweeps in stamp order, in the up_lidar's frame."""

    up_from_ego: np.ndarray | None = None  # (4, 4) inv(egovehicle_SE3_up_lidar)
    origins: np.ndarray | None = None  # (2, 3) the up_lidar's and down_lidar's origins in the up_lidar frame

    def read(self, i: int) -> Scan:
        path = self.sources[i]
        cols = read_feather(path, SWEEP_COLUMNS)
        xyz = np.stack([cols[c] for c in ("x", "y", "z")], axis=1)
        if not np.issubdtype(xyz.dtype, np.floating):
            raise DataError(path, f"x, y, z are {xyz.dtype}, expected floats")
        ego = xyz.astype(np.float64)
        check_xyz(path, ego)
        laser = np.asarray(cols["laser_number"]).astype(np.int64)
        bad = (laser < 0) | (laser >= N_LASERS)
        if bad.any():
            raise DataError(path, f"{int(bad.sum())} points have a laser_number outside 0..{N_LASERS - 1} "
                                  f"(e.g. {int(laser[bad][0])})")
        up = ego @ self.up_from_ego[:3, :3].T + self.up_from_ego[:3, 3]
        return Scan(up, np.asarray(cols["intensity"], np.float32), ring=laser,
                    time=np.asarray(cols["offset_ns"], np.float64) * 1e-9, origins=self.origins,
                    lidar=(laser >= DOWN_FIRST_LASER).astype(np.uint8))

    def point_bound(self) -> int:
        """The most rows of any sweep (one column read a file); an unreadable sweep counts none here and is
        refused when the scan is read (``build --skip-bad`` records it bad)."""
        def rows(f) -> int:
            try:
                return len(read_feather(f, ("laser_number",))["laser_number"])
            except DataError:
                return 0

        return max(max((rows(f) for f in self.sources), default=0), 1)


def sweep_files(log) -> dict[int, object]:
    """{stamp ns: file} of a log's ``sensors/lidar/<timestamp_ns>.feather`` sweeps."""
    lidar = log / "sensors" / "lidar"
    out = {int(m.group(1)): p for p in lidar.iterdir() if (m := SWEEP_RE.match(p.name))}
    if not out:
        raise DataError(lidar, "no sweeps (<timestamp_ns>.feather)")
    return dict(sorted(out.items()))


def open_log(log, sequence: str) -> Argoverse2Drive:
    log = as_path(log)
    files = sweep_files(log)
    stamps = list(files)
    sensors = sensor_poses(log)
    ego_up, ego_down = sensors["up_lidar"], sensors["down_lidar"]
    up_from_ego = np.linalg.inv(ego_up)
    down_origin = (up_from_ego @ ego_down)[:3, 3]
    poses = relative_to_first(ego_poses(log, stamps) @ ego_up[None])
    notes = (f"scan frame: up_lidar (points moved from the ego frame with egovehicle_SE3_sensor); down_lidar's origin "
             f"in it: ({down_origin[0]:.3f}, {down_origin[1]:.3f}, {down_origin[2]:.3f}) m",
             "rings: laser_number 0-31 up_lidar, 32-63 down_lidar (Scan.lidar); offset_ns kept as Scan.time")
    info = DriveInfo(reader=NAME, name=log.name,
                     pose_source="dataset (city_SE3_egovehicle at the sweep's stamp · egovehicle_SE3_sensor "
                                 "up_lidar)",
                     time_source="compensated", ring_source="file (laser_number)",
                     label_source="none (annotations.feather holds 3D boxes, no per-point labels)",
                     sensor=SENSOR, lidars=LIDARS, notes=notes)
    return Argoverse2Drive(sequence=sequence, scan_ids=[f"{i:06d}" for i in range(len(stamps))], info=info,
                           path=log, pose_array=poses, stamps=np.asarray(stamps, np.int64) * 1e-9,
                           sources=list(files.values()), up_from_ego=up_from_ego,
                           origins=np.stack([np.zeros(3), down_origin]))


def list_logs(root) -> list:
    """The log folders of a root: itself when it is a log, else its sub-folders that are, in id order."""
    root = as_path(root)
    if is_log(root):
        return [root]
    logs = sorted((d for d in _subfolders(root) if is_log(d)), key=lambda d: d.name)
    if not logs:
        raise DataError(root, "no Argoverse 2 log here (expected LOG/sensors/lidar/<timestamp_ns>.feather, or a "
                              "folder of such logs)")
    return logs


def open_dataset(root, sequences: list[str] | None = None, scenes: list[str] | None = None) -> Dataset:
    """The logs under ``root`` restricted to ``sequences`` (ids) and ``scenes`` (log ids)."""
    root = as_path(root)
    logs = {f"{k:02d}": d for k, d in enumerate(list_logs(root))}
    if scenes is not None:
        names = [d.name for d in logs.values()]
        unknown = [s for s in scenes if s not in names]
        if unknown:
            raise DataError(root, f"no log {', '.join(unknown)} (logs: {', '.join(names)})")
        logs = {s: d for s, d in logs.items() if d.name in scenes}
    found = kitti.select_sequences(list(logs), sequences, root)
    return Dataset(NAME, root, {s: open_log(logs[s], s) for s in found})
