"""Casting a sensor's rays against a triangle mesh (open3d ``RaycastingScene``, Embree on CPU).

Shared by the synthetic scanner and the ``raycast`` resimulation method, so both see the same geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .spec import Sensor


@dataclass
class SensorHits:
    """Returns of one sweep: one per (row, col) cell that hit geometry within range.

    ``xyz`` is in the sensor frame; ``row`` 0 is the highest beam; ``triangle`` indexes the mesh faces.
    """

    xyz: np.ndarray  # (K, 3) float64, sensor frame
    range: np.ndarray  # (K,) float64
    row: np.ndarray  # (K,) int32
    col: np.ndarray  # (K,) int32
    triangle: np.ndarray  # (K,) int64
    cos_incidence: np.ndarray  # (K,) |cos| between ray and surface normal

    def __len__(self) -> int:
        return len(self.range)


def make_scene(vertices: np.ndarray, triangles: np.ndarray):
    """A ``RaycastingScene`` holding one mesh; triangle ids of hits index ``triangles``."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)),
    )
    return scene


def cast_sensor(scene, sensor: Sensor, pose: np.ndarray | None = None, n_azimuth: int | None = None,
                column_poses: np.ndarray | None = None) -> SensorHits:
    """Cast every ray of ``sensor`` placed at ``pose`` (4x4 sensor-to-world); keep hits in
    [min_range, max_range]. ``n_azimuth`` overrides the sensor's columns (fewer rays for fast tests).
    ``column_poses`` (W, 4, 4): a pose per column instead (a sensor that moves during its sweep); the hits are
    then in the sensor frame of their own column, as a real sweeping lidar records them."""
    import open3d as o3d

    pose = np.eye(4) if pose is None else np.asarray(pose, dtype=np.float64)
    if n_azimuth is not None and n_azimuth != sensor.n_azimuth:
        sensor = sensor.model_copy(update={"n_azimuth": int(n_azimuth)})
    dirs = sensor.ray_directions()  # (H, W, 3) sensor frame
    h, w, _ = dirs.shape
    heights = sensor.beam_heights()  # each laser's source above the origin
    if column_poses is None:
        d_world = dirs.reshape(-1, 3) @ pose[:3, :3].T
        origin = np.broadcast_to(pose[:3, 3], d_world.shape)
        if heights.any():
            origin = origin + np.repeat(heights, w)[:, None] * pose[:3, 2][None]
    else:
        cp = np.asarray(column_poses, dtype=np.float64)
        if cp.shape != (w, 4, 4):
            raise ValueError(f"column_poses must be ({w}, 4, 4), got {cp.shape}")
        d_world = np.einsum("wij,hwj->hwi", cp[:, :3, :3], dirs).reshape(-1, 3)
        origin = (cp[None, :, :3, 3] + heights[:, None, None] * cp[None, :, :3, 2]).reshape(-1, 3)
    rays = np.concatenate([origin, d_world], axis=1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy().astype(np.float64)
    ok = np.isfinite(t) & (t >= sensor.min_range) & (t <= sensor.max_range)
    idx = np.nonzero(ok)[0]
    normals = ans["primitive_normals"].numpy()[idx].astype(np.float64)
    cos = np.abs(np.einsum("ij,ij->i", normals, d_world[idx]))
    rng = t[idx]
    xyz = dirs.reshape(-1, 3)[idx] * rng[:, None]
    if heights.any():
        xyz[:, 2] += heights[idx // w]
    return SensorHits(
        xyz=xyz,
        range=rng,
        row=(idx // w).astype(np.int32),
        col=(idx % w).astype(np.int32),
        triangle=ans["primitive_ids"].numpy()[idx].astype(np.int64),
        cos_incidence=cos,
    )
