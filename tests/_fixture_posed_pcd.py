"""The synthetic world as a KTH DynamicMap benchmark folder: ``SEQ/pcd/NNNNNN.pcd`` with the sensor pose in each
header's ``VIEWPOINT`` (tx ty tz qw qx qy qz) and, as the benchmark writes them, the points already in the world
frame (binary x y z intensity, float32), plus ``SEQ/gt_cloud.pcd`` (every scan's points, VIEWPOINT the identity).
The world sits under a global offset (:data:`GLOBAL`), so the VIEWPOINTs are not the world's own poses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from _fixture_nuscenes import pose, quaternion, rotation
from _readertools import kitti_scans

#: the synthetic world in the benchmark's world frame
GLOBAL = pose(rotation(np.radians(35.0)), [23.5, -41.25, 2.0])


def pcd_bytes(xyz: np.ndarray, intensity: np.ndarray, viewpoint, version_line: bool = True) -> bytes:
    """A binary PCD (the benchmark's ``pcdpy3.save_pcd`` layout)."""
    n = len(xyz)
    vp = " ".join(repr(float(v)) for v in viewpoint) if not isinstance(viewpoint, str) else viewpoint
    head = ("# .PCD v0.7 - Point Cloud Data file format\n" if version_line else "") + (
        f"VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\n"
        f"VIEWPOINT {vp}\nPOINTS {n}\nDATA binary\n")
    rows = np.column_stack([xyz, intensity]).astype("<f4")
    return head.encode() + rows.tobytes()


def write_posed_pcd(out: Path, world: Path, frame: str = "world", global_pose: np.ndarray | None = None,
                    gt_cloud: bool = True) -> Path:
    """``world`` (a SemanticKITTI root, sequence 00) as a benchmark sequence folder ``out`` (scans in ``out/pcd``);
    ``frame``: the points in the world frame (the benchmark's) or in the sensor frame. Returns ``out``."""
    pts, _, poses = kitti_scans(world)
    g = GLOBAL if global_pose is None else global_pose
    (out / "pcd").mkdir(parents=True, exist_ok=True)
    everything = []
    for i, p in enumerate(pts):
        m = g @ poses[i]
        xyz = p[:, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]
        everything.append(np.column_stack([xyz, p[:, 3]]))
        if frame == "sensor":
            xyz = p[:, :3]
        vp = [*m[:3, 3], *quaternion(m[:3, :3])]
        (out / "pcd" / f"{i:06d}.pcd").write_bytes(pcd_bytes(xyz, p[:, 3], vp))
    if gt_cloud:
        allp = np.concatenate(everything)
        (out / "gt_cloud.pcd").write_bytes(pcd_bytes(allp[:, :3], allp[:, 3], [0, 0, 0, 1, 0, 0, 0]))
    return out
