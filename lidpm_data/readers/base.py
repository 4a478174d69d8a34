"""The drive contract: what every reader gives and everything downstream reads.

A **dataset** is a set of **drives** (sequences). A drive is an ordered sequence of scans; each :class:`Scan`
has xyz in the sensor frame and, where the data has them, intensity, ring ids, per-point times and per-point
labels. The drive has the sensor pose of every scan in one world frame (or none: ``build --poses kiss-icp``
estimates them), the scans' times, and the sensor's beam table when the dataset states it. A :class:`DriveInfo`
says where each of these came from; the store records it per sequence and ``info`` / ``check`` show it.

Conventions every reader keeps:

- ``xyz``: float32 (N, 3) metres in the frame of the sensor at the scan's pose time (``Drive.poses()[i]`` maps
  it to the world). Readers of datasets whose points are in a vehicle frame (Argoverse 2) move them to the
  sensor frame, so ray origins are the frame's origin (``Scan.origins`` where a scan merges several lidars).
- ``ring``: int16 (N,) laser ids as the data numbers them (any order; -1 = unknown), or None.
- ``time``: float64 (N,) seconds since the scan's pose time (negative before it), or None.
- ``labels``: uint32 (N,) SemanticKITTI ids (semantic in the low 16 bits, instance in the high 16 bits); a
  dataset with another label set maps it (its reader says how in ``DriveInfo.label_source``); 0 = unlabelled.
- Drives are picklable and small (paths and tables, no points): tasks on other processes or machines call
  :meth:`Drive.read` themselves.

Readers read local paths and fsspec URLs (:func:`lidpm_data.storage.as_path`) through the same code: whatever
they decide from side files (a declared instantaneous scanner, a calibration) is in their :class:`DriveInfo`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import DataError

#: How a drive's scans relate to the sensor's motion: ``per point`` (each point has its time: deskewing uses
#: it), ``swept`` (the dataset says the scans are as measured over a turn but gives no times: deskewing takes
#: them from the azimuth), ``compensated`` (already motion compensated by the dataset: never deskewed again),
#: ``instantaneous`` (declared measured at one instant, as simulators do), ``none`` (nothing said: judged from
#: the scans).
TIME_SOURCES: tuple[str, ...] = ("per point", "swept", "compensated", "instantaneous", "none")


@dataclass
class Scan:
    """One scan as a reader gives it (see the module docstring for the frames and units)."""

    xyz: np.ndarray
    intensity: np.ndarray | None = None
    ring: np.ndarray | None = None
    time: np.ndarray | None = None
    labels: np.ndarray | None = None
    #: (L, 3) float64: the origin of each lidar whose points the scan merges, in the scan's frame (rows of
    #: ``lidar``); None: one lidar at the origin
    origins: np.ndarray | None = None
    lidar: np.ndarray | None = None  # (N,) uint8 index into ``origins``

    def __post_init__(self) -> None:
        self.xyz = np.ascontiguousarray(np.asarray(self.xyz)[:, :3], np.float32)
        n = len(self.xyz)
        for name, dtype in (("intensity", np.float32), ("ring", np.int16), ("time", np.float64),
                            ("labels", np.uint32), ("lidar", np.uint8)):
            v = getattr(self, name)
            if v is None:
                continue
            v = np.asarray(v).reshape(-1)
            if len(v) != n:
                raise DataError(None, f"{len(v)} {name} values for {n} points")
            setattr(self, name, v.astype(dtype, copy=False))

    def __len__(self) -> int:
        return len(self.xyz)

    def as_kitti(self) -> np.ndarray:
        """float32 (N, 4): x, y, z, intensity (0 where the scan has none)."""
        out = np.zeros((len(self), 4), np.float32)
        out[:, :3] = self.xyz
        if self.intensity is not None:
            out[:, 3] = self.intensity
        return out


@dataclass(frozen=True)
class DriveInfo:
    """Where a drive's parts come from (recorded per sequence by the build, shown by ``check`` and ``info``)."""

    reader: str  # the reader's name (``semantickitti``, ``folder``, ``nuscenes``, ...)
    name: str  # the drive's own name in its dataset (``scene-0061``, ``2013_05_28_drive_0000_sync``, a folder)
    pose_source: str  # "dataset (...)" with what the poses are made of, or "none (...)" with what was looked for
    time_source: str  # one of TIME_SOURCES
    ring_source: str  # "file (...)" when the data numbers the lasers, else "recovered"
    label_source: str  # "dataset (...)" with the label set and its mapping, or "none"
    #: the labels say which points were moving (SemanticKITTI's 252-259): the ``labels`` map rule is enough; a
    #: label set that marks only what *can* move (nuScenes, Waymo) is completed by visibility
    labels_mark_motion: bool = False
    sensor: str | None = None  # the sensor's name when the dataset states it
    lidars: tuple[str, ...] = ()  # the lidars merged into each scan (Argoverse 2: up_lidar, down_lidar)
    notes: tuple[str, ...] = ()  # what the reader decided from side files or left out ("3 frames without a pose")

    def __post_init__(self) -> None:
        if self.time_source not in TIME_SOURCES:
            raise ValueError(f"time_source {self.time_source!r}: one of {', '.join(TIME_SOURCES)}")

    def record(self) -> dict:
        return {"reader": self.reader, "name": self.name, "pose_source": self.pose_source,
                "time_source": self.time_source, "ring_source": self.ring_source, "label_source": self.label_source,
                "labels_mark_motion": self.labels_mark_motion, "sensor": self.sensor, "lidars": list(self.lidars),
                "notes": list(self.notes)}


@dataclass
class Drive:
    """One drive (a sequence of scans) of a dataset. Readers subclass it and implement :meth:`read` and
    :meth:`point_bound`; they fill the fields at opening (cheap: listings and small tables, no points)."""

    sequence: str  # the store's sequence id (two or more digits)
    scan_ids: list[str]  # one name per scan (six digits in the store's runs and trees)
    info: DriveInfo
    path: object = None  # where the drive is (for messages): a Path or RemotePath
    pose_array: np.ndarray | None = None  # (S, 4, 4) float64 sensor -> world, or None
    stamps: np.ndarray | None = None  # (S,) float64 seconds of each scan's pose time, or None
    calib_tr: np.ndarray | None = None  # KITTI's velodyne -> camera-0 Tr (trees written from the store keep it)
    beam_table: object = None  # a lidpm_data.sensors.Sensor when the dataset states the beam table
    sources: list = field(default_factory=list)  # per scan: the file it is read from (messages, records)
    #: seconds one sweep (one turn) lasts, where the reader knows it (a drive whose scans are not consecutive: the
    #: steps between its stamps are not a sweep); None: the median step between the stamps
    sweep_seconds: float | None = None

    def __len__(self) -> int:
        return len(self.scan_ids)

    @property
    def has_labels(self) -> bool:
        return not self.info.label_source.startswith("none")

    @property
    def has_poses(self) -> bool:
        return self.pose_array is not None

    def poses(self) -> np.ndarray | None:
        """(S, 4, 4) sensor -> world poses (float64), or None when the dataset has none."""
        return None if self.pose_array is None else np.asarray(self.pose_array, np.float64)

    def source(self, i: int):
        """The file scan ``i`` is read from (for messages and records)."""
        return self.sources[i] if self.sources else self.path

    def scan_period(self) -> float | None:
        """Seconds one sweep lasts: what the reader says (:attr:`sweep_seconds`), else the median step between the
        stamps of consecutive scans, or None without stamps."""
        if self.sweep_seconds is not None:
            return float(self.sweep_seconds)
        if self.stamps is None or len(self.stamps) < 2:
            return None
        step = np.diff(np.asarray(self.stamps, np.float64))
        step = step[step > 0]
        return float(np.median(step)) if len(step) else None

    def read(self, i: int) -> Scan:  # pragma: no cover - every reader implements it
        raise NotImplementedError

    def read_nonempty(self, i: int) -> Scan:
        """:meth:`read`, refusing a scan without points (a :class:`DataError` naming its file): what ``build``
        and ``check`` read."""
        scan = self.read(i)
        if len(scan) == 0:
            raise DataError(self.source(i), "empty scan (0 bytes, no points)")
        return scan

    def point_bound(self) -> int:
        """At least the number of points of any scan (the store's row width); readers answer from file sizes
        or headers where they can."""
        return max((len(self.read(i)) for i in range(len(self))), default=1)


@dataclass
class Dataset:
    """The drives a reader found under a root: ``sequences`` in order, :meth:`open` one of them."""

    reader: str
    root: object
    drives: dict[str, Drive]

    @property
    def sequences(self) -> list[str]:
        return list(self.drives)

    def open(self, sequence: str) -> Drive:
        return self.drives[sequence]


def check_xyz(where, xyz: np.ndarray) -> np.ndarray:
    """Refuse non-finite and absurd coordinates (the formats' shared check) and return float32 (N, 3)."""
    from ..formats.kitti import check_coordinates

    xyz = np.asarray(xyz)
    check_coordinates(where, xyz[:, :3])
    return np.ascontiguousarray(xyz[:, :3], np.float32)


def pose_matrix(rotation: np.ndarray, translation) -> np.ndarray:
    """A 4 x 4 pose from a 3 x 3 rotation and a translation."""
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = np.asarray(translation, np.float64).reshape(3)
    return out


def quaternion_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    """The rotation of the unit quaternion (w, x, y, z) (normalised first; scalar first, as nuScenes and
    Argoverse 2 store it)."""
    q = np.array([w, x, y, z], np.float64)
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or norm < 1e-9:
        raise DataError(None, f"quaternion {q.tolist()} has no rotation")
    w, x, y, z = q / norm
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def relative_to_first(poses: np.ndarray) -> np.ndarray:
    """Poses in the frame of the first one (the store's world: the first scan's sensor frame), float64."""
    poses = np.asarray(poses, np.float64)
    return np.linalg.inv(poses[0])[None] @ poses if len(poses) else poses
