"""A folder of posed ``.pcd`` files (the KTH DynamicMap benchmark's layout) as one drive (sequence ``00``).

The benchmark (KTH-RPL/DynamicMap_Benchmark, ``docs/data/index.md``) stores a drive as ``SEQ/pcd/NNNNNN.pcd``
(plus ``SEQ/gt_cloud.pcd``, its ground-truth map): each file's header ``VIEWPOINT tx ty tz qw qx qy qz`` is the
pose of the sensor (sensor -> world, quaternion scalar first), and the points are **already in the world frame**
(its extraction scripts transform every scan by its pose before writing it). This reader takes the folder or its
``pcd/`` subfolder; the ``.pcd`` files in natural name order are the scans (their numbers are the scan ids).

Points are given in the **sensor frame** either way: world-frame points (the benchmark's convention) are moved by
the inverse of their VIEWPOINT; files whose points are in the sensor frame (what PCL's ``sensor_origin_`` and
CloudCompare 2.12+ expect) are read as they are. ``frame="auto"`` (the default) tells which from the scan whose
VIEWPOINT is farthest from the world origin: its points surround its VIEWPOINT (world frame) or the origin
(sensor frame); where every VIEWPOINT is within :data:`JUDGE_MIN_M` of the origin it cannot tell and takes the
benchmark's world frame. ``frame="world"`` / ``"sensor"`` says it. The decision is in the drive's notes.

Poses: the VIEWPOINTs, relative to the first scan's (``pose_source`` "dataset (PCD VIEWPOINT)"). No per-point
times unless the files have a time field, no rings unless a ring field (recovered from the point order, as for any
folder), labels only from a ``label`` field. Note that the benchmark's KITTI and Argoverse 2 extractions write the
ground-truth dynamic flag (1 = dynamic) in the ``intensity`` field: it is read as the intensity.

``detect``: a folder of ``.pcd`` files (or its ``pcd/`` subfolder) where not every VIEWPOINT is the identity
(``0 0 0 1 0 0 0``); it comes before ``folder`` in the detection order, which reads such files unposed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import DataError
from ..formats import kitti
from ..formats.plypcd import IDENTITY_VIEWPOINT, MAX_HEADER, pcd_viewpoint
from ..formats.pointio import read_cloud
from ..storage import as_path
from .base import Dataset, Drive, DriveInfo, Scan, pose_matrix, quaternion_matrix, relative_to_first
from .folder import file_scan_ids, natural_key, point_count, scan_of_cloud

NAME = "posed-pcd"
OPTIONS = ("frame",)
FRAMES = ("auto", "world", "sensor")
#: ``frame: auto`` decides only from a scan whose VIEWPOINT is at least this far from the world origin (metres)
JUDGE_MIN_M = 2.0
#: bytes read first for a header (a longer header is read up to :data:`~lidpm_data.formats.plypcd.MAX_HEADER`)
HEAD_BYTES = 4096


def pcd_files(folder) -> list:
    """The ``.pcd`` files directly in ``folder``, in natural name order (hidden files skipped)."""
    if not folder.is_dir():
        return []
    return sorted((p for p in folder.iterdir() if p.name.lower().endswith(".pcd") and not p.name.startswith(".")
                   and p.is_file()), key=natural_key)


def scan_folder(root):
    """The folder holding the scans: ``root/pcd`` when it holds ``.pcd`` files, else ``root``."""
    root = as_path(root)
    sub = root / "pcd"
    return sub if pcd_files(sub) else root


def read_head(path) -> bytes:
    """The first bytes of a file, enough for its PCD header."""
    with path.open("rb") as f:
        head = f.read(HEAD_BYTES)
        if b"DATA " not in head:
            head += f.read(MAX_HEADER + 1024 - len(head))
    return head


def viewpoint(path) -> tuple[float, ...]:
    try:
        return pcd_viewpoint(path, read_head(path))
    except OSError as exc:
        raise DataError(path, f"cannot be read ({exc.strerror or exc})") from None


def viewpoint_pose(vp: tuple[float, ...]) -> np.ndarray:
    """The sensor -> world pose of a VIEWPOINT (tx ty tz qw qx qy qz)."""
    return pose_matrix(quaternion_matrix(*vp[3:]), vp[:3])


def _is_identity(vp) -> bool:
    return np.allclose(np.asarray(vp, np.float64), IDENTITY_VIEWPOINT, atol=1e-12)


def detect(root) -> bool:
    root = as_path(root)
    if not root.is_dir():
        return False
    for f in pcd_files(scan_folder(root)):
        try:
            if not _is_identity(viewpoint(f)):
                return True
        except DataError as exc:
            if "VIEWPOINT" in exc.problem:
                return True  # a posed folder with a bad file: the reader names it
    return False


@dataclass
class PosedPcdDrive(Drive):
    """The ``.pcd`` files of a folder; ``to_sensor[i]``: the world -> sensor pose of scan ``i`` when its points are
    in the world frame (None: already in the sensor frame)."""

    to_sensor: list = field(default_factory=list)

    def read(self, i: int) -> Scan:
        scan = scan_of_cloud(read_cloud(self.sources[i]))
        m = self.to_sensor[i] if self.to_sensor else None
        if m is not None:
            xyz = scan.xyz.astype(np.float64) @ m[:3, :3].T + m[:3, 3]
            scan = Scan(xyz, scan.intensity, scan.ring, scan.time, scan.labels)
        return scan

    def point_bound(self) -> int:
        return max((point_count(f) for f in self.sources), default=1)


def judge_frame(files: list, poses: np.ndarray, ids: list[str]) -> tuple[str, str]:
    """("world" or "sensor", why) for files whose points are in either frame (see the module docstring)."""
    dist = np.linalg.norm(poses[:, :3, 3], axis=1)
    k = int(np.argmax(dist))
    if dist[k] < JUDGE_MIN_M:
        return "world", (f"every VIEWPOINT within {JUDGE_MIN_M:g} m of the world origin: points taken as in the "
                         "world frame (the DynamicMap benchmark's convention; frame=sensor says otherwise)")
    xyz = read_cloud(files[k]).xyz.astype(np.float64)
    from_pose = float(np.median(np.linalg.norm(xyz - poses[k, :3, 3], axis=1)))
    from_origin = float(np.median(np.linalg.norm(xyz, axis=1)))
    frame = "world" if from_pose < from_origin else "sensor"
    return frame, (f"points judged in the {frame} frame: scan {ids[k]}'s points lie {from_pose:.1f} m (median) "
                   f"from its VIEWPOINT, {from_origin:.1f} m from the world origin")


def open_dataset(root, sequences: list[str] | None = None, frame: str | None = None) -> Dataset:
    root = as_path(root)
    frame = frame or "auto"
    if frame not in FRAMES:
        raise DataError(None, f"--frame {frame!r}: use {', '.join(FRAMES)}")
    folder = scan_folder(root)
    files = pcd_files(folder)
    if not files:
        raise DataError(folder, "no .pcd files here (a posed-pcd drive: a folder, or its pcd/ subfolder, of .pcd "
                                "files whose VIEWPOINT is the sensor pose)")
    found = kitti.select_sequences(["00"], sequences, root)
    vps = [viewpoint(f) for f in files]
    if all(_is_identity(v) for v in vps):
        raise DataError(folder, "every VIEWPOINT is the identity (0 0 0 1 0 0 0): the files hold no poses; read "
                                "them as a plain folder (--format folder, build --poses kiss-icp)")
    poses = np.stack([viewpoint_pose(v) for v in vps])
    ids = file_scan_ids(files)
    if frame == "auto":
        frame, why = judge_frame(files, poses, ids)
    else:
        why = f"points in the {frame} frame (frame={frame})"
    to_sensor = [np.linalg.inv(p) for p in poses] if frame == "world" else []
    first = read_cloud(files[0])  # what the files carry (every file of a drive is alike)
    name = folder.parent.name if folder != root else root.name
    info = DriveInfo(reader=NAME, name=str(name), pose_source="dataset (PCD VIEWPOINT)",
                     time_source="per point" if first.time is not None else "none",
                     ring_source="file (ring field)" if first.ring is not None else "recovered",
                     label_source="dataset (label field)" if first.label is not None else "none",
                     labels_mark_motion=first.label is not None,
                     notes=(why, "poses relative to the first scan's VIEWPOINT"))
    drives = {s: PosedPcdDrive(sequence=s, scan_ids=ids, info=info, path=folder, pose_array=relative_to_first(poses),
                               sources=files, to_sensor=to_sensor) for s in found}
    return Dataset(NAME, root, drives)
