"""Sequence scenes of a build store's scans (:mod:`lidpm_data.drive.scene` wired to :mod:`lidpm_data.store`).

:class:`StoreScenes` assembles the scene of a store scan: the raw scan as recorded, the sequence's map around
its pose (placed in the scan's own sweep when the map was deskewed, minus the map points toward which the
scan's own rays got no return), and optionally a completion of the scan limited to what no scan of a window
around it observed. Per sequence it keeps the map in memory and the last window's range images, so consecutive
scans of a sequence cost one new range image each.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from lidpm_data.drive.scene import COMPLETED, Scene, SceneConfig
from lidpm_data.errors import DataError


def scan_view(store, seq: str, j: int, poses: np.ndarray, deskewed: bool, sweep, counts: dict | None = None,
              raw: dict | None = None):
    """What scan ``j`` of a store observed (a :class:`~lidpm_data.drive.visibility.ScanView`): its range image from
    the raw points as recorded (with the rings the build kept), and, for a map built from deskewed scans, the
    sensor's motion over its sweep and when the sweep passed each azimuth (from the scan's own per-point times when
    the drive gave them, else ``sweep`` resolved on the scan). ``counts``: the raw record's counts (default: read
    from the record); ``raw``: the scan's raw arrays when the caller read them already."""
    from lidpm_data.drive.deskew import Sweep
    from lidpm_data.drive.rangeimage import RangeImage
    from lidpm_data.drive.visibility import ScanView

    raw = store.read_stage(seq, j, "raw", counts) if raw is None else raw
    xyz = raw["points"][:, :3]
    image = RangeImage.from_points(xyz, store.read_rings(seq, j, counts))
    if not deskewed:
        return ScanView(image, poses[j])
    if "time" in raw:
        how = Sweep.from_times(xyz, raw["time"].astype(np.float64) / store.scan_period(seq))
    else:
        how = sweep.resolved(xyz)
    return ScanView(image, poses[j], store.sweep_motion(seq, j), how)


class StoreScenes:
    """Scenes of the scans of one store (read-only)."""

    def __init__(self, store, cfg: SceneConfig | None = None):
        self.store = store
        self.cfg = cfg or SceneConfig()
        self.build_cfg = store.build_config
        self._maps: dict[str, tuple] = {}
        self._views: OrderedDict = OrderedDict()

    # ------------------------------------------------------------------ per sequence
    def _map(self, seq: str):
        if seq not in self._maps:
            rec = self.store.map_record(seq)
            if not rec.get("done"):
                raise DataError(self.store.path, f"sequence {seq}: the map is not built (run lidpm-data build)")
            pts, labels = self.store.read_map(seq)
            self._maps = {seq: (pts, labels, self.store.read_map_intensity(seq), self.store.map_index(seq),
                                bool(rec.get("deskewed", False)))}
        return self._maps[seq]

    def map_rows_near(self, seq: str, pose: np.ndarray, radius: float | None = None,
                      ) -> tuple[np.ndarray, np.ndarray]:
        """(rows of the map within ``radius`` (x/y; default ``cfg.radius``) of the pose, those points in the
        pose's frame (float64))."""
        from lidpm_data.geometry import invert_pose
        from lidpm_data.kernels import near_in_frame

        radius = self.cfg.radius if radius is None else radius
        pts, _, _, index, _ = self._map(seq)
        ranges = np.asarray(index.ranges_near(pose[:3, 3], radius), np.int64).reshape(-1, 2)
        return near_in_frame(pts, ranges[:, 0].copy(), ranges[:, 1].copy(), float(pose[0, 3]), float(pose[1, 3]),
                             float(radius), invert_pose(pose))

    def labelled_map(self, seq: str, pose: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """(points in the pose's frame (float64), their labels) of the map within ``radius`` (x/y) of the pose:
        what completed points are labelled from; empty when the sequence has no built map."""
        if not self.store.map_record(seq).get("done"):
            return np.zeros((0, 3)), np.zeros(0, np.uint32)
        rows, local = self.map_rows_near(seq, pose, radius)
        return local, np.asarray(self._map(seq)[1])[rows].astype(np.uint32)

    def visible_map(self, seq: str, pose: np.ndarray, own, same_origin: bool) -> tuple[np.ndarray, np.ndarray]:
        """(rows, points in the scan's frame as float32) of the map around the pose that a sensor at the scan's
        origin can get a return from: placed in the scan's own sweep when the scan was measured over one, and
        without the points toward which the scan's own rays (``own``, its :class:`ScanView`) got none nor, for a
        sensor at the scan's own origin (``same_origin``), those hidden behind what it saw
        (:meth:`~lidpm_data.drive.rangeimage.RangeImage.visible`)."""
        from lidpm_data.drive.deskew import reskew

        near, local = self.map_rows_near(seq, pose)
        if own.motion is not None:
            local = reskew(local, own.motion, own.sweep)
        kept, local = own.image.visible(local, self.cfg.occluded_margin, drop_unanswered=self.cfg.drop_unanswered,
                                        drop_hidden=same_origin and self.cfg.occluded_margin > 0)
        return near[kept], local

    def deskewed(self, seq: str) -> bool:
        return self._map(seq)[4]

    def view(self, seq: str, j: int, raw: dict | None = None):
        """What scan ``j`` observed (:func:`scan_view`), kept for the next scans; ``raw``: its raw arrays when the
        caller has them."""
        key = (seq, j)
        if key in self._views:
            self._views.move_to_end(key)
            return self._views[key]
        v = scan_view(self.store, seq, j, self.store.poses(seq), self.deskewed(seq), self.build_cfg.sweep(), raw=raw)
        self._views[key] = v
        while len(self._views) > 2 * self.cfg.window + 3:
            self._views.popitem(last=False)
        return v

    # ------------------------------------------------------------------ one scene
    def scene(self, seq: str, i: int, completion: np.ndarray | None = None, same_origin: bool = False,
              completion_labels: np.ndarray | None = None) -> Scene:
        """The scene of scan ``(seq, i)``; with ``completion`` (the scan's frame), its completed points where no
        scan of the window observed anything (``completion_labels``: their labels; None: 0). ``same_origin``: the
        scene is for a sensor at the scan's own origin, so the map points hidden behind what the scan saw are left
        out (``cfg.occluded_margin``)."""
        from lidpm_data.drive.scene import build_scene
        from lidpm_data.drive.visibility import ScanView

        arrays = self.store.read_stage(seq, i, "raw")
        raw, labels = arrays["points"], arrays.get("labels")
        xyz = raw[:, :3]
        poses = self.store.poses(seq)
        pose = poses[i]
        own = self.view(seq, i, arrays)
        rows, local = self.visible_map(seq, pose, own, same_origin)
        _, all_labels, all_inten, _, _ = self._map(seq)
        map_labels = all_labels[rows]
        map_inten = None if all_inten is None else all_inten[rows]
        views = []
        if completion is not None and self.cfg.window:
            done = set(self.store.map_scans(seq))
            views = [self.view(seq, j) for j in range(i - self.cfg.window, i + self.cfg.window + 1)
                     if j != i and j in done]
        sc = build_scene(xyz, local, self.cfg, scan_labels=labels, scan_intensity=raw[:, 3],
                         map_labels=None if labels is None else map_labels.astype(np.uint32),
                         map_intensity=map_inten, completion=completion,
                         own_view=ScanView(own.image, np.eye(4)), views=views, scan_pose=pose,
                         completion_labels=completion_labels)
        return sc

    def stored_scene(self, run: str, seq: str, i: int, same_origin: bool = False) -> Scene:
        """The scene of a run's scan from its stored completed part (see :meth:`Store.read_scene`)."""
        arrays, attrs = self.store.read_scene(run, seq, i)
        base = self.scene(seq, i, same_origin=same_origin)
        comp = arrays["completed"]
        n = len(comp)
        src = np.concatenate([base.source, np.full(n, COMPLETED, np.uint8)])

        def extend(a, b, dtype):
            if a is None:
                return None
            return np.concatenate([a, np.zeros(n, dtype) if b is None else np.asarray(b, dtype)])

        return Scene(np.concatenate([base.xyz, comp]), src, extend(base.labels, arrays.get("labels"), np.uint32),
                     extend(base.intensity, arrays.get("intensity"), np.float32), {**base.stats, **attrs})


def scene_ranks(scene: Scene) -> np.ndarray:
    """The z-buffer ranks of a scene: measured points (observed or map) first, completed points after them."""
    return (scene.source == COMPLETED).astype(np.uint8)
