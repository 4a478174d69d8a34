"""One simulated sweep: ray-cast the labelled mesh, add range noise and ray drop, derive intensity."""

from __future__ import annotations

import numpy as np

from ..formats.labels import join_label
from ..sensors import Sensor
from ..sensors.raycast import cast_sensor, make_scene
from .mesh import LabelledMesh

# diffuse reflectivity per raw semantic id (traffic signs are retro-reflective)
_ALBEDO = {10: 0.6, 40: 0.22, 44: 0.28, 48: 0.35, 50: 0.45, 51: 0.4, 70: 0.55, 71: 0.3, 72: 0.42,
           80: 0.5, 81: 0.95, 252: 0.6, 254: 0.4}
ALBEDO_LUT = np.full(1 << 16, 0.4)
for _k, _v in _ALBEDO.items():
    ALBEDO_LUT[_k] = _v


def scan_mesh(mesh: LabelledMesh, sensor: Sensor, pose: np.ndarray, rng: np.random.Generator,
              n_azimuth: int | None = None, range_noise: float = 0.02,
              drop_prob: float = 0.01, column_poses: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 4) float32 in the sensor frame (x, y, z, intensity in [0, 1]) and raw uint32 labels.

    Noise is along each ray, so every point keeps its beam's exact elevation. Points are ordered by
    beam (top first), then azimuth (the order a sweep measures them in, column 0 first). ``column_poses``:
    one pose per column (a sweep taken while the sensor moves); each point is then in the sensor frame of its
    column's time.
    """
    hits = cast_sensor(make_scene(mesh.vertices, mesh.triangles), sensor, pose, n_azimuth, column_poses)
    n = len(hits)
    keep = rng.random(n) >= drop_prob
    noise = rng.normal(0.0, range_noise, n) if range_noise > 0 else np.zeros(n)
    new_range = np.maximum(hits.range + noise, 1e-3)
    xyz = hits.xyz * (new_range / hits.range)[:, None]
    sem = mesh.labels[hits.triangle]
    intensity = ALBEDO_LUT[sem] * hits.cos_incidence * rng.uniform(0.92, 1.08, n)
    pts = np.column_stack([xyz, np.clip(intensity, 0.0, 1.0)]).astype(np.float32)[keep]
    labels = join_label(sem, mesh.instances[hits.triangle])[keep]
    return pts, labels
