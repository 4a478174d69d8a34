"""The synthetic drive (tests/_readertools) written in KITTI-360's layout (lidpm_data/readers/kitti360.py), with
a made-up but valid calibration: camera 0 -> pose and camera 0 -> velodyne are rigid transforms far from the
identity, R_rect_00 is a rotation of half a degree, and the world is a city frame 4 km from the drive's start
(rotated), as KITTI-360's are. The velodyne scans are the SemanticKITTI tree's files as they are (KITTI-360 keeps
its scans in the velodyne frame), so its store must equal the tree's."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from _readertools import kitti_scans
from scipy.spatial.transform import Rotation

from lidpm_data.formats import kitti
from lidpm_data.readers.base import pose_matrix

DRIVE = "2013_05_28_drive_0000_sync"
#: camera 0 -> pose (IMU/GPS) frame; camera 0 -> velodyne; the rectifying rotation; velodyne-world offset
CAM0_TO_POSE = pose_matrix(Rotation.from_euler("xyz", [-95.6, 0.5, -88.1], degrees=True).as_matrix(),
                           [1.5752, 0.0044, -0.65])
CAM0_TO_VELO = pose_matrix(Rotation.from_euler("xyz", [-95.0, 0.7, -92.5], degrees=True).as_matrix(),
                           [0.80, 0.30, -0.18])
R_RECT_00 = pose_matrix(Rotation.from_euler("xyz", [0.19, -0.01, 0.41], degrees=True).as_matrix(), [0, 0, 0])
WORLD = pose_matrix(Rotation.from_euler("xyz", [1.2, -2.6, 247.0], degrees=True).as_matrix(),
                    [846.25, 3725.08, 115.28])
#: the frame number of scan 0 (scan i is frame FIRST_FRAME + i) and a frame written without a pose
FIRST_FRAME = 7
NO_POSE_FRAME = 3
PERIOD_NS = 103_800_000
T0 = np.datetime64("2013-05-28T08:46:02.904295089", "ns")


def velo_to_pose() -> np.ndarray:
    return CAM0_TO_POSE @ np.linalg.inv(CAM0_TO_VELO)


def velo_to_rect() -> np.ndarray:
    return R_RECT_00 @ np.linalg.inv(CAM0_TO_VELO)


def _row(m: np.ndarray, rows: int) -> str:
    return " ".join(f"{v:.15e}" for v in m[:rows].reshape(-1))


def write_kitti360(src_root: Path, out: Path, pose_files: tuple[str, ...] = ("poses.txt", "cam0_to_world.txt"),
                   extra_frame: bool = True) -> Path:
    """The SemanticKITTI sequence 00 under ``src_root`` as a KITTI-360 root ``out`` (one drive, :data:`DRIVE`):
    scan i is frame ``FIRST_FRAME + i``; with ``extra_frame`` frame :data:`NO_POSE_FRAME` holds scan 0's points
    and has no pose (the reader leaves it out). ``pose_files``: which of poses.txt / cam0_to_world.txt to write."""
    pts, _, lidar = kitti_scans(src_root)
    velo_world = WORLD[None] @ lidar
    raw = out / "data_3d_raw" / DRIVE / "velodyne_points"
    frames = [FIRST_FRAME + i for i in range(len(pts))]
    for f, p in zip(frames, pts, strict=True):
        kitti.write_bin(raw / "data" / f"{f:010d}.bin", p)
    if extra_frame:
        kitti.write_bin(raw / "data" / f"{NO_POSE_FRAME:010d}.bin", pts[0])
    stamps = T0 + np.arange(frames[-1] + 3) * np.timedelta64(PERIOD_NS, "ns")
    (raw / "timestamps.txt").write_text("".join(str(s).replace("T", " ") + "\n" for s in stamps))
    poses = out / "data_poses" / DRIVE
    poses.mkdir(parents=True)
    if "poses.txt" in pose_files:  # IMU/GPS pose -> world: velodyne -> world = pose · velo_to_pose
        imu = velo_world @ np.linalg.inv(velo_to_pose())[None]
        (poses / "poses.txt").write_text("".join(f"{f} {_row(m, 3)}\n" for f, m in zip(frames, imu, strict=True)))
    if "cam0_to_world.txt" in pose_files:  # rectified camera 0 -> world = velodyne -> world · inv(velo_to_rect)
        cam = velo_world @ np.linalg.inv(velo_to_rect())[None]
        (poses / "cam0_to_world.txt").write_text("".join(f"{f} {_row(m, 4)} \n"
                                                         for f, m in zip(frames, cam, strict=True)))
    calib = out / "calibration"
    calib.mkdir()
    other = pose_matrix(Rotation.from_euler("xyz", [-90, 0, 0], degrees=True).as_matrix(), [0.73, -0.15, -1.07])
    (calib / "calib_cam_to_pose.txt").write_text(
        f"image_00: {_row(CAM0_TO_POSE, 3)}\nimage_01: {_row(CAM0_TO_POSE @ pose_matrix(np.eye(3), [0.6, 0, 0]), 3)}\n"
        f"image_02: {_row(other, 3)}\nimage_03: {_row(other, 3)}\n")
    (calib / "calib_cam_to_velo.txt").write_text(_row(CAM0_TO_VELO, 3) + "\n")
    (calib / "perspective.txt").write_text(
        "calib_time: 17-Feb-2016 14:23:48\ncorner_dist: 0.100000\nS_00: 1392.000000 512.000000\n"
        "R_00: 1 0 0 0 1 0 0 0 1\nS_rect_00: 1408.000000 376.000000\n"
        f"R_rect_00: {' '.join(f'{v:.15e}' for v in R_RECT_00[:3, :3].reshape(-1))}\n"
        "P_rect_00: 552.554261 0 682.049453 0 0 552.554261 238.769549 0 0 0 1 0\n"
        "R_rect_01: 1 0 0 0 1 0 0 0 1\n")
    return out
