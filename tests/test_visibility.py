"""The label-free map: points other scans saw through are dynamic; occluded and never-seen points stay."""

from __future__ import annotations

import numpy as np
import pytest

from lidpm_data.drive.rangeimage import RangeImage
from lidpm_data.drive.visibility import ScanView, VisibilityConfig, dynamic_mask, seen_through
from lidpm_data.formats import kitti
from lidpm_data.sensors import get_sensor
from lidpm_data.synth.mesh import LabelledMesh, box, grid
from lidpm_data.synth.scanner import scan_mesh

SENSOR = get_sensor("hdl32e")
N_AZ = 720


def _street(extra: list[tuple[np.ndarray, np.ndarray]] = ()) -> LabelledMesh:
    """A road along x between two building fronts (y = +-10) ending at a third one (x = 60), with poles on the
    sidewalk. (A ray leaving the street without a return says nothing: a mover seen against an open end would
    stay in the map where only those rays passed it.)"""
    xy = np.stack(np.meshgrid(np.linspace(-60, 70, 66), np.linspace(-12, 12, 13), indexing="ij"), -1)
    parts = [LabelledMesh.of(*grid(xy, np.full(xy.shape[:2], -1.73)), 40),
             LabelledMesh.of(*box(np.array([-60, 10, -1.73]), np.array([70, 16, 10])), 50),
             LabelledMesh.of(*box(np.array([-60, -16, -1.73]), np.array([70, -10, 10])), 50),
             LabelledMesh.of(*box(np.array([60, -10, -1.73]), np.array([64, 10, 10])), 50)]  # the street's end
    for x in (6.0, 18.0):
        parts.append(LabelledMesh.of(*box(np.array([x, -8.2, -1.73]), np.array([x + 0.3, -7.9, 3.0])), 80))
    parts += [LabelledMesh.of(v, t, 254) for v, t in extra]
    return LabelledMesh.concat(parts)


def _pose(x: float) -> np.ndarray:
    p = np.eye(4)
    p[0, 3] = x
    return p


def _crossing_box(k: int) -> tuple[np.ndarray, np.ndarray]:
    """A pedestrian-sized box crossing the street in front of the car, 1.5 m further at every scan."""
    c = np.array([14.0, -6.0 + 1.5 * k])
    return box(np.array([c[0] - 0.3, c[1] - 0.3, -1.73]), np.array([c[0] + 0.3, c[1] + 0.3, 0.1]))


def _drive(root, n=8, labels=False):
    """Scans of the street from x = 0, 1, ..., with the crossing box at its place each time; a SemanticKITTI
    tree with poses (and labels when asked)."""
    scans, labs, poses = [], [], []
    for k in range(n):
        pts, lab = scan_mesh(_street([_crossing_box(k)]), SENSOR, _pose(float(k)), np.random.default_rng(k), N_AZ,
                             range_noise=0.01, drop_prob=0.0)
        scans.append(pts)
        labs.append(lab)
        poses.append(_pose(float(k)))
    kitti.write_sequence(root, "00", scans, labs if labels else None, lidar_pose=np.stack(poses), tr=None)
    return root


def test_a_point_seen_through_is_dynamic_and_an_occluded_one_is_kept():
    street = _street()
    pts, _ = scan_mesh(street, SENSOR, _pose(0.0), np.random.default_rng(0), N_AZ, range_noise=0.0, drop_prob=0.0)
    view = ScanView(RangeImage.from_points(pts[:, :3]), _pose(0.0))
    # in the street, at a person's height: the rays around it went on to the road or the buildings (free)
    ghost = np.array([[8.0, 6.0, 0.0], [20.0, 3.0, 0.0], [8.0, -4.0, -1.0]])
    assert seen_through(ghost, view).all()
    # right behind a pole as seen from the scan (the pole at x = 6..6.3, y = -8.2..-7.9): the rays stop at it
    behind = np.array([[7.0, -9.3, 0.5], [6.9, -9.4, 1.5]])
    assert not seen_through(behind, view).any()
    # on the road and on the building front: surfaces the rays end on are never free
    surface = np.array([[15.0, 2.0, -1.73], [25.0, -10.0, 2.0], [-12.0, 10.0, 4.0]])
    assert not seen_through(surface, view).any()
    # a ray without a return says nothing: above the buildings (sky)
    assert not seen_through(np.array([[5.0, 0.0, 14.0], [30.0, 0.0, 9.0]]), view).any()


def test_dynamic_mask_needs_min_seen_views():
    views = []
    for x in (0.0, 2.0, 4.0):
        pts, _ = scan_mesh(_street(), SENSOR, _pose(x), np.random.default_rng(1), N_AZ, 0.0, 0.0)
        views.append(ScanView(RangeImage.from_points(pts[:, :3]), _pose(x)))
    ghost = np.array([[9.0, 5.0, 0.0]])
    dyn, count = dynamic_mask(ghost, views, VisibilityConfig(min_seen=2))
    assert dyn.all() and count[0] == 2  # counting stops once it is enough
    dyn, count = dynamic_mask(ghost, views[:1], VisibilityConfig(min_seen=2))
    assert not dyn.any() and count[0] == 1


@pytest.mark.slow
def test_a_mover_crossing_the_street_leaves_no_trail_in_a_label_free_map(tmp_path):
    from lidpm_data.store import open_store
    from lidpm_data.store.build_config import BuildConfig
    from pipelines.build import build

    tree = _drive(tmp_path / "drive")
    maps = {}
    for mode in ("none", "visibility"):
        out = tmp_path / f"{mode}.zarr"
        build(tree, out, config=BuildConfig(map_dynamic=mode), until="map", scheduler="synchronous")
        st = open_store(out)
        assert st.map_record("00")["dynamic"] == mode
        maps[mode] = st.read_map("00")[0]

    def in_trail(points: np.ndarray) -> np.ndarray:
        inside = np.zeros(len(points), bool)
        for k in range(8):
            c = np.array([14.0, -6.0 + 1.5 * k])
            inside |= (np.abs(points[:, 0] - c[0]) < 0.35) & (np.abs(points[:, 1] - c[1]) < 0.35) & \
                (points[:, 2] > -1.6) & (points[:, 2] < 0.15)
        return inside

    trail_none, trail_vis = in_trail(maps["none"]).sum(), in_trail(maps["visibility"]).sum()
    assert trail_none > 200  # without the visibility test the crossing leaves a wall of points
    assert trail_vis <= 0.02 * trail_none
    # the static street stays: the road, the building fronts and the poles of the unfiltered map are all there
    from scipy.spatial import cKDTree

    static = maps["none"][~in_trail(maps["none"])]
    d, _ = cKDTree(maps["visibility"]).query(static)
    assert (d < 0.2).mean() > 0.98
    poles = (np.abs(static[:, 1] + 8.05) < 0.2) & (static[:, 2] > -1.5)
    assert poles.sum() > 20 and (d[poles] < 0.2).mean() > 0.95
