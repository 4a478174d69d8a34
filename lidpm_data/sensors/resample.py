"""Resimulating a point cloud as another lidar would have seen it (pure functions, numpy + open3d).

Two methods (shared/docs/sensors.md §4):

* :func:`zbuffer` (default) projects the points into the target sensor's range image. Each point is a disk of
  ``surfel_radius`` facing the sensor (angular radius ``atan(surfel_radius / range)``, capped at
  :data:`MAX_FOOTPRINT_DEG`) and lands in every cell whose ray passes through that disk; it also lands in its
  nearest cell (nearest beam within half the local beam gap, the azimuth bin holding it), so sparse clouds
  still fill the image. Each cell keeps its nearest point among those whose disk its ray crosses; only a cell
  no disk covers takes the nearest of the points that fell into it as their nearest cell (with
  ``prefer_footprint=False``: the nearest of all). Vectorised numpy: one key per (point, cell) entry, packed
  as [fallback flag | float32 range bits | point index] and reduced with ``np.minimum.at``.
* :func:`raycast` reconstructs a mesh from the points (voxel downsampling, 0.2 m by default; open3d ball
  pivoting with radii :data:`BPA_RADII` x voxel, or Poisson; normals oriented toward the source sensor), casts
  the target sensor's rays against it (:mod:`lidpm_data.sensors.raycast`) and drops hits further from every input
  point than ``max_hit_distance + max_hit_distance_per_m * range`` (Poisson closes holes with surfaces the
  input never showed).

:func:`cast_mesh` casts against a given mesh (the exact geometry of a synthetic world: the true new-sensor scan).

Conventions, for every method:

* Geometry: the new sensor sits at ``origin`` given in the source cloud's frame, axes parallel to the source's
  (``origin=None``: the sensor's own ``mount_offset``, (0, 0, 0) for every built-in sensor = the source's sensor
  origin). Output points are in the **new sensor's frame** (source frame shifted by ``-origin``).
* Every output point lies exactly on one of the new sensor's rays: ``xyz = range * direction(row, col)``, the
  direction being the beam's table elevation and the column's centre azimuth (plus the beam's azimuth offset).
  For the z-buffer the range is the winning point's own range, so a point keeps its distance and turns by at
  most its footprint or half a beam gap vertically, half an azimuth step sideways (a fronto-parallel surfel
  model: on grazing ground and facades the kept range is off by ~footprint / tan(grazing angle); raycast is
  the accurate method there). Outputs are thereby at most one per (row, column) cell and exactly on their
  ring's elevation.
* ``ring`` is 0 for the lowest beam (nuScenes convention); ``row`` 0 is the highest beam.
* Intensity is the winning (z-buffer) or nearest (raycast) source point's, 0 when the source has none; labels
  are carried the same way when the source has them. When the target sensor has a measured intensity model
  (:class:`~lidpm_data.sensors.intensitymodel.IntensityModel`), a point whose source has no intensity (none at all,
  as a mesh cast, or a non-finite value) gets one drawn from the model for its range and incidence (the incidence
  as for the ray drop, on the resimulated image before the drop), one uniform draw per cell of the range image
  from ``numpy.random.default_rng([seed, INTENSITY_STREAM])``; source intensities are kept as they are.
* Ray drop: each ray of the range image is dropped with probability ``ray_drop``, drawn per cell from
  ``numpy.random.default_rng(seed)``, so one seed drops the same rays whatever the method. ``ray_drop="measured"``
  takes the probability from the target sensor's measured :class:`~lidpm_data.sensors.raydrop.RayDropModel`, per
  return by its row, range and incidence angle; the incidence is estimated on the resimulated range image itself
  (before the drop; the returns' neighbours span the surface: :func:`lidpm_data.sensors.raydrop.incidence_deg`),
  the same estimator that measured the model on the real scans.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from ..errors import DataError
from .spec import Sensor

#: The largest angular radius a surfel may cover (degrees), so points right next to the sensor stay cheap.
MAX_FOOTPRINT_DEG = 3.0
BPA_RADII = (1.0, 2.0, 4.0)


class ResampleConfig(BaseModel):
    """Settings of one resimulation (saved beside every output)."""

    model_config = ConfigDict(extra="forbid")

    method: Literal["zbuffer", "raycast"] = Field("zbuffer", description="range-image z-buffer or mesh ray casting")
    surfel_radius: float = Field(
        0.05, ge=0, description="zbuffer: radius (m) of the disk each point covers; 0 = plain point projection"
    )
    surface: Literal["nearest", "interpolate"] = Field(
        "interpolate", description="zbuffer: a cell's range is its nearest point's (nearest) or interpolated at the "
                                   "ray between the front-surface points nearest to it from above and below")
    ray_drop: float | Literal["measured"] = Field(
        0.0, description="probability that a ray returns nothing, or 'measured': the target sensor's measured "
                         "ray drop (lidpm_data.sensors.raydrop) by ring, range and incidence")
    seed: int = Field(0, description="seed of the ray drop")
    mount_offset: tuple[float, float, float] | None = Field(
        None, description="new sensor origin in the source frame (m); None = the sensor's mount_offset"
    )
    mesh: Literal["ball_pivoting", "poisson"] = Field("ball_pivoting", description="raycast: surface reconstruction")
    voxel_size: float = Field(0.2, gt=0, description="raycast: voxel downsampling before meshing (m)")
    poisson_depth: int = Field(9, ge=5, le=12, description="raycast: Poisson octree depth")
    max_hit_distance: float = Field(0.3, gt=0, description="raycast: drop hits further than this from any input (m)")
    max_hit_distance_per_m: float = Field(
        0.01, ge=0, description="raycast: extra allowed hit distance per metre of range"
    )

    @field_validator("ray_drop")
    @classmethod
    def _probability(cls, v):
        if not isinstance(v, str) and not 0.0 <= v < 1.0:
            raise ValueError("must be a probability in [0, 1) or 'measured'")
        return v


@dataclass
class ResampleResult:
    """One resimulated scan, in the new sensor's frame. One point per hit (row, col) cell."""

    xyz: np.ndarray  # (K, 3) float32
    intensity: np.ndarray  # (K,) float32, 0 where the source had none
    ring: np.ndarray  # (K,) int32, 0 = lowest beam
    row: np.ndarray  # (K,) int32, 0 = highest beam
    col: np.ndarray  # (K,) int32
    label: np.ndarray | None  # (K,) uint32, when the source had labels
    source_index: np.ndarray  # (K,) int64: the source point (zbuffer winner / nearest to the hit); -1 for meshes
    origin: np.ndarray  # (3,) float64, the new sensor's origin in the source frame
    sensor: Sensor
    method: str
    source: np.ndarray | None = None  # (K,) uint8, when resimulated from a scene: 0 observed, 1 map, 2 completed
    intensity_modelled: int = 0  # points whose intensity was drawn from the sensor's intensity model

    def __len__(self) -> int:
        return len(self.xyz)

    @property
    def range(self) -> np.ndarray:
        return np.linalg.norm(self.xyz.astype(np.float64), axis=1)

    def as_kitti(self) -> np.ndarray:
        """float32 K x 4: x, y, z, intensity."""
        return np.concatenate([self.xyz, self.intensity[:, None]], axis=1).astype(np.float32)

    def as_cloud(self):
        from ..formats.pointio import Cloud

        return Cloud(self.xyz, self.intensity, self.ring, self.label)

    def points_in_source_frame(self) -> np.ndarray:
        return (self.xyz.astype(np.float64) + self.origin).astype(np.float32)


# ----------------------------------------------------------------------------- shared helpers
@functools.lru_cache(maxsize=16)
def _directions(sensor: Sensor) -> np.ndarray:
    d = sensor.ray_directions().reshape(-1, 3)
    d.flags.writeable = False
    return d


@functools.lru_cache(maxsize=16)
def _kernel_tables(sensor: Sensor) -> tuple[np.ndarray, np.ndarray, float, float]:
    """The beam elevations ascending and their midpoints (float64 radians, for exact binary searches), and
    the field of view's limits: the top and bottom beam plus half their outer gap."""
    asc = np.ascontiguousarray(sensor.elevations_rad()[::-1], dtype=np.float64)
    above, below = sensor.half_gaps_rad()
    mids = (asc[1:] + asc[:-1]) / 2.0
    for arr in (asc, mids):
        arr.flags.writeable = False
    return asc, mids, float(asc[-1] + above[0]), float(asc[0] - below[-1])


def _point_angles(p: np.ndarray, radius: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Range, elevation, azimuth and footprint half-angle (capped at :data:`MAX_FOOTPRINT_DEG`) of points in the
    sensor's frame (float32 in, float32 out)."""
    r = np.sqrt(np.einsum("ij,ij->i", p, p))
    e = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
    az = np.arctan2(p[:, 1], p[:, 0])
    with np.errstate(divide="ignore"):
        a = np.minimum(np.arctan(radius / r), np.float32(np.deg2rad(MAX_FOOTPRINT_DEG)))
    return r, e, az, a


def _origin(sensor: Sensor, origin) -> np.ndarray:
    o = np.asarray(sensor.mount_offset if origin is None else origin, dtype=np.float64).reshape(-1)
    if o.shape != (3,) or not np.isfinite(o).all():
        raise DataError(None, f"mount offset must be three finite numbers x, y, z; got {origin!r}")
    return o


def _check_inputs(xyz: np.ndarray, intensity, labels) -> np.ndarray:
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise DataError(None, f"points must be N x 3, got shape {xyz.shape}")
    n = len(xyz)
    for name, arr in (("intensity", intensity), ("labels", labels)):
        if arr is not None and len(arr) != n:
            raise DataError(None, f"{len(arr)} {name} for {n} points")
    return xyz


RayDrop = float | Literal["measured"]


def drop_model(sensor: Sensor, ray_drop: RayDrop):
    """The ray drop to apply: a uniform probability (float) or the target sensor's measured
    :class:`~lidpm_data.sensors.raydrop.RayDropModel` for ``"measured"`` (one clear error where it has none)."""
    if isinstance(ray_drop, str):
        if ray_drop != "measured":
            raise DataError(None, f"ray drop must be a probability in [0, 1) or 'measured', got {ray_drop!r}")
        if sensor.ray_drop is None:
            raise DataError(None, f"--ray-drop measured: sensor {sensor.name!r} has no measured ray drop (no "
                                  "ray_drop in its spec); pass a probability or a sensor file with one")
        return sensor.ray_drop
    if not 0.0 <= ray_drop < 1.0:
        raise DataError(None, f"ray drop probability must be in [0, 1), got {ray_drop}")
    return float(ray_drop)


def resolve_ray_drop(sensor: Sensor, ray_drop: RayDrop | None) -> RayDrop:
    """The ray drop a resimulation into ``sensor`` gets: ``None`` -> ``"measured"`` where the sensor has a measured
    ray drop, else 0 (no drop); ``"measured"`` (one clear error where the sensor has none) or a probability as
    given (checked)."""
    if ray_drop is None:
        return "measured" if sensor.ray_drop is not None else 0.0
    drop_model(sensor, ray_drop)
    return ray_drop


def _returns_image(sensor: Sensor, cell: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """The resimulated returns ``xyz`` (one per flat ``cell``) as the sensor's range image (H, W, 3), NaN where
    no ray returned."""
    img = np.full((sensor.n_beams * sensor.n_azimuth, 3), np.nan)
    img[cell] = xyz
    return img.reshape(sensor.n_beams, sensor.n_azimuth, 3)


def _drop_mask(sensor: Sensor, cell: np.ndarray, xyz: np.ndarray, ray_drop: RayDrop, seed: int) -> np.ndarray:
    """True for the cells whose ray survives the drop: one uniform draw per cell of the whole range image
    (``default_rng(seed)``), kept where it is at least the cell's drop probability (uniform ``ray_drop``, or the
    measured model's for the cell's row, range and incidence: the incidence from the resimulated range image of
    ``xyz``, the returns in the sensor frame, before the drop)."""
    model = drop_model(sensor, ray_drop)
    if isinstance(model, float):
        if model == 0.0:
            return np.ones(len(cell), bool)
        p = model
    else:
        from .raydrop import drop_probability_image

        p = drop_probability_image(model, _returns_image(sensor, cell, xyz)).reshape(-1)[cell]
    u = np.random.default_rng(seed).random(sensor.n_beams * sensor.n_azimuth)
    return u[cell] >= p


#: The second word of the intensity draws' seed (``default_rng([seed, INTENSITY_STREAM])``), apart from the drop's.
INTENSITY_STREAM = 1


def _modelled_intensity(sensor: Sensor, cell: np.ndarray, xyz: np.ndarray, missing: np.ndarray,
                        seed: int) -> np.ndarray:
    """Intensities drawn from ``sensor.intensity`` for the ``missing`` ones of the returns ``xyz`` (sensor frame,
    one per ``cell`` of the whole range image, before the drop): by range and the incidence on that image, one
    uniform per image cell from ``default_rng([seed, INTENSITY_STREAM])`` (the same cell gets the same draw)."""
    from .raydrop import incidence_deg

    inc = incidence_deg(_returns_image(sensor, cell, xyz)).reshape(-1)[cell[missing]]
    gen = np.random.default_rng([int(seed) % 2**63, INTENSITY_STREAM])
    u = gen.random(sensor.n_beams * sensor.n_azimuth)[cell[missing]]
    return sensor.intensity.sample(np.linalg.norm(xyz[missing], axis=1), inc, u).astype(np.float32)


def _result(sensor, origin, method, cell, rng, intensity, labels, src, ray_drop, seed) -> ResampleResult:
    w = sensor.n_azimuth
    xyz = _directions(sensor)[cell] * np.asarray(rng, np.float64)[:, None]
    if sensor.beam_height_m is not None:  # the ray starts at its laser's source
        xyz[:, 2] += sensor.beam_heights()[(cell // w).astype(np.int32)]
    inten = None if intensity is None else np.asarray(intensity, np.float32).copy()
    missing = np.ones(len(cell), bool) if inten is None else ~np.isfinite(inten)
    modelled = sensor.intensity is not None and bool(missing.any())
    if modelled:
        drawn = _modelled_intensity(sensor, cell, xyz, missing, seed)
        if inten is None:
            inten = np.zeros(len(cell), np.float32)
        inten[missing] = drawn
    keep = _drop_mask(sensor, cell, xyz, ray_drop, seed)
    cell, xyz = cell[keep], xyz[keep]
    src = src[keep]
    row = (cell // w).astype(np.int32)
    xyz = xyz.astype(np.float32)
    inten = np.zeros(len(cell), np.float32) if inten is None else inten[keep]
    lab = None if labels is None else np.asarray(labels, np.uint32)[keep]
    return ResampleResult(
        xyz=xyz, intensity=inten, ring=sensor.ring_of_row(row), row=row, col=(cell % w).astype(np.int32),
        label=lab, source_index=src.astype(np.int64), origin=origin, sensor=sensor, method=method,
        intensity_modelled=int(missing[keep].sum()) if modelled else 0,
    )


# ----------------------------------------------------------------------------- z-buffer
def zbuffer(
    xyz: np.ndarray,
    sensor: Sensor,
    *,
    surfel_radius: float | np.ndarray = 0.05,
    origin=None,
    intensity: np.ndarray | None = None,
    labels: np.ndarray | None = None,
    ray_drop: RayDrop = 0.0,
    seed: int = 0,
    prefer_footprint: bool = True,
    secondary: np.ndarray | None = None,
    surface: Literal["nearest", "interpolate"] = "interpolate",
    surface_gap: tuple[float, float] = (0.3, 0.05),
) -> ResampleResult:
    """Project points into ``sensor``'s range image with surfel splatting; the nearest point wins each cell
    (see the module docstring for the rule; ``prefer_footprint=False`` ignores whether a disk covers the ray).
    ``secondary`` ranks the points: a bool per point (True = secondary), or a priority 0-3 per point (0 first).
    A point wins a cell only where no point of a better rank covers it with its disk (a fused scene's completed
    points never take a cell an observed point covers). ``surfel_radius``: one radius, or one per point.

    ``surface``: the range a cell returns. ``nearest`` keeps the winning (nearest) point's own range. With
    ``interpolate``, the cell's front surface is the entries of the winner's class (footprint flag and rank)
    from the nearest one back to the first gap in range larger than ``surface_gap = (metres, fraction of the
    range)`` (what is behind such a gap is occluded), and the range is interpolated, linearly in elevation, at
    the ray between the front entry nearest to the ray from below and the one from above (the nearer one alone
    where only one side has entries). On grazing surfaces
    (ground, facades) the nearest entry is the one furthest toward the sensor within the cell, so ``nearest``
    returns short; ``interpolate`` puts the return where the ray meets the sampled surface. Labels and
    intensity come from the entry nearer to the ray."""
    xyz = _check_inputs(xyz, intensity, labels)
    if secondary is not None:
        secondary = np.asarray(secondary)
        if len(secondary) != len(xyz):
            raise DataError(None, f"{len(secondary)} secondary flags for {len(xyz)} points")
        if secondary.dtype != bool and (secondary.min(initial=0) < 0 or secondary.max(initial=0) > 3):
            raise DataError(None, "z-buffer priorities must be 0-3")
    if len(xyz) >= 1 << 29:
        raise DataError(None, f"{len(xyz)} points: the z-buffer takes at most 2^29")
    radius = np.asarray(surfel_radius, dtype=np.float32)
    if radius.ndim and len(radius) != len(xyz):
        raise DataError(None, f"{len(radius)} surfel radii for {len(xyz)} points")
    if (radius < 0).any():
        raise DataError(None, f"surfel radius must be >= 0, got {float(radius.min())}")
    o = _origin(sensor, origin)
    h, w = sensor.n_beams, sensor.n_azimuth
    f32 = np.float32  # angles in float32 (1e-7 rad) halve the memory traffic; ranges of winners in float64
    lift = sensor.beam_height_m is not None  # lasers above the origin: each point seen from its beam's source
    if o.any() or lift:  # a copy: the origin moves, or z is lowered in place below
        p = np.asarray(xyz, dtype=f32) - o.astype(f32)
    else:
        p = np.asarray(xyz, dtype=f32)
    from .. import kernels as K

    asc, mids, top, bottom = _kernel_tables(sensor)
    if lift:
        heights = sensor.beam_heights().astype(f32)
        rho = np.hypot(p[:, 0], p[:, 1])
        src = np.zeros(len(p), f32)
        for _ in range(2):  # the nearest beam as seen from its own source (heights vary slowly across beams)
            row0 = K.nearest_rows(np.arctan2(p[:, 2] - src, rho), mids, h, f32(top), f32(bottom))
            src = heights[np.where(row0 >= 0, row0, np.where(p[:, 2] - src > 0, 0, h - 1))]
        p[:, 2] -= src
    r, e, az, a = _point_angles(p, radius)
    if surface not in ("nearest", "interpolate"):
        raise DataError(None, f"unknown surface rule {surface!r}; valid: nearest, interpolate")
    # every (point, row, column) entry: the nearest beam (within half a gap) united with every beam inside the
    # footprint [e - a, e + a]; per beam the columns whose ray crosses the disk, plus the point's own bin
    # (lidpm_data.kernels, compiled)
    near, r0, r1 = K.rows(r, e, a, asc, mids, f32(top), f32(bottom), float(sensor.min_range), float(sensor.max_range))
    el = sensor.elevations_rad().astype(f32)
    az_off = np.zeros(h, f32) if sensor.azimuth_offset_deg is None else \
        np.deg2rad(np.asarray(sensor.azimuth_offset_deg)).astype(f32)
    rank = np.zeros(0, np.uint8) if secondary is None else secondary.astype(np.uint8)
    cos_e = np.cos(e)
    scale = f32(w / (2.0 * np.pi))
    best, *entries = K.splat(r, e, az, a, cos_e, near, r0, r1, rank, el, az_off, scale, w, prefer_footprint,
                             surface == "interpolate")
    if surface == "interpolate":
        cells, winner, rng = K.front_surface(best, *entries, r, float(surface_gap[0]), float(surface_gap[1]))
    else:
        cells = np.nonzero(best != K.NO_WINNER)[0]
        winner = best[cells] & 0x1FFFFFFF
        rng = r[winner].astype(np.float64) if lift else \
            np.linalg.norm(np.asarray(xyz)[winner].astype(np.float64) - o, axis=1)
    inten = None if intensity is None else np.asarray(intensity)[winner]
    lab = None if labels is None else np.asarray(labels)[winner]
    return _result(sensor, o, "zbuffer", cells, rng, inten, lab, winner, ray_drop, seed)


# ----------------------------------------------------------------------------- ray casting
def reconstruct_mesh(
    xyz: np.ndarray,
    *,
    method: Literal["ball_pivoting", "poisson"] = "ball_pivoting",
    voxel_size: float = 0.2,
    viewpoint=(0.0, 0.0, 0.0),
    poisson_depth: int = 9,
) -> tuple[np.ndarray, np.ndarray]:
    """A triangle mesh (vertices float64 (V, 3), triangles int (F, 3)) through the points, after voxel
    downsampling; normals are estimated and oriented toward ``viewpoint`` (the source sensor)."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, dtype=np.float64)))
    pcd = pcd.voxel_down_sample(voxel_size)
    if len(pcd.points) < 4:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4.0 * voxel_size, max_nn=24))
    pcd.orient_normals_towards_camera_location(np.asarray(viewpoint, dtype=np.float64))
    if method == "poisson":
        mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=poisson_depth)
    elif method == "ball_pivoting":
        radii = o3d.utility.DoubleVector([voxel_size * f for f in BPA_RADII])
        mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(pcd, radii)
    else:
        raise DataError(None, f"unknown mesh method {method!r}; valid: ball_pivoting, poisson")
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles)


def _translation(o: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, 3] = o
    return pose


def cast_mesh(
    vertices: np.ndarray,
    triangles: np.ndarray,
    sensor: Sensor,
    *,
    pose: np.ndarray | None = None,
    face_labels: np.ndarray | None = None,
    ray_drop: RayDrop = 0.0,
    seed: int = 0,
) -> ResampleResult:
    """Scan a mesh with ``sensor`` at ``pose`` (4 x 4, sensor to mesh frame; identity when None). Labels come
    from the hit triangles. With an exact synthetic mesh this is the true new-sensor scan. ``origin`` of the
    result is the pose's translation; the points are in the sensor frame (``row``/``col`` index its rays)."""
    from .raycast import cast_sensor, make_scene

    pose = np.eye(4) if pose is None else np.asarray(pose, dtype=np.float64)
    if len(triangles) == 0:
        hits_cell = np.zeros(0, np.int64)
        return _result(sensor, pose[:3, 3].copy(), "mesh", hits_cell, np.zeros(0), None,
                       None if face_labels is None else np.zeros(0, np.uint32), hits_cell, ray_drop, seed)
    hits = cast_sensor(make_scene(vertices, triangles), sensor, pose)
    cell = hits.row.astype(np.int64) * sensor.n_azimuth + hits.col
    lab = None if face_labels is None else np.asarray(face_labels)[hits.triangle]
    return _result(sensor, pose[:3, 3].copy(), "mesh", cell, hits.range, None, lab,
                   np.full(len(cell), -1, np.int64), ray_drop, seed)


def raycast(
    xyz: np.ndarray,
    sensor: Sensor,
    *,
    origin=None,
    intensity: np.ndarray | None = None,
    labels: np.ndarray | None = None,
    mesh: Literal["ball_pivoting", "poisson"] = "ball_pivoting",
    voxel_size: float = 0.2,
    poisson_depth: int = 9,
    max_hit_distance: float = 0.3,
    max_hit_distance_per_m: float = 0.01,
    ray_drop: RayDrop = 0.0,
    seed: int = 0,
) -> ResampleResult:
    """Mesh the points, cast ``sensor``'s rays from ``origin`` and keep hits close to the input points."""
    from scipy.spatial import cKDTree

    from .raycast import cast_sensor, make_scene

    xyz = _check_inputs(xyz, intensity, labels)
    o = _origin(sensor, origin)
    pts = xyz.astype(np.float64)
    # only what the new sensor can reach matters (plus a margin for triangles crossing the limit)
    near = np.nonzero(np.linalg.norm(pts - o, axis=1) <= sensor.max_range + 2.0 * voxel_size)[0]
    verts, tris = reconstruct_mesh(pts[near], method=mesh, voxel_size=voxel_size, viewpoint=(0.0, 0.0, 0.0),
                                   poisson_depth=poisson_depth)
    empty = np.zeros(0, np.int64)
    if len(tris) == 0:
        return _result(sensor, o, "raycast", empty, np.zeros(0), None if intensity is None else np.zeros(0),
                       None if labels is None else np.zeros(0, np.uint32), empty, ray_drop, seed)
    hits = cast_sensor(make_scene(verts, tris), sensor, _translation(o))
    dist, nn = cKDTree(pts[near]).query(hits.xyz + o, k=1, workers=-1)
    ok = dist <= max_hit_distance + max_hit_distance_per_m * hits.range
    src = near[nn[ok]]
    cell = hits.row[ok].astype(np.int64) * sensor.n_azimuth + hits.col[ok]
    inten = None if intensity is None else np.asarray(intensity)[src]
    lab = None if labels is None else np.asarray(labels)[src]
    return _result(sensor, o, "raycast", cell, hits.range[ok], inten, lab, src, ray_drop, seed)


# ----------------------------------------------------------------------------- dispatch
def resample(
    xyz: np.ndarray,
    sensor: Sensor,
    config: ResampleConfig | None = None,
    *,
    intensity: np.ndarray | None = None,
    labels: np.ndarray | None = None,
    seed: int | None = None,
    secondary: np.ndarray | None = None,
    surfel_radius: float | np.ndarray | None = None,
) -> ResampleResult:
    """Resimulate with the method and settings of ``config``; ``seed`` overrides ``config.seed`` (per scan).
    ``secondary``: the z-buffer's point ranks (see :func:`zbuffer`); ``surfel_radius``: per-point disk radii
    instead of the config's; ray casting meshes all points."""
    cfg = config or ResampleConfig()
    seed = cfg.seed if seed is None else seed
    if cfg.method == "zbuffer":
        return zbuffer(xyz, sensor, surfel_radius=cfg.surfel_radius if surfel_radius is None else surfel_radius,
                       origin=cfg.mount_offset, intensity=intensity, labels=labels, ray_drop=cfg.ray_drop, seed=seed,
                       secondary=secondary, surface=cfg.surface)
    return raycast(xyz, sensor, origin=cfg.mount_offset, intensity=intensity, labels=labels, mesh=cfg.mesh,
                   voxel_size=cfg.voxel_size, poisson_depth=cfg.poisson_depth, max_hit_distance=cfg.max_hit_distance,
                   max_hit_distance_per_m=cfg.max_hit_distance_per_m, ray_drop=cfg.ray_drop, seed=seed)
