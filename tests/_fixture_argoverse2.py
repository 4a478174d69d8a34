"""The synthetic drive (tests/_readertools) written as an Argoverse 2 sensor log (lidpm_data/readers/argoverse2.py).

The ego frame is not the sensor frame: a made-up ``egovehicle_SE3_sensor`` puts the up_lidar 1.35 m ahead of and
1.64 m above the ego origin, yawed and pitched, and the down_lidar upside down below it. Each synthetic scan (in
its lidar frame) is moved to the ego frame with the up_lidar's pose, as the real sweeps are stored; the ego poses
(``city_SE3_egovehicle``) are the lidar poses times ``inv(egovehicle_SE3_up_lidar)`` in a city frame far from the
start, at the sweeps' stamps, among rows at other stamps. Laser numbers are the scan's rings (0-63: the synthetic
HDL-64E's lasers, the upper 32 standing for the down_lidar's), offset_ns the azimuth's share of a 0.1 s turn.

The real files hold x, y, z as float16 (a few centimetres at 50 m); the format takes any float column, so the
store comparisons write them as float64 (``dtype``): the reader gives back the scan's float32 points exactly, and
its store equals the SemanticKITTI tree's. ``dtype=np.float16`` writes them as the real logs do.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from _readertools import kitti_scans
from scipy.spatial.transform import Rotation

from lidpm_data.drive.rings import recover_rings
from lidpm_data.readers.base import pose_matrix

LOG_ID = "0c6e62d7-bdfa-3061-8d3d-03b13aa21f68"
T0_NS = 315_966_265_259_836_000
PERIOD_NS = 100_196_000
EGO_SE3_UP = pose_matrix(Rotation.from_euler("xyz", [0.4, -1.1, -0.58], degrees=True).as_matrix(),
                         [1.35018, 0.012, 1.64042])
EGO_SE3_DOWN = pose_matrix(Rotation.from_euler("xyz", [-168.4, 0.1, 179.9], degrees=True).as_matrix(),
                           [1.3467, 0.0046, 1.5255])
CITY = pose_matrix(Rotation.from_euler("xyz", [0.3, 0.8, 131.0], degrees=True).as_matrix(), [2515.7, -1840.2, 21.4])


def _quat_rows(poses: np.ndarray) -> dict[str, np.ndarray]:
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # scipy: x, y, z, w
    return {"qw": q[:, 3], "qx": q[:, 0], "qy": q[:, 1], "qz": q[:, 2],
            "tx_m": poses[:, 0, 3], "ty_m": poses[:, 1, 3], "tz_m": poses[:, 2, 3]}


def write_feather(path: Path, columns: dict[str, np.ndarray]) -> None:
    import pyarrow as pa
    import pyarrow.feather as feather

    path.parent.mkdir(parents=True, exist_ok=True)
    feather.write_feather(pa.table({k: pa.array(v) for k, v in columns.items()}), str(path))


def sweep_stamps(n: int) -> list[int]:
    return [T0_NS + i * PERIOD_NS + (i % 3) * 1000 for i in range(n)]


def write_log(src_root: Path, out: Path, dtype=np.float64, log_id: str = LOG_ID) -> Path:
    """The SemanticKITTI sequence 00 under ``src_root`` as the log ``out/log_id`` (returned)."""
    pts, _, lidar = kitti_scans(src_root)
    log = out / log_id
    stamps = sweep_stamps(len(pts))
    for s, p in zip(stamps, pts, strict=True):
        xyz = p[:, :3].astype(np.float64)
        ego = xyz @ EGO_SE3_UP[:3, :3].T + EGO_SE3_UP[:3, 3]
        laser = recover_rings(p[:, :3]).row.astype(np.uint8)
        turn = (np.arctan2(-xyz[:, 1], -xyz[:, 0]) + np.pi) / (2 * np.pi)  # from behind the car, clockwise
        write_feather(log / "sensors" / "lidar" / f"{s}.feather",
                      {"x": ego[:, 0].astype(dtype), "y": ego[:, 1].astype(dtype), "z": ego[:, 2].astype(dtype),
                       "intensity": np.round(np.clip(p[:, 3], 0, 1) * 255).astype(np.uint8), "laser_number": laser,
                       "offset_ns": (turn * 1e8).astype(np.int32)})
    ego_poses = CITY[None] @ lidar @ np.linalg.inv(EGO_SE3_UP)[None]
    # rows at the sweeps' stamps and, between them, at other stamps (the cameras'): a reader must match exactly
    between = [s + 37_000_000 for s in stamps]
    off = ego_poses.copy()
    off[:, :3, 3] += [0.4, -0.3, 0.0]
    rows = np.concatenate([ego_poses, off])
    ts = np.array(stamps + between, np.int64)
    order = np.argsort(ts)
    write_feather(log / "city_SE3_egovehicle.feather",
                  {"timestamp_ns": ts[order], **{k: v[order] for k, v in _quat_rows(rows).items()}})
    sensors = {"ring_front_center": pose_matrix(Rotation.from_euler("xyz", [-90, 0, -90], degrees=True).as_matrix(),
                                                [1.63, 0.0, 1.40]),
               "up_lidar": EGO_SE3_UP, "down_lidar": EGO_SE3_DOWN}
    write_feather(log / "calibration" / "egovehicle_SE3_sensor.feather",
                  {"sensor_name": np.array(list(sensors)), **_quat_rows(np.stack(list(sensors.values())))})
    return log
