"""A synthetic SemanticKITTI drive written as a Waymo Open Dataset v2 segment (parquet components), following the
published v2 schema (waymo-research/waymo-open-dataset, ``v2/perception``: lidar.py, context.py, pose.py,
segmentation.py) and the range-image convention of its ``range_image_utils``:

- range image ``[H, W, 4]`` float32 (range m, -1 where no return; intensity; elongation; is_in_nlz), flattened
  row major, with its shape as a fixed list of 3 int32; row 0 = the highest beam;
- ``beam_inclination.values`` radians in increasing order (the bottom row first; the tools reverse them);
- column ``c`` looks at azimuth ``pi - 2 pi (c + 0.5) / W - atan2(E[1,0], E[0,0])`` in the lidar frame;
- ``extrinsic.transform``: lidar -> vehicle, 16 doubles row major; ``world_from_vehicle.transform`` likewise;
- per-pixel poses ``[H, W, 6]`` float32 roll, pitch, yaw, x, y, z (world_from_vehicle; 3-2-1 Euler angles; a
  swept synthetic world: each column's own pose);
- segmentation ``[H, W, 2]`` int32 (instance id, semantic class of the 23-class ``Segmentation.Type``).

The synthetic scanner casts each ray at an exact (row elevation, column azimuth) of its sensor, with noise only
along the ray, so each point is one pixel: its row from its elevation, its column from its azimuth.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lidpm_data.formats import kitti

#: SemanticKITTI id -> Waymo Segmentation.Type (what the fixture writes for the synthetic world's classes)
KITTI_TO_WAYMO = {10: 1, 11: 12, 13: 3, 15: 13, 18: 2, 20: 4, 30: 7, 31: 6, 32: 5, 40: 18, 44: 18, 48: 22, 49: 20,
                  50: 14, 51: 14, 52: 14, 60: 19, 70: 15, 71: 16, 72: 21, 80: 10, 81: 8, 99: 11,
                  252: 1, 253: 6, 254: 7, 255: 5, 257: 3, 258: 2, 259: 4}
TOP = 1
START_MICROS = 1_557_855_000_000_000


def _rot(axis: str, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def extrinsic(width: int, yaw_columns: int = 0, roll: float = 0.004, pitch: float = -0.006) -> np.ndarray:
    """A TOP-lidar-like lidar -> vehicle transform: 1.43 m forward, 2.18 m up, a small tilt, and a yaw of a whole
    number of columns (so the synthetic rays stay on the range image's pixel grid)."""
    out = np.eye(4)
    out[:3, :3] = _rot("z", 2 * np.pi * yaw_columns / width) @ _rot("y", pitch) @ _rot("x", roll)
    out[:3, 3] = (1.43, 0.0, 2.184)
    return out


def world_offset(scale: float = 1.0) -> np.ndarray:
    """A world frame far from the drive (Waymo's world coordinates are large), turned by 0.7 rad."""
    out = np.eye(4)
    out[:3, :3] = _rot("z", 0.7)
    out[:3, 3] = np.array([4123.25, -2871.5, 37.125]) * scale
    return out


def euler_321(rot: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) with ``rot = Rz(yaw) Ry(pitch) Rx(roll)``."""
    return (float(np.arctan2(rot[2, 1], rot[2, 2])), float(-np.arcsin(np.clip(rot[2, 0], -1, 1))),
            float(np.arctan2(rot[1, 0], rot[0, 0])))


def column_poses(meta: dict, i: int, width: int) -> np.ndarray | None:
    """(W, 4, 4) lidar poses of scan ``i``'s columns in a swept synthetic world (column c measured (c + 0.5) / W of
    a scan period after the sweep began, the scan's pose being the middle's), None for an instantaneous world."""
    from lidpm_data.synth.path import make_path

    cfg = meta["config"]
    if not cfg.get("sweep"):
        return None
    path = make_path(cfg["step_m"] * (cfg["n_scans"] - 1), cfg["turn_radius"], cfg["turn_deg"])
    frac = (np.arange(width) + 0.5) / width - 0.5
    return np.stack([path.pose(cfg["step_m"] * (i + f)) for f in frac])


def pixels(xyz: np.ndarray, elevations_deg: np.ndarray, width: int, yaw_columns: int) -> tuple[np.ndarray, ...]:
    """(row, column) of each synthetic point: the nearest beam elevation, and the column whose azimuth it has."""
    p = xyz.astype(np.float64)
    el = np.arcsin(p[:, 2] / np.linalg.norm(p, axis=1))
    row = np.argmin(np.abs(el[:, None] - np.radians(elevations_deg)[None]), axis=1)
    az = np.arctan2(p[:, 1], p[:, 0])
    col_sensor = np.round((np.pi - az) / (2 * np.pi) * width - 0.5).astype(np.int64) % width
    return row, (col_sensor - yaw_columns) % width


def _table(columns: dict):
    import pyarrow as pa

    return pa.table(columns)


def _images(images: list[np.ndarray], dtype):
    import pyarrow as pa

    values = pa.array([im.reshape(-1) for im in images], type=pa.list_(dtype))
    shapes = pa.array([list(im.shape) for im in images], type=pa.list_(pa.int32(), 3))
    return values, shapes


def _keys(segment: str, times: list[int], lasers: list[int] | None = None) -> dict:
    import pyarrow as pa

    out = {"key.segment_context_name": pa.array([segment] * len(times), pa.string()),
           "key.frame_timestamp_micros": pa.array(times, pa.int64())}
    if lasers is not None:
        out["key.laser_name"] = pa.array(lasers, pa.int8())
    return out


def _write(table, path: Path, row_group_size: int = 2) -> None:
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, row_group_size=row_group_size)


def write_waymo(kitti_root: Path, out: Path, segment: str = "10023947602400723454_1120_000_1140_000",
                yaw_columns: int = 0, pixel_poses: bool = False, labels: bool = True, uniform: bool = False,
                offset_scale: float = 1.0, label_every: int = 1, other_laser: bool = True,
                n_scans: int | None = None) -> Path:
    """Write sequence 00 of ``kitti_root`` as segment ``segment`` under ``out`` (lidar/, lidar_calibration/,
    vehicle_pose/, and lidar_pose/ with ``pixel_poses``, lidar_segmentation/ with ``labels``, every
    ``label_every``-th frame; the first ``n_scans`` scans, default all). ``uniform``: the calibration gives only
    min / max inclinations (the synthetic sensor must then have uniform rows). ``other_laser``: a FRONT-lidar row
    per frame as well (to be ignored)."""
    import pyarrow as pa

    seq = kitti.open_sequence(kitti_root, "00")
    meta = json.loads((Path(kitti_root) / "sequences" / "00" / "synth" / "config.json").read_text())
    elevations = np.asarray(meta["sensor"]["elevation_deg"], np.float64)  # top to bottom
    width = int(meta["config"]["n_azimuth"] or meta["sensor"]["n_azimuth"])
    height = len(elevations)
    ext = extrinsic(width, yaw_columns)
    w0 = world_offset(offset_scale)
    n = len(seq) if n_scans is None else min(n_scans, len(seq))
    times = [START_MICROS + 100_000 * i for i in range(n)]
    ranges, segs, poses_img, vehicle = [], [], [], []
    for i in range(n):
        pts, lab = seq.read(i)
        row, col = pixels(pts[:, :3], elevations, width, yaw_columns)
        if len(set(zip(row.tolist(), col.tolist(), strict=True))) != len(row):
            raise AssertionError("two synthetic points on one pixel: the column convention is off")
        img = np.zeros((height, width, 4), np.float32)
        img[..., 0] = -1.0
        img[row, col, 0] = np.linalg.norm(pts[:, :3].astype(np.float64), axis=1)
        img[row, col, 1] = pts[:, 3]
        img[row, col, 2] = 0.0
        img[row, col, 3] = -1.0
        ranges.append(img)
        seg = np.zeros((height, width, 2), np.int32)
        sem = (lab & 0xFFFF).astype(np.int64)
        seg[row, col, 0] = (lab >> 16).astype(np.int32)
        seg[row, col, 1] = [KITTI_TO_WAYMO.get(int(s), 0) for s in sem]
        segs.append(seg)
        pose = w0 @ seq.poses[i] @ np.linalg.inv(ext)  # world_from_vehicle
        vehicle.append(pose)
        cols = column_poses(meta, i, width)  # a swept world: each column at its own vehicle pose
        per_col = [pose] * width if cols is None else [w0 @ c @ np.linalg.inv(ext) for c in cols]
        pim = np.empty((height, width, 6), np.float32)
        pim[...] = np.array([[*euler_321(p[:3, :3]), *p[:3, 3]] for p in per_col], np.float64)[None]
        poses_img.append(pim)

    lasers = [TOP] * len(times)
    rows_t, rows_l, rows_img = list(times), list(lasers), list(ranges)
    if other_laser:  # a small FRONT range image in the same file
        for t in times:
            rows_t.append(t)
            rows_l.append(2)
            front = np.full((4, 8, 4), 3.0, np.float32)
            rows_img.append(front)
    v1, s1 = _images(rows_img, pa.float32())
    v2, s2 = _images([np.where(im[..., :1] > 0, im * np.float32(1.5), im) for im in rows_img], pa.float32())
    _write(_table({**_keys(segment, rows_t, rows_l),
                   "[LiDARComponent].range_image_return1.values": v1, "[LiDARComponent].range_image_return1.shape": s1,
                   "[LiDARComponent].range_image_return2.values": v2,
                   "[LiDARComponent].range_image_return2.shape": s2}), out / "lidar" / f"{segment}.parquet")

    inc_ascending = np.radians(elevations[::-1])
    calib = {"key.segment_context_name": pa.array([segment, segment]), "key.laser_name": pa.array([TOP, 2], pa.int8()),
             "[LiDARCalibrationComponent].extrinsic.transform": pa.array(
                 [ext.reshape(-1).tolist(), np.eye(4).reshape(-1).tolist()], pa.list_(pa.float64())),
             "[LiDARCalibrationComponent].beam_inclination.min": pa.array([float(inc_ascending[0]) - 0.5 * (
                 inc_ascending[1] - inc_ascending[0]), -0.3], pa.float64()),
             "[LiDARCalibrationComponent].beam_inclination.max": pa.array([float(inc_ascending[-1]) + 0.5 * (
                 inc_ascending[-1] - inc_ascending[-2]), 0.1], pa.float64()),
             "[LiDARCalibrationComponent].beam_inclination.values": pa.array(
                 [None if uniform else inc_ascending.tolist(), None], pa.list_(pa.float64()))}
    _write(_table(calib), out / "lidar_calibration" / f"{segment}.parquet")
    _write(_table({**_keys(segment, times), "[VehiclePoseComponent].world_from_vehicle.transform": pa.array(
        [p.reshape(-1).tolist() for p in vehicle], pa.list_(pa.float64()))}),
           out / "vehicle_pose" / f"{segment}.parquet")
    if pixel_poses:
        pv, ps = _images(poses_img, pa.float32())
        _write(_table({**_keys(segment, times, lasers), "[LiDARPoseComponent].range_image_return1.values": pv,
                       "[LiDARPoseComponent].range_image_return1.shape": ps}),
               out / "lidar_pose" / f"{segment}.parquet")
    if labels:
        keep = list(range(0, len(times), label_every))
        lv, ls = _images([segs[k] for k in keep], pa.int32())
        lv2, ls2 = _images([segs[k] for k in keep], pa.int32())
        _write(_table({**_keys(segment, [times[k] for k in keep], [TOP] * len(keep)),
                       "[LiDARSegmentationLabelComponent].range_image_return1.values": lv,
                       "[LiDARSegmentationLabelComponent].range_image_return1.shape": ls,
                       "[LiDARSegmentationLabelComponent].range_image_return2.values": lv2,
                       "[LiDARSegmentationLabelComponent].range_image_return2.shape": ls2}),
               out / "lidar_segmentation" / f"{segment}.parquet")
    return out
