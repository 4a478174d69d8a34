"""KITTI-360 raw Velodyne drives (Liao, Xie, Geiger) as drives.

Layout, the dataset's own under one root::

    ROOT/data_3d_raw/<drive>/velodyne_points/data/%010d.bin    float32 N x 4 (x, y, z, reflectance), velodyne frame
    ROOT/data_3d_raw/<drive>/velodyne_points/timestamps.txt   one date-time per frame: line k is frame k
    ROOT/data_poses/<drive>/poses.txt           frame index + 3x4 row-major: the IMU/GPS ("pose") frame -> world
    ROOT/data_poses/<drive>/cam0_to_world.txt   frame index + 4x4: the RECTIFIED camera 0 -> world
    ROOT/calibration/calib_cam_to_pose.txt      image_00: 3x4, the (unrectified) camera 0 -> pose frame
    ROOT/calibration/calib_cam_to_velo.txt      3x4, the (unrectified) camera 0 -> velodyne
    ROOT/calibration/perspective.txt            R_rect_00: unrectified -> rectified camera 0

The velodyne's pose is ``pose · T(cam0 -> pose) · inv(T(cam0 -> velo))`` (what kitti360Scripts' accumuLaser
accumulates the scans with). ``cam0_to_world`` is the rectified camera, ``pose · T(cam0 -> pose) ·
inv(R_rect_00)`` (kitti360Scripts' ``helpers/project.py``), so through it the velodyne's pose is ``cam0_to_world ·
R_rect_00 · inv(T(cam0 -> velo))``; on the real drive the two chains agree to the files' rounding (< 1 mm).
``poses.txt`` is read where it exists, ``cam0_to_world.txt`` otherwise; poses relative to the first kept frame.

Each ``data_3d_raw/<drive>`` with a ``velodyne_points/data`` folder is one drive: sequence id = the drive number
(``2013_05_28_drive_0000_sync`` -> ``00``), scan ids = the frame numbers (six digits; a frame above 999999 is
refused). Frames without a pose (KITTI-360 has none where the car stands still or the localisation failed) are
left out and counted in the drive's notes. The scans are raw (not motion compensated, unlike KITTI odometry):
time source ``swept``, deskewed from the azimuth. No per-scan labels (KITTI-360's semantics are on accumulated
clouds). Sensor: Velodyne HDL-64E. The store's ``calib_tr`` is velodyne -> rectified camera 0 (``R_rect_00 ·
inv(T(cam0 -> velo))``, KITTI odometry's ``Tr``) where ``perspective.txt`` exists.
"""

from __future__ import annotations

import posixpath
import re
from dataclasses import dataclass

import numpy as np

from ..errors import DataError
from ..formats import kitti
from ..storage import RemotePath, as_path, file_size
from .base import Dataset, Drive, DriveInfo, Scan, relative_to_first

NAME = "kitti360"
OPTIONS = ("scenes",)
SENSOR = "HDL-64E"

DRIVE_RE = re.compile(r"^\d{4}_\d{2}_\d{2}_drive_(\d+)_sync$")
FRAME_RE = re.compile(r"^(\d+)\.bin$")
#: the largest frame number a scan id holds (the store names scans with six digits)
MAX_FRAME = 999_999
#: how many left-out frames the note names
NAMED_LEFT_OUT = 10


def detect(root) -> bool:
    """A KITTI-360 root: a ``data_3d_raw/`` folder."""
    root = as_path(root)
    return root.is_dir() and (root / "data_3d_raw").is_dir()


# ----------------------------------------------------------------------------- side files
def _numbers(path, i: int, words: list[str], what: str) -> np.ndarray:
    try:
        vals = np.array([float(w) for w in words], np.float64)
    except ValueError:
        raise DataError(path, f"line {i}: not a number among {what}") from None
    if not np.isfinite(vals).all():
        raise DataError(path, f"line {i}: NaN/Inf among {what}")
    return vals


def _rigid(path, m: np.ndarray, what: str, tol: float = 1e-3) -> np.ndarray:
    """``m`` (4 x 4) when its rotation is one (orthonormal, determinant +1) within ``tol``."""
    r = m[:3, :3]
    if np.abs(r.T @ r - np.eye(3)).max() > tol or abs(np.linalg.det(r) - 1) > tol:
        raise DataError(path, f"{what} is not a rigid transform (its rotation is not orthonormal)")
    return m


def _pose_rows(path, numbers: int) -> dict[int, np.ndarray]:
    """``poses.txt`` (``numbers`` = 12: frame + 3x4) or ``cam0_to_world.txt`` (16: frame + 4x4) as
    {frame: 4 x 4}. A line that is not a frame index and that many numbers is refused with its number."""
    what = "frame index + 3x4 row-major pose" if numbers == 12 else "frame index + 4x4 pose"
    out: dict[int, np.ndarray] = {}
    for i, line in enumerate(path.read_text().splitlines(), 1):
        words = line.split()
        if not words:
            continue
        if len(words) != numbers + 1:
            raise DataError(path, f"line {i}: {len(words)} values, expected {numbers + 1} ({what})")
        if not words[0].isdigit():
            raise DataError(path, f"line {i}: frame index {words[0]!r} is not a whole number")
        vals = _numbers(path, i, words[1:], what)
        m = np.eye(4)
        m[: numbers // 4] = vals.reshape(-1, 4)
        out[int(words[0])] = m
    if not out:
        raise DataError(path, f"no poses (expected lines of {what})")
    return out


def _keyed(path) -> dict[str, list[str]]:
    """A calibration file's ``KEY: numbers`` lines as {key: words}."""
    out = {}
    for line in path.read_text().splitlines():
        key, sep, rest = line.partition(":")
        if sep:
            out[key.strip()] = rest.split()
    return out


def _required(path):
    if not path.is_file():
        raise DataError(path, "missing (the KITTI-360 calibration the velodyne's poses are made of)")
    return path


def _transform(path, words: list[str], what: str, prefix: str, suffix: str, numbers: str | None = None,
               ) -> np.ndarray:
    """The rigid 4 x 4 of a calibration's 12 numbers (3 x 4 row-major); a wrong count names ``prefix`` / ``suffix``
    in the message."""
    if len(words) != 12:
        raise DataError(path, f"{prefix}{len(words)} numbers, expected 12 (3x4 row-major{suffix})")
    m = np.eye(4)
    m[:3] = _numbers(path, 1, words, numbers or what).reshape(3, 4)
    return _rigid(path, m, what)


def cam0_to_pose(calib_dir) -> np.ndarray:
    """``calib_cam_to_pose.txt``'s ``image_00``: camera 0 -> the pose (IMU/GPS) frame, 4 x 4."""
    path = _required(calib_dir / "calib_cam_to_pose.txt")
    words = _keyed(path).get("image_00")
    if words is None:
        raise DataError(path, "no image_00 line (camera 0 -> pose frame)")
    return _transform(path, words, "image_00", "image_00: ", "")


def cam0_to_velo(calib_dir) -> np.ndarray:
    """``calib_cam_to_velo.txt``: camera 0 -> velodyne, 4 x 4 (one line of 12 numbers)."""
    path = _required(calib_dir / "calib_cam_to_velo.txt")
    return _transform(path, path.read_text().split(), "camera 0 -> velodyne", "", " camera 0 -> velodyne",
                      "the 3x4 transform")


def rect_00(calib_dir) -> np.ndarray:
    """``perspective.txt``'s ``R_rect_00`` (unrectified -> rectified camera 0) as a 4 x 4."""
    path = _required(calib_dir / "perspective.txt")
    words = _keyed(path).get("R_rect_00")
    if words is None:
        raise DataError(path, "no R_rect_00 line (camera 0's rectifying rotation)")
    if len(words) != 9:
        raise DataError(path, f"R_rect_00: {len(words)} numbers, expected 9 (3x3 row-major)")
    m = np.eye(4)
    m[:3, :3] = _numbers(path, 1, words, "R_rect_00").reshape(3, 3)
    return _rigid(path, m, "R_rect_00")


def velodyne_poses(root, drive: str) -> tuple[dict[int, np.ndarray] | None, str, object]:
    """({frame: velodyne -> world}, how they were made, the file) of a drive, from ``poses.txt`` (or, without
    it, ``cam0_to_world.txt``); ``(None, "none (...)", None)`` when the drive has neither."""
    folder, calib = root / "data_poses" / drive, root / "calibration"
    if (folder / "poses.txt").is_file():
        velo_to_pose = cam0_to_pose(calib) @ np.linalg.inv(cam0_to_velo(calib))
        rows = _pose_rows(folder / "poses.txt", 12)
        how = "dataset (poses.txt · T(cam0->pose) · inv(T(cam0->velo)), relative to the first)"
        return {f: p @ velo_to_pose for f, p in rows.items()}, how, folder / "poses.txt"
    if (folder / "cam0_to_world.txt").is_file():
        velo_to_rect = rect_00(calib) @ np.linalg.inv(cam0_to_velo(calib))
        rows = _pose_rows(folder / "cam0_to_world.txt", 16)
        how = "dataset (cam0_to_world.txt · R_rect_00 · inv(T(cam0->velo)), relative to the first)"
        return {f: p @ velo_to_rect for f, p in rows.items()}, how, folder / "cam0_to_world.txt"
    return None, f"none (no data_poses/{drive}/poses.txt or cam0_to_world.txt)", None


def read_timestamps(path) -> np.ndarray:
    """``timestamps.txt`` (one ``YYYY-MM-DD HH:MM:SS.fffffffff`` a line, line k = frame k) as float64 seconds
    (since 1970, read as UTC: only differences matter)."""
    lines = path.read_text().splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    try:
        ns = np.array([s.strip() for s in lines], dtype="datetime64[ns]")
    except ValueError:
        for i, s in enumerate(lines, 1):
            try:
                np.datetime64(s.strip(), "ns")
            except ValueError:
                raise DataError(path, f"line {i}: {s.strip()!r} is not a date-time (YYYY-MM-DD HH:MM:SS.f)") \
                    from None
        raise DataError(path, "not a list of date-times") from None
    if np.isnat(ns).any():
        raise DataError(path, f"line {int(np.flatnonzero(np.isnat(ns))[0]) + 1}: empty (no date-time)")
    return (ns - np.datetime64(0, "ns")).astype(np.int64) / 1e9


# ----------------------------------------------------------------------------- drives
@dataclass
class Kitti360Drive(Drive):
    """One KITTI-360 drive: the velodyne scans that have a pose (all of them where the drive has no poses)."""

    frames: tuple[int, ...] = ()

    def read(self, i: int) -> Scan:
        pts = kitti.read_bin(self.sources[i])
        return Scan(pts[:, :3], pts[:, 3])

    def point_bound(self) -> int:
        """The most points of any scan, from the file sizes (one listing on object storage)."""
        folder = self.sources[0].parent if self.sources else None
        if isinstance(folder, RemotePath):
            listed = {posixpath.basename(str(e["name"])): int(e.get("size") or 0)
                      for e in folder.fs.ls(folder._path, detail=True)}
            sizes = [listed.get(f.name, 0) for f in self.sources]
        else:
            sizes = [file_size(f) for f in self.sources]
        return max(max(sizes, default=0) // 16, 1)


def list_drives(root) -> dict[str, str]:
    """{sequence id: drive folder name} of the drives under ``root/data_3d_raw`` with velodyne scans, in
    sequence order."""
    raw = root / "data_3d_raw"
    found: dict[str, str] = {}
    for d in raw.iterdir():
        m = DRIVE_RE.match(d.name)
        if m is None or not (d / "velodyne_points" / "data").is_dir():
            continue
        seq = f"{int(m.group(1)):02d}"
        if seq in found:
            raise DataError(raw, f"drives {found[seq]} and {d.name} both have drive number {int(m.group(1))} "
                                 "(one sequence id each)")
        found[seq] = d.name
    if not found:
        raise DataError(raw, "no drive folders with scans (expected <YYYY_MM_DD>_drive_<NNNN>_sync/"
                             "velodyne_points/data/%010d.bin)")
    return dict(sorted(found.items(), key=lambda kv: int(kv[0])))


def open_drive(root, name: str, sequence: str) -> Kitti360Drive:
    root = as_path(root)
    velo = root / "data_3d_raw" / name / "velodyne_points"
    files = {}
    for p in (velo / "data").iterdir():
        m = FRAME_RE.match(p.name)
        if m is None:
            continue
        frame = int(m.group(1))
        if frame > MAX_FRAME:
            raise DataError(p, f"frame {frame} has more than six digits (scan ids are six; frames up to "
                               f"{MAX_FRAME} are read)")
        files[frame] = p
    if not files:
        raise DataError(velo / "data", "no scans (%010d.bin)")
    frames = sorted(files)
    poses, pose_how, pose_file = velodyne_poses(root, name)
    notes = []
    if poses is not None:
        missing = [f for f in frames if f not in poses]
        kept = [f for f in frames if f in poses]
        if not kept:
            covered = f"{min(poses):010d} ... {max(poses):010d}"
            raise DataError(pose_file, f"none of the {len(frames)} frames ({frames[0]:010d} ... "
                                               f"{frames[-1]:010d}) has a pose (poses cover {covered})")
        if missing:
            named = ", ".join(f"{f:010d}" for f in missing[:NAMED_LEFT_OUT])
            more = f", ... ({len(missing) - NAMED_LEFT_OUT} more)" if len(missing) > NAMED_LEFT_OUT else ""
            notes.append(f"{len(missing)} of {len(frames)} frames have no pose (left out): {named}{more}")
        frames = kept
    steps = np.diff(frames)
    if len(steps) and steps.max() > 1:
        gaps = steps[steps > 1]
        sizes = f"{int(gaps.min())}" if gaps.min() == gaps.max() else f"{int(gaps.min())}-{int(gaps.max())}"
        notes.append(f"frames are not consecutive ({len(gaps)} gap{'s' * (len(gaps) > 1)} of {sizes} frames): "
                     "deskewing takes each sweep's motion from the neighbouring scans over the time between them "
                     "(the mean velocity across the gap)")
    stamps = sweep = None
    ts = velo / "timestamps.txt"
    if ts.is_file():
        seconds = read_timestamps(ts)
        if frames[-1] >= len(seconds):
            raise DataError(ts, f"{len(seconds)} lines: frame {frames[-1]:010d} has no time (line k is frame k)")
        stamps = seconds[frames]
        consecutive = np.diff(seconds)
        consecutive = consecutive[consecutive > 0]
        sweep = float(np.median(consecutive)) if len(consecutive) else None  # every frame's line: one sweep apart
    else:
        notes.append("no velodyne_points/timestamps.txt: the scans have no times")
    calib = root / "calibration"
    tr = None
    if (calib / "perspective.txt").is_file() and (calib / "calib_cam_to_velo.txt").is_file():
        tr = rect_00(calib) @ np.linalg.inv(cam0_to_velo(calib))
    info = DriveInfo(reader=NAME, name=name, pose_source=pose_how, time_source="swept", ring_source="recovered",
                     label_source="none (KITTI-360's semantics are on accumulated clouds, not per raw scan)",
                     sensor=SENSOR, notes=tuple(notes))
    pose_array = None if poses is None else relative_to_first(np.stack([poses[f] for f in frames]))
    return Kitti360Drive(sequence=sequence, scan_ids=[f"{f:06d}" for f in frames], info=info, path=velo.parent,
                         pose_array=pose_array, stamps=stamps, calib_tr=tr, sources=[files[f] for f in frames],
                         frames=tuple(frames), sweep_seconds=sweep)


def open_dataset(root, sequences: list[str] | None = None, scenes: list[str] | None = None) -> Dataset:
    """The drives under a KITTI-360 root, restricted to ``sequences`` (ids) and ``scenes`` (drive folder names)."""
    root = as_path(root)
    drives = list_drives(root)
    if scenes is not None:
        unknown = [s for s in scenes if s not in drives.values()]
        if unknown:
            raise DataError(root / "data_3d_raw", f"no drive {', '.join(unknown)} (drives: "
                                                  f"{', '.join(drives.values())})")
        drives = {s: n for s, n in drives.items() if n in scenes}
    found = kitti.select_sequences(list(drives), sequences, root)
    return Dataset(NAME, root, {s: open_drive(root, drives[s], s) for s in found})
