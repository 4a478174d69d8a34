"""Waymo Open Dataset v2 (parquet components) as drives: the TOP lidar's range images, one drive per segment.

Layout (the v2 perception release; each component a folder of ``<segment>.parquet`` files)::

    lidar/               range images per laser and frame: ``[LiDARComponent].range_image_return{1,2}.values``
                         (float32, flattened (H, W, 4): range m, intensity, elongation, is_in_nlz) and ``.shape``
    lidar_calibration/   per laser: ``[LiDARCalibrationComponent].extrinsic.transform`` (16 doubles, row major,
                         lidar -> vehicle) and ``.beam_inclination.values`` (radians, bottom row first) or
                         ``.min`` / ``.max`` (uniform rows)
    vehicle_pose/        per frame: ``[VehiclePoseComponent].world_from_vehicle.transform`` (16 doubles)
    lidar_pose/          optional, TOP lidar only: ``[LiDARPoseComponent].range_image_return1`` (float32
                         (H, W, 6): roll, pitch, yaw, x, y, z of world_from_vehicle at each pixel's own time)
    lidar_segmentation/  optional, TOP lidar only, some frames: ``[LiDARSegmentationLabelComponent]
                         .range_image_return{1,2}`` (int32 (H, W, 2): instance id, semantic class)

Rows are keyed by ``key.segment_context_name``, ``key.frame_timestamp_micros`` and ``key.laser_name`` (TOP = 1).

**Range image -> points** (the published convention of Waymo's ``range_image_utils``): row ``r`` has inclination
``reversed(beam_inclination)[r]`` (row 0 = the highest beam; uniform rows: ``min + (i + 0.5) / H * (max - min)``
for ``i = H - 1 - r``); column ``c`` of a W-wide image has azimuth ``pi - 2 pi (c + 0.5) / W - atan2(E[1, 0],
E[0, 0])`` in the lidar frame (E: the extrinsic), i.e. column 0 points backwards in the *vehicle* frame and the
columns turn clockwise seen from above. A pixel with range > 0 is the lidar-frame point ``range * (cos az cos inc,
sin az cos inc, sin inc)``: this reader computes it directly in the lidar (sensor) frame (Waymo's tools move it to
the vehicle frame with E; the sensor frame is that point moved back by inv(E), computed without the round trip).

**Poses**: ``world_from_vehicle(frame) @ E`` (lidar -> world), relative to the first frame (Waymo's world frame
has large coordinates). Waymo's frame timestamp is the start of the TOP lidar's sweep and the frame pose is
"roughly the middle of the frame": ``Drive.stamps`` are the timestamps plus half the median frame period.

**Per-pixel poses** (``lidar_pose/``, where present): each pixel was measured at its own time while the car moved;
a point in the vehicle frame at its pixel's pose ``P_px`` is moved to the world and back into the frame's vehicle
pose ``P_f`` (what Waymo's ``extract_point_cloud_from_range_image`` does with ``pixel_pose`` and ``frame_pose``),
then into the lidar frame: ``p = inv(P_f E) @ P_px @ E @ p_lidar``. The scans are then motion compensated
(``time_source`` "compensated": never deskewed again). Without per-pixel poses the points are as the lidar measured
them over its sweep: ``time_source`` "swept" (deskewing, when the build asks, takes the times from the azimuth).
The per-pixel rotation is Waymo's 3-2-1 Euler ``Rz(yaw) Ry(pitch) Rx(roll)``. The pose images are float32 world
coordinates: a few kilometres from the world origin they round to a quarter millimetre (measured on a synthetic
sweep 5 km out: 0.26 mm; 0.012 mm at 200 m).

**Labels**: the 23 Waymo segmentation classes mapped to SemanticKITTI ids (:data:`WAYMO_TO_KITTI`), the instance
id in the high 16 bits. Waymo labels what *can* move (a parked car is a car): ``labels_mark_motion`` False, so the
build's visibility rule decides what moved (:data:`CAN_MOVE` lists the classes that can). Waymo labels only some
frames (2 Hz): the others read as unlabelled (0). The ``is_in_nlz`` channel is not used (no-label-zone points
are kept).

Options: ``scenes`` (segment names, a list or a comma-separated string; default all, sorted: sequence ``00`` is
the first segment) and ``second_return`` (True: the second returns are appended, same rows and labels channel).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import DataError
from ..storage import RemotePath, as_path
from .base import Dataset, Drive, DriveInfo, Scan, relative_to_first

NAME = "waymo"
OPTIONS = ("scenes", "second_return")

TOP = 1  # key.laser_name of the TOP lidar
KEY_SEGMENT, KEY_TIME, KEY_LASER = "key.segment_context_name", "key.frame_timestamp_micros", "key.laser_name"
LIDAR = "[LiDARComponent].range_image_return{}"
LIDAR_POSE = "[LiDARPoseComponent].range_image_return1"
SEGMENTATION = "[LiDARSegmentationLabelComponent].range_image_return{}"
EXTRINSIC = "[LiDARCalibrationComponent].extrinsic.transform"
INCLINATION = "[LiDARCalibrationComponent].beam_inclination"
VEHICLE_POSE = "[VehiclePoseComponent].world_from_vehicle.transform"

#: Waymo segmentation class -> SemanticKITTI id (name: why, where the classes differ)
WAYMO_TO_KITTI: dict[int, int] = {
    0: 0,     # UNDEFINED -> unlabeled
    1: 10,    # CAR -> car
    2: 18,    # TRUCK -> truck
    3: 13,    # BUS -> bus
    4: 20,    # OTHER_VEHICLE -> other-vehicle
    5: 32,    # MOTORCYCLIST -> motorcyclist
    6: 31,    # BICYCLIST -> bicyclist
    7: 30,    # PEDESTRIAN -> person
    8: 81,    # SIGN -> traffic-sign
    9: 99,    # TRAFFIC_LIGHT -> other-object (SemanticKITTI has no traffic light)
    10: 80,   # POLE -> pole
    11: 99,   # CONSTRUCTION_CONE -> other-object
    12: 11,   # BICYCLE -> bicycle
    13: 15,   # MOTORCYCLE -> motorcycle
    14: 50,   # BUILDING -> building
    15: 70,   # VEGETATION -> vegetation
    16: 71,   # TREE_TRUNK -> trunk
    17: 48,   # CURB -> sidewalk (SemanticKITTI labels curbs as the sidewalk they bound)
    18: 40,   # ROAD -> road
    19: 60,   # LANE_MARKER -> lane-marking
    20: 49,   # OTHER_GROUND -> other-ground
    21: 72,   # WALKABLE (grassy hills, walkway stairs) -> terrain
    22: 48,   # SIDEWALK -> sidewalk
}
#: the Waymo classes whose objects can move (a label says the class, not whether it moved)
CAN_MOVE: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 12, 13)
_LUT = np.zeros(256, np.uint32)
for _k, _v in WAYMO_TO_KITTI.items():
    _LUT[_k] = _v


# ----------------------------------------------------------------------------- the published conventions
def row_inclinations(values, lo: float | None, hi: float | None, height: int) -> np.ndarray:
    """(H,) float64 inclination of each range-image row, radians, row 0 the highest: the calibration's
    ``beam_inclination.values`` reversed, or ``height`` uniform rows between ``min`` and ``max``."""
    if values is not None and len(values):
        inc = np.asarray(values, np.float64)
        if len(inc) != height:
            raise DataError(None, f"{len(inc)} beam inclinations for a range image of {height} rows")
    else:
        if lo is None or hi is None:
            raise DataError(None, "the calibration has neither beam_inclination.values nor min / max")
        inc = lo + (np.arange(height) + 0.5) / height * (hi - lo)
    return inc[::-1].copy()


def column_azimuths(width: int, extrinsic: np.ndarray) -> np.ndarray:
    """(W,) float64 azimuth of each range-image column in the lidar frame, radians (column 0 points backwards in
    the vehicle frame, clockwise from above; the extrinsic's yaw turns that into the lidar frame)."""
    yaw = np.arctan2(extrinsic[1, 0], extrinsic[0, 0])
    return np.pi - 2.0 * np.pi * (np.arange(width) + 0.5) / width - yaw


def euler_matrices(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (Waymo's 3-2-1 Euler angles, radians)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    out = np.empty((len(roll), 3, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    out[:, 1, 0], out[:, 1, 1], out[:, 1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    out[:, 2, 0], out[:, 2, 1], out[:, 2, 2] = -sp, cp * sr, cp * cr
    return out


def range_image_points(ranges: np.ndarray, inclination: np.ndarray, azimuth: np.ndarray) -> tuple[np.ndarray, ...]:
    """(xyz (N, 3) float64 lidar frame, rows (N,), cols (N,)) of the pixels with range > 0, row-major order."""
    rows, cols = np.nonzero(ranges > 0)
    r = ranges[rows, cols].astype(np.float64)
    inc, az = inclination[rows], azimuth[cols]
    xyz = np.stack([r * np.cos(az) * np.cos(inc), r * np.sin(az) * np.cos(inc), r * np.sin(inc)], axis=1)
    return xyz, rows, cols


def compensate(xyz: np.ndarray, rows: np.ndarray, cols: np.ndarray, pose_image: np.ndarray, frame_pose: np.ndarray,
               extrinsic: np.ndarray) -> np.ndarray:
    """Lidar-frame points of pixels (``rows``, ``cols``) measured at the per-pixel vehicle poses of ``pose_image``
    (H, W, 6: roll, pitch, yaw, x, y, z) -> the lidar frame at the frame's vehicle pose: ``inv(P_f E) @ P_px @ E
    @ p`` (float64; the big world translations cancel in ``t_px - t_f`` before they meet the points). A pose image
    whose rows agree (one pose per column, as the lasers of a column fire together) is turned into W rotations,
    not one per point."""
    pv = xyz @ extrinsic[:3, :3].T + extrinsic[:3, 3]  # vehicle frame at the pixel's time
    if len(pose_image) > 1 and np.array_equal(pose_image, np.broadcast_to(pose_image[:1], pose_image.shape)):
        per_col = pose_image[0].astype(np.float64)  # (W, 6)
        rot = euler_matrices(per_col[:, 0], per_col[:, 1], per_col[:, 2])[cols]
        shift = per_col[cols, 3:6]
    else:
        pp = pose_image[rows, cols].astype(np.float64)
        rot, shift = euler_matrices(pp[:, 0], pp[:, 1], pp[:, 2]), pp[:, 3:6]
    world_rel = np.einsum("nij,nj->ni", rot, pv) + (shift - frame_pose[:3, 3])  # world, minus t_f
    vehicle = world_rel @ frame_pose[:3, :3]  # inv(R_f) = R_f^T
    return (vehicle - extrinsic[:3, 3]) @ extrinsic[:3, :3]


# ----------------------------------------------------------------------------- parquet access
def _pq():
    import pyarrow.parquet as pq

    return pq


def _open_parquet(path):
    """A ``pyarrow.parquet.ParquetFile`` of a local or remote file (a :class:`DataError` naming it when it is
    not a readable parquet file)."""
    pq = _pq()
    try:
        if isinstance(path, RemotePath):
            return pq.ParquetFile(path.open("rb"))
        return pq.ParquetFile(str(path))
    except Exception as exc:  # noqa: BLE001 - pyarrow's errors (ArrowInvalid, OSError) all mean a bad file
        raise DataError(path, f"not a readable parquet file ({_first_line(exc)})") from None


def _first_line(exc: Exception) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:160] if text else type(exc).__name__


def _read(path, columns: list[str]) -> dict[str, list]:
    """Named columns of a (small) parquet file as Python lists; a missing column is a :class:`DataError` naming the
    file and the column."""
    pf = _open_parquet(path)
    names = set(pf.schema_arrow.names)
    missing = [c for c in columns if c not in names]
    if missing:
        raise DataError(path, f"no column {missing[0]!r} (a Waymo v2 component file has "
                              f"{', '.join(sorted(names)[:6])}{', ...' if len(names) > 6 else ''})")
    try:
        table = pf.read(columns=columns)
    except Exception as exc:  # noqa: BLE001 - a damaged page
        raise DataError(path, f"unreadable parquet data ({_first_line(exc)})") from None
    return {c: table.column(c).to_pylist() for c in columns}


@dataclass(frozen=True)
class RowIndex:
    """Where each (timestamp, laser) row of a component file is: row group and row within it."""

    groups: dict[tuple[int, int], tuple[int, int]]

    @staticmethod
    def of(path, segment: str) -> RowIndex:
        pf = _open_parquet(path)
        names = set(pf.schema_arrow.names)
        if KEY_TIME not in names:
            raise DataError(path, f"no column {KEY_TIME!r}: not a Waymo v2 component file")
        cols = [c for c in (KEY_SEGMENT, KEY_TIME, KEY_LASER) if c in names]
        out = {}
        for g in range(pf.num_row_groups):
            try:
                t = pf.read_row_group(g, columns=cols)
            except Exception as exc:  # noqa: BLE001
                raise DataError(path, f"unreadable parquet data ({_first_line(exc)})") from None
            seg = t.column(KEY_SEGMENT).to_pylist() if KEY_SEGMENT in cols else [segment] * t.num_rows
            times = t.column(KEY_TIME).to_pylist()
            lasers = t.column(KEY_LASER).to_pylist() if KEY_LASER in cols else [TOP] * t.num_rows
            for k, (s, ts, la) in enumerate(zip(seg, times, lasers, strict=True)):
                if s == segment:
                    out[(int(ts), int(la))] = (g, k)
        return RowIndex(out)


def _image(path, values, shape, what: str) -> np.ndarray:
    if values is None or shape is None:
        raise DataError(path, f"{what} is empty")
    arr = np.asarray(values)
    if int(np.prod(shape)) != arr.size or len(shape) != 3:
        raise DataError(path, f"{what}: {arr.size} values for shape {list(shape)}")
    return arr.reshape([int(s) for s in shape])


def _row(path, index: tuple[int, int], columns: list[str]) -> dict[str, np.ndarray | None]:
    """One row's list columns as flat numpy arrays (None where the row has no value): the range images are read
    without going through Python lists."""
    pf = _open_parquet(path)
    names = set(pf.schema_arrow.names)
    missing = [c for c in columns if c not in names]
    if missing:
        raise DataError(path, f"no column {missing[0]!r}")
    try:
        table = pf.read_row_group(index[0], columns=columns).slice(index[1], 1)
    except Exception as exc:  # noqa: BLE001 - a damaged page
        raise DataError(path, f"unreadable parquet data ({_first_line(exc)})") from None
    out = {}
    for c in columns:
        arr = table.column(c).combine_chunks()
        out[c] = None if arr.null_count else arr.flatten().to_numpy(zero_copy_only=False)
    return out


# ----------------------------------------------------------------------------- the drive
@dataclass
class WaymoDrive(Drive):
    """One segment's TOP lidar frames. Per scan: its timestamp and where its rows are in the component files
    (row group, row); files are read only in :meth:`read`."""

    segment: str = ""
    root: object = None
    timestamps: list[int] = field(default_factory=list)
    lidar_rows: list[tuple[int, int]] = field(default_factory=list)
    pose_rows: list[tuple[int, int] | None] = field(default_factory=list)
    label_rows: list[tuple[int, int] | None] = field(default_factory=list)
    extrinsic: np.ndarray | None = None
    inclination: np.ndarray | None = None  # (H,) radians, row 0 the highest
    frame_poses: np.ndarray | None = None  # (S, 4, 4) world_from_vehicle
    second_return: bool = False

    def _file(self, component: str):
        return self.root / component / f"{self.segment}.parquet"

    def read(self, i: int) -> Scan:
        lidar = self._file("lidar")
        returns = (1, 2) if self.second_return else (1,)
        cols = [f"{LIDAR.format(k)}.{p}" for k in returns for p in ("values", "shape")]
        row = _row(lidar, self.lidar_rows[i], cols)
        pixel_pose = None
        if self.pose_rows and self.pose_rows[i] is not None:
            path = self._file("lidar_pose")
            prow = _row(path, self.pose_rows[i], [f"{LIDAR_POSE}.values", f"{LIDAR_POSE}.shape"])
            pixel_pose = _image(path, prow[f"{LIDAR_POSE}.values"], prow[f"{LIDAR_POSE}.shape"], "lidar_pose")
        seg = None
        if self.label_rows and self.label_rows[i] is not None:
            path = self._file("lidar_segmentation")
            scol = [f"{SEGMENTATION.format(k)}.{p}" for k in returns for p in ("values", "shape")]
            srow = _row(path, self.label_rows[i], scol)
            seg = [_image(path, srow[f"{SEGMENTATION.format(k)}.values"], srow[f"{SEGMENTATION.format(k)}.shape"],
                          f"segmentation return {k}") for k in returns]
        parts = []
        for j, k in enumerate(returns):
            img = _image(lidar, row[f"{LIDAR.format(k)}.values"], row[f"{LIDAR.format(k)}.shape"],
                         f"range image return {k} of frame {self.timestamps[i]}")
            h, w = img.shape[:2]
            if h != len(self.inclination):
                raise DataError(lidar, f"range image of {h} rows, the calibration has {len(self.inclination)} beams")
            xyz, rows, cols_ = range_image_points(img[..., 0], self.inclination, column_azimuths(w, self.extrinsic))
            if pixel_pose is not None:
                if pixel_pose.shape[:2] != (h, w):
                    raise DataError(self._file("lidar_pose"), f"pose image {pixel_pose.shape[:2]} for a range "
                                                              f"image {(h, w)}")
                xyz = compensate(xyz, rows, cols_, pixel_pose, self.frame_poses[i], self.extrinsic)
            labels = None
            if self.label_rows:
                labels = np.zeros(len(xyz), np.uint32)
                if seg is not None:
                    s = seg[j]
                    if s.shape[:2] != (h, w):
                        raise DataError(self._file("lidar_segmentation"),
                                        f"label image {s.shape[:2]} for a range image {(h, w)}")
                    cls = np.clip(s[rows, cols_, 1], 0, 255).astype(np.int64)
                    inst = (s[rows, cols_, 0].astype(np.int64) & 0xFFFF).astype(np.uint32)
                    labels = _LUT[cls] | (inst << 16)
            parts.append(Scan(xyz, img[rows, cols_, 1], rows.astype(np.int16), labels=labels))
        if len(parts) == 1:
            return parts[0]
        cat = lambda name: None if getattr(parts[0], name) is None else np.concatenate(  # noqa: E731
            [getattr(p, name) for p in parts])
        return Scan(cat("xyz"), cat("intensity"), cat("ring"), labels=cat("labels"))

    def point_bound(self) -> int:
        n = len(self.inclination) * self._width()
        return n * (2 if self.second_return else 1)

    def _width(self) -> int:
        row = _row(self._file("lidar"), self.lidar_rows[0], [f"{LIDAR.format(1)}.shape"])
        return int(row[f"{LIDAR.format(1)}.shape"][1])


def waymo_sensor(inclination: np.ndarray, width: int, extrinsic: np.ndarray, rows: int):
    """The TOP lidar's beam table as a :class:`~lidpm_data.sensors.Sensor` (elevations top to bottom, one column per
    range-image column; the extrinsic's yaw as a per-beam azimuth offset so the columns' azimuths match)."""
    from ..sensors import Sensor

    yaw = float(np.degrees(np.arctan2(extrinsic[1, 0], extrinsic[0, 0])))
    el = tuple(float(v) for v in np.degrees(inclination))
    if np.any(np.diff(el) >= 0):
        return None  # not a strictly ordered table (a Sensor needs one): no beam table
    return Sensor(name=f"Waymo TOP ({rows} rows)", elevation_deg=el, n_azimuth=int(width), min_range=0.0,
                  max_range=75.0, mount_height=float(extrinsic[2, 3]),
                  azimuth_offset_deg=None if abs(yaw) < 1e-12 else (-yaw,) * rows,
                  description="Waymo Open Dataset TOP lidar: the segment's calibrated beam inclinations; "
                              "mount_height = the lidar's height above the vehicle frame's origin")


# ----------------------------------------------------------------------------- the dataset
def detect(root) -> bool:
    """A Waymo v2 layout: ``lidar/`` and ``lidar_calibration/`` folders holding ``.parquet`` files."""
    root = as_path(root)
    try:
        return (root / "lidar").is_dir() and (root / "lidar_calibration").is_dir() and \
            any(p.name.endswith(".parquet") for p in (root / "lidar").iterdir())
    except OSError:
        return False


def segment_names(root) -> list[str]:
    """The segments of ``lidar/`` in sorted order (sequence ``00`` is the first)."""
    return sorted(p.name[:-len(".parquet")] for p in (root / "lidar").iterdir()
                  if p.name.endswith(".parquet") and not p.name.startswith("."))


def _wanted(scenes) -> list[str] | None:
    if scenes is None:
        return None
    if isinstance(scenes, str):
        scenes = scenes.split(",")
    return [s.strip() for s in scenes if str(s).strip()]


def _calibration(root, segment: str) -> tuple[np.ndarray, object, object, object]:
    path = root / "lidar_calibration" / f"{segment}.parquet"
    if not path.is_file():
        raise DataError(path, "missing (every segment of lidar/ needs its lidar_calibration/ file)")
    pf = _open_parquet(path)
    names = set(pf.schema_arrow.names)
    cols = [c for c in (KEY_SEGMENT, KEY_LASER, EXTRINSIC, f"{INCLINATION}.values", f"{INCLINATION}.min",
                        f"{INCLINATION}.max") if c in names]
    if EXTRINSIC not in cols:
        raise DataError(path, f"no column {EXTRINSIC!r}")
    t = _read(path, cols)
    n = len(t[EXTRINSIC])
    lasers, segments = t.get(KEY_LASER, [TOP] * n), t.get(KEY_SEGMENT, [segment] * n)
    for k in range(n):
        if int(lasers[k]) != TOP or segments[k] != segment:
            continue
        ext = np.asarray(t[EXTRINSIC][k], np.float64)
        if ext.size != 16 or not np.isfinite(ext).all():
            raise DataError(path, f"the TOP lidar's extrinsic has {ext.size} values (expected 16 finite)")
        got = [t[c][k] if c in t else None for c in (f"{INCLINATION}.values", f"{INCLINATION}.min",
                                                     f"{INCLINATION}.max")]
        return ext.reshape(4, 4), *got
    raise DataError(path, f"no calibration of the TOP lidar (laser_name {TOP}) for segment {segment}")


def _vehicle_poses(root, segment: str, timestamps: list[int]) -> np.ndarray | None:
    path = root / "vehicle_pose" / f"{segment}.parquet"
    if not path.is_file():
        return None
    t = _read(path, [KEY_TIME, VEHICLE_POSE])
    by_time = {int(ts): m for ts, m in zip(t[KEY_TIME], t[VEHICLE_POSE], strict=True)}
    missing = [ts for ts in timestamps if ts not in by_time]
    if missing:
        raise DataError(path, f"no vehicle pose for {len(missing)} of {len(timestamps)} frames "
                              f"(first: timestamp {missing[0]})")
    poses = np.stack([np.asarray(by_time[ts], np.float64).reshape(4, 4) for ts in timestamps])
    if not np.isfinite(poses).all():
        raise DataError(path, "non-finite vehicle poses")
    return poses


def _component_rows(root, component: str, segment: str, timestamps: list[int]) -> list | None:
    path = root / component / f"{segment}.parquet"
    if not path.is_file():
        return None
    idx = RowIndex.of(path, segment).groups
    return [idx.get((ts, TOP)) for ts in timestamps]


def open_drive(root, segment: str, sequence: str, second_return: bool = False) -> WaymoDrive:
    lidar = root / "lidar" / f"{segment}.parquet"
    idx = RowIndex.of(lidar, segment).groups
    timestamps = sorted(ts for ts, la in idx if la == TOP)
    if not timestamps:
        raise DataError(lidar, f"no TOP lidar (laser_name {TOP}) frames for segment {segment}")
    ext, values, lo, hi = _calibration(root, segment)
    lidar_rows = [idx[(ts, TOP)] for ts in timestamps]
    shape = _row(lidar, lidar_rows[0], [f"{LIDAR.format(1)}.shape"])[f"{LIDAR.format(1)}.shape"]
    if shape is None or len(shape) != 3:
        raise DataError(lidar, f"the first TOP range image has no [H, W, C] shape (frame {timestamps[0]})")
    height, width = int(shape[0]), int(shape[1])
    try:
        inclination = row_inclinations(values, lo, hi, height)
    except DataError as exc:
        raise DataError(root / "lidar_calibration" / f"{segment}.parquet", exc.problem) from None
    frame_poses = _vehicle_poses(root, segment, timestamps)
    pose_rows = _component_rows(root, "lidar_pose", segment, timestamps) if frame_poses is not None else None
    label_rows = _component_rows(root, "lidar_segmentation", segment, timestamps)
    notes = []
    compensated = pose_rows is not None and all(r is not None for r in pose_rows)
    if pose_rows is not None and not compensated:
        notes.append(f"lidar_pose/ lacks {sum(r is None for r in pose_rows)} of {len(pose_rows)} frames: "
                     "per-pixel poses not used")
        pose_rows = None
    if frame_poses is None:
        pose_how = "none (no vehicle_pose/ file; --poses kiss-icp)"
        poses = None
    else:
        pose_how = "dataset (vehicle_pose world_from_vehicle @ lidar_calibration extrinsic, relative to the first)"
        poses = relative_to_first(frame_poses @ ext[None])
    labelled = 0 if label_rows is None else sum(r is not None for r in label_rows)
    if label_rows is not None and labelled == 0:
        label_rows = None
    label_how = ("none" if label_rows is None else
                 f"dataset (lidar_segmentation/, 23 Waymo classes -> SemanticKITTI ids; {labelled} of "
                 f"{len(timestamps)} frames labelled, the others 0)")
    t = np.asarray(timestamps, np.float64) * 1e-6
    period = float(np.median(np.diff(t))) if len(t) > 1 else 0.1
    info = DriveInfo(reader=NAME, name=segment, pose_source=pose_how,
                     time_source="compensated" if compensated else "swept",
                     ring_source="file (range-image row, 0 = the highest beam)", label_source=label_how,
                     labels_mark_motion=False, sensor=f"Waymo TOP ({height} rows)", lidars=("TOP",),
                     notes=tuple(notes) + (("second returns appended",) if second_return else ()))
    return WaymoDrive(sequence=sequence, scan_ids=[f"{i:06d}" for i in range(len(timestamps))], info=info,
                      path=lidar, pose_array=poses, stamps=t + period / 2,
                      beam_table=waymo_sensor(inclination, width, ext, height),
                      sources=[lidar] * len(timestamps), segment=segment, root=root, timestamps=timestamps,
                      lidar_rows=lidar_rows, pose_rows=pose_rows or [], label_rows=label_rows or [],
                      extrinsic=ext, inclination=inclination, frame_poses=frame_poses,
                      second_return=bool(second_return))


def open_dataset(root, sequences: list[str] | None = None, scenes=None, second_return: bool = False) -> Dataset:
    from ..formats import kitti

    root = as_path(root)
    if not (root / "lidar").is_dir():
        raise DataError(root, "no lidar/ folder (a Waymo v2 root holds lidar/, lidar_calibration/, vehicle_pose/)")
    names = segment_names(root)
    if not names:
        raise DataError(root / "lidar", "no <segment>.parquet files")
    wanted = _wanted(scenes)
    if wanted is not None:
        unknown = [s for s in wanted if s not in names]
        if unknown:
            raise DataError(root, f"no segment {unknown[0]} (found: {', '.join(names[:5])}"
                                  f"{', ...' if len(names) > 5 else ''})")
    ids = {name: f"{k:02d}" for k, name in enumerate(names)}
    chosen = [n for n in names if wanted is None or n in wanted]
    found = kitti.select_sequences([ids[n] for n in chosen], sequences, root)
    by_id = {ids[n]: n for n in chosen}
    if isinstance(second_return, str):
        second_return = second_return.strip().lower() in ("1", "true", "yes", "on")
    return Dataset(NAME, root, {s: open_drive(root, by_id[s], s, second_return) for s in found})
