"""The sequence scene: what a whole drive saw around one scan, the source a new sensor is resimulated from.

For scan ``i`` of a sequence the scene holds, in scan ``i``'s sensor frame (as the scan recorded it):

* **observed** - every point of the scan itself (movers and everything that changed included, full density,
  its labels and intensity);
* **map** - the sequence's static map around the scan's pose (every scan of the drive, moving things removed by
  labels or by visibility; :mod:`lidpm_data.drive.visibility`), placed in the scan's own sweep when the scan was
  measured over a moving sweep (:func:`lidpm_data.drive.deskew.reskew`), so it lines up with the observed points;
* **completed** - points of a completion of the scan that lie where neither the scan nor the map has a point
  within ``near_radius`` and in space that no scan of a window around it observed as empty
  (:meth:`~lidpm_data.drive.rangeimage.RangeImage.free`): what no scan of the drive saw.

Every point says where it came from (``source``: 0 observed, 1 map, 2 completed). The z-buffer resimulates the
scene with measured points (observed and map alike: the nearest front surface wins, its range interpolated at
the ray) ranked before completed points (:func:`lidpm_data.sensors.resample.zbuffer`'s ``secondary``): a completed
point takes a cell only where no measured point covers it. Ranking observed points above the map was measured
and loses: where the new sensor's rays fall between the scan's rings (32 -> 64 beams, another mount), the map
has the surface right on the ray and the scan's nearest ring does not. Labels: the scan's own, the map's, and
for completed points those given (``completion_labels``: the labelled map's where it agrees,
:func:`lidpm_data.drive.confidence.vote_labels`), else 0 (unlabelled; never the nearest point's, a guess);
intensity: the scan's own, the map's where it has one, the nearest observed or map point's for completed points.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..errors import DataError
from ..geometry import transform
from .visibility import ScanView, seen_through

OBSERVED, MAP, COMPLETED = 0, 1, 2
SOURCE_NAMES = ("observed", "map", "completed")


class SceneConfig(BaseModel):
    """How a scan's scene is assembled and resimulated (saved with every output made from scenes)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    radius: float = Field(120.0, gt=0, description="map points within this distance of the scan's pose (m)")
    near_radius: float = Field(0.1, ge=0, description="completed points this close to an observed or map point "
                                                      "are dropped (m)")
    window: int = Field(10, ge=0, description="scans on either side whose observed free space removes "
                                              "completed points")
    free_margin: float = Field(0.3, ge=0, description="free space ends this far before a return (m)")
    free_margin_per_m: float = Field(0.01, ge=0, description="extra free-space margin per metre of distance")
    explained_voxel: float = Field(
        0.0, ge=0, description="map points in a voxel of this size that holds a point of the scan itself are left "
                               "out (0 = keep them all, the default: on the real drive the other scans' points of "
                               "the same surfaces help the interpolated returns, CD 0.121 vs 0.129 at 0.1 m)")
    drop_unanswered: bool = Field(True, description="leave out the map points toward which the scan's own rays got "
                                                    "no return (the car's body blocking the lowest lasers, "
                                                    "surfaces that absorb the laser): the new sensor gets none there")
    occluded_margin: float = Field(
        0.5, ge=0, description="for a new sensor at the scan's own origin, map points this far (plus 2 %) behind the "
                               "returns of both rays of the scan that bracket them (and their neighbours) are "
                               "left out: no ray from there can reach them (about 40 % of a street's map)")
    map_surfel_radius: float | None = Field(
        None, ge=0, description="z-buffer disk radius of map points (m); None = the resampling's surfel radius")
    completed_surfel_radius: float | None = Field(
        None, ge=0, description="z-buffer disk radius of completed points (m); None = the resampling's")


@dataclass
class Scene:
    """A scan's scene (scan frame, observed rows first, then map rows, then completed rows)."""

    xyz: np.ndarray  # (N, 3) float32
    source: np.ndarray  # (N,) uint8: OBSERVED, MAP or COMPLETED
    labels: np.ndarray | None = None  # (N,) uint32
    intensity: np.ndarray | None = None  # (N,) float32
    stats: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.xyz)

    def counts(self) -> dict[str, int]:
        return {name: int((self.source == k).sum()) for k, name in enumerate(SOURCE_NAMES)}

    def surfel_radii(self, default: float, cfg: SceneConfig) -> np.ndarray | float:
        """Per-point z-buffer disk radii: observed points ``default``, map and completed points as ``cfg``."""
        radii = [default,
                 default if cfg.map_surfel_radius is None else cfg.map_surfel_radius,
                 default if cfg.completed_surfel_radius is None else cfg.completed_surfel_radius]
        if radii[1] == radii[0] and radii[2] == radii[0]:
            return default
        return np.asarray(radii, np.float32)[self.source]


def _near(points: np.ndarray, reference: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """(within ``radius`` of a reference point, index of the nearest reference point) per point."""
    from scipy.spatial import cKDTree

    if len(points) == 0 or len(reference) == 0:
        return np.zeros(len(points), bool), np.zeros(len(points), np.int64)
    dist, idx = cKDTree(reference).query(points, k=1, workers=-1)
    return dist <= radius, idx


def build_scene(
    scan_xyz: np.ndarray,
    map_local: np.ndarray,
    cfg: SceneConfig | None = None,
    *,
    scan_labels: np.ndarray | None = None,
    scan_intensity: np.ndarray | None = None,
    map_labels: np.ndarray | None = None,
    map_intensity: np.ndarray | None = None,
    completion: np.ndarray | None = None,
    own_view: ScanView | None = None,
    views: Sequence[ScanView] = (),
    scan_pose: np.ndarray | None = None,
    completion_labels: np.ndarray | None = None,
) -> Scene:
    """The scene of one scan (module docstring). ``map_local``: the map around the scan in its frame (placed
    in the scan's own sweep when the scan was measured over a moving sweep); ``completion`` (scan frame) with
    ``own_view`` (the scan's own range image, identity pose) and ``views`` (the window's scans, world poses;
    ``scan_pose`` places the completion in the world) for its free-space test; ``completion_labels``: the
    completed points' labels (None: 0, when the scene has labels)."""
    cfg = cfg or SceneConfig()
    obs = np.asarray(scan_xyz, np.float32)[:, :3]
    if len(obs) == 0:
        raise DataError(None, "the scan is empty: no scene to build")
    mp = np.asarray(map_local, np.float32).reshape(-1, 3)
    for name, arr, n in (("scan labels", scan_labels, len(obs)), ("scan intensities", scan_intensity, len(obs)),
                         ("map labels", map_labels, len(mp)), ("map intensities", map_intensity, len(mp))):
        if arr is not None and len(arr) != n:
            raise DataError(None, f"{len(arr)} {name} for {n} points")
    n_comp = 0 if completion is None else len(np.asarray(completion).reshape(-1, 3))
    if completion_labels is not None and len(completion_labels) != n_comp:
        raise DataError(None, f"{len(completion_labels)} completed labels for {n_comp} completed points")
    explained = 0
    if cfg.explained_voxel > 0 and len(mp):
        from ..geometry import voxel_keys

        seen = np.unique(voxel_keys(obs, cfg.explained_voxel))
        keys = voxel_keys(mp, cfg.explained_voxel)
        pos = np.minimum(np.searchsorted(seen, keys), len(seen) - 1)
        fresh = seen[pos] != keys
        explained = int((~fresh).sum())
        mp = mp[fresh]
        map_labels = None if map_labels is None else np.asarray(map_labels)[fresh]
        map_intensity = None if map_intensity is None else np.asarray(map_intensity)[fresh]
    parts_xyz = [obs, mp]
    stats = {"observed": len(obs), "map": len(mp), "explained": explained, "completion": 0, "completed": 0,
             "near": 0, "free": 0}
    added = np.zeros((0, 3), np.float32)
    nearest_src = np.zeros(0, np.int64)
    added_labels = np.zeros(0, np.uint32)
    if completion is not None and len(completion):
        comp = np.asarray(completion, np.float32).reshape(-1, 3)
        known = np.concatenate([obs, mp])
        near, nearest_src = _near(comp, known, cfg.near_radius)
        free = np.zeros(len(comp), bool)
        if own_view is not None:
            free |= own_view.image.free(comp, cfg.free_margin, cfg.free_margin_per_m)
        if views:
            if scan_pose is None:
                raise DataError(None, "the window's free space needs the scan's pose")
            world = transform(comp, scan_pose)
            from .visibility import VisibilityConfig

            vcfg = VisibilityConfig(margin=cfg.free_margin, margin_per_m=cfg.free_margin_per_m)
            for view in views:
                rest = ~free & ~near
                if not rest.any():
                    break
                free[rest] |= seen_through(world[rest], view, vcfg)
        free &= ~near
        keep = ~near & ~free
        added, nearest_src = comp[keep], nearest_src[keep]
        if completion_labels is not None:
            added_labels = np.asarray(completion_labels, np.uint32)[keep]
        else:
            added_labels = np.zeros(len(added), np.uint32)
        stats.update(completion=len(comp), near=int(near.sum()), free=int(free.sum()), completed=int(keep.sum()))
        parts_xyz.append(added)
    source = np.concatenate([np.full(len(obs), OBSERVED, np.uint8), np.full(len(mp), MAP, np.uint8),
                             np.full(len(added), COMPLETED, np.uint8)])

    def carried(own, of_map, dtype, of_added=None):
        if own is None and of_map is None:
            return None
        own = np.zeros(len(obs), dtype) if own is None else np.asarray(own, dtype)
        of_map = np.zeros(len(mp), dtype) if of_map is None else np.asarray(of_map, dtype)
        both = np.concatenate([own, of_map])
        if not len(added):
            return both
        return np.concatenate([both, both[nearest_src] if of_added is None else of_added])

    return Scene(np.concatenate(parts_xyz), source, carried(scan_labels, map_labels, np.uint32, added_labels),
                 carried(scan_intensity, map_intensity, np.float32), stats)
