"""The sequence scene: what it holds, where each point comes from, and that it beats the raw scan (value test)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from lidpm_data.drive.rangeimage import RangeImage
from lidpm_data.drive.scene import COMPLETED, MAP, OBSERVED, SceneConfig, build_scene
from lidpm_data.drive.visibility import ScanView


def _cli(*args):
    from pipelines.cli import app

    return CliRunner().invoke(app, list(map(str, args)))


def _ring_scan(n_rings=16, n_az=360, radius=20.0):
    """A sensor at the origin inside a cylinder of radius 20 m: rings from +10 to -5 degrees, in ring order."""
    el = np.deg2rad(np.linspace(10, -5, n_rings))
    az = np.pi - 2 * np.pi * (np.arange(n_az) + 0.5) / n_az
    e, a = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    return (d * (radius / np.cos(e).reshape(-1, 1))).astype(np.float32)


def test_build_scene_keeps_every_observed_point_and_says_where_each_came_from():
    scan = _ring_scan()
    view = ScanView(RangeImage.from_points(scan), np.eye(4))
    rng = np.random.default_rng(0)
    map_pts = (rng.normal(size=(500, 3)) * [5, 5, 0.2] + [0, 0, 30]).astype(np.float32)  # above the rings
    completion = np.concatenate([
        scan[:50] + 0.02,  # on observed surfaces: explained, dropped
        np.array([[5.0, 0.0, 0.0], [0.0, -8.0, 0.5]], np.float32),  # inside the cylinder: seen through, dropped
        np.array([[3.0, 2.0, 25.0], [0.0, 0.0, -12.0]], np.float32),  # above / below every ring: kept
    ])
    labels = np.arange(len(scan), dtype=np.uint32)
    sc = build_scene(scan, map_pts, SceneConfig(), scan_labels=labels,
                     map_labels=np.full(len(map_pts), 70, np.uint32), completion=completion, own_view=view)
    assert sc.counts() == {"observed": len(scan), "map": 500, "completed": 2}
    assert (sc.source[:len(scan)] == OBSERVED).all() and (sc.source[len(scan):len(scan) + 500] == MAP).all()
    np.testing.assert_array_equal(sc.xyz[:len(scan)], scan)
    np.testing.assert_array_equal(sc.labels[:len(scan)], labels)
    np.testing.assert_allclose(sc.xyz[sc.source == COMPLETED], completion[-2:])
    assert sc.stats["near"] == 50 and sc.stats["free"] == 2
    # a completed point is never given its nearest point's label (here the map's 70): unlabelled without
    # completion labels, the given ones with them
    assert (sc.labels[sc.source == COMPLETED] == 0).all()
    given = np.arange(len(completion), dtype=np.uint32) + 100
    sc = build_scene(scan, map_pts, SceneConfig(), scan_labels=labels, map_labels=np.full(len(map_pts), 70, np.uint32),
                     completion=completion, own_view=view, completion_labels=given)
    np.testing.assert_array_equal(sc.labels[sc.source == COMPLETED], given[-2:])
    with pytest.raises(Exception, match="completed labels"):
        build_scene(scan, map_pts, completion=completion, completion_labels=given[:3])


def test_map_points_the_scan_measured_itself_are_left_out():
    scan = _ring_scan()
    twins = scan[::10].copy()  # the same surface, in the same 10 cm voxels
    sc = build_scene(scan, twins, SceneConfig(explained_voxel=0.1))
    assert sc.stats["explained"] == len(twins) and sc.counts()["map"] == 0
    keep = build_scene(scan, twins, SceneConfig())  # the default keeps the other scans' points of the same surface
    assert keep.stats["explained"] == 0 and keep.counts()["map"] == len(twins)


def test_completed_points_rank_after_measured_ones():
    """A completion in front of the observed wall (a ghost the free-space test did not get to remove): ranked
    after the measured points it takes no cell a measured point lands in, and without ranks it would."""
    from lidpm_data.sensors import get_sensor
    from lidpm_data.sensors.resample import zbuffer
    from pipelines.scenes import scene_ranks

    sensor = get_sensor("hdl32e")
    scan = _ring_scan(32, 720, 15.0)
    front = scan[::3] * 0.8
    sc = build_scene(scan, np.zeros((0, 3)), SceneConfig(near_radius=0.0), completion=front)
    assert sc.counts()["completed"] == len(front)
    measured = zbuffer(scan, sensor, prefer_footprint=False)
    cells = set((measured.row.astype(np.int64) * sensor.n_azimuth + measured.col).tolist())
    ranked = zbuffer(sc.xyz, sensor, secondary=scene_ranks(sc), prefer_footprint=False)
    won = ranked.row.astype(np.int64) * sensor.n_azimuth + ranked.col
    by_completed = won[sc.source[ranked.source_index] == COMPLETED]
    assert not set(by_completed.tolist()) & cells
    plain = zbuffer(sc.xyz, sensor, prefer_footprint=False)
    assert (sc.source[plain.source_index] == COMPLETED).mean() > 0.2  # the nearer ghost would win


@pytest.fixture(scope="module")
def value_world(tmp_path_factory):
    """A seeded synthetic drive (16 HDL-64E scans at 1024 columns) and its two stores: labelled and label-free."""
    from lidpm_data.synth import SynthConfig, generate_world
    from pipelines.build import build

    base = tmp_path_factory.mktemp("value")
    root = generate_world(base / "world", SynthConfig(n_scans=16, seed=21, n_azimuth=1024))
    nolab = base / "nolabels" / "sequences" / "00"
    nolab.mkdir(parents=True)
    for name in ("velodyne", "poses.txt", "calib.txt", "synth"):
        src = root / "sequences" / "00" / name
        (shutil.copytree if src.is_dir() else shutil.copy)(src, nolab / name)
    stores = {}
    for mode, tree in (("labels", root), ("visibility", base / "nolabels")):
        stores[mode] = base / f"{mode}.zarr"
        build(tree, stores[mode], until="map", scheduler="threads")
    return root, stores, base


def _score(pred: np.ndarray, true: np.ndarray, max_range: float = 48.0) -> tuple[float, float]:
    from lidpm_data.metrics import nn_distances

    p = pred[np.linalg.norm(pred, axis=1) < max_range]
    t = true[np.linalg.norm(true, axis=1) < max_range]
    d_pt, d_tp = nn_distances(p, t), nn_distances(t, p)
    return float((d_pt.mean() + d_tp.mean()) / 2), float((d_tp < 0.2).mean())


@pytest.mark.slow
def test_value_the_store_scene_beats_resampling_the_raw_scan(value_world):
    """The product's promise, held in CI: on a seeded synthetic drive, resimulating HDL-32E scans from the store
    (`resample STORE --stage scene`: the scan plus the drive's map) beats resampling the raw scan on Chamfer
    distance and coverage at 0.2 m against the exact truth (the mesh at that time, movers included), from a
    labelled and from a label-free build."""
    from lidpm_data.formats import kitti
    from lidpm_data.sensors import get_sensor
    from lidpm_data.sensors.resample import cast_mesh
    from lidpm_data.synth import load_truth

    root, stores, base = value_world
    truth = load_truth(root / "sequences" / "00")
    sensor = get_sensor("hdl32e")
    scans = (4, 8, 12)
    raw = _cli("resample", root, "--sensor", "32beam", "--out", base / "raw32")
    assert raw.exit_code == 0, raw.output
    raw_seq = kitti.open_sequence(base / "raw32", "00")
    trees = {}
    for mode, store in stores.items():
        res = _cli("resample", store, "--stage", "scene", "--sensor", "32beam", "--out", base / f"scene32_{mode}")
        assert res.exit_code == 0, res.output
        assert not list((base / f"scene32_{mode}").rglob(".lidpm-writer.lock"))  # a finished tree: no lock node
        trees[mode] = kitti.open_sequence(base / f"scene32_{mode}", "00")
    for i in scans:
        v, f = truth.mesh_at(i)[:2]
        true = cast_mesh(v, f, sensor, pose=truth.lidar_poses[i]).xyz
        cd_raw, cov_raw = _score(raw_seq.read_scan(i)[:, :3], true)
        for mode, tree in trees.items():
            k = tree.scan_ids.index(f"{i:06d}")
            cd, cov = _score(tree.read_scan(k)[:, :3], true)
            assert cd < 0.9 * cd_raw and cov > cov_raw + 0.05, (mode, i, cd, cd_raw, cov, cov_raw)
            src = np.fromfile(base / f"scene32_{mode}" / "sequences/00/source" / f"{i:06d}.bin", np.uint8)
            assert len(src) == len(tree.read_scan(k)) and (src == MAP).mean() > 0.05  # the map fills rays


def test_the_build_keeps_each_scans_rings_and_scenes_read_them(tmp_path, monkeypatch):
    """`build` keeps every scan's recovered rings beside its points (range images need no second recovery): they
    equal a fresh recovery from the raw scan, and a scene made from them equals one made without them (a store
    built before rings were kept)."""
    from lidpm_data.drive.rings import recover_rings
    from lidpm_data.store import Store, open_store
    from lidpm_data.synth import SynthConfig, generate_world
    from pipelines.build import build
    from pipelines.scenes import StoreScenes

    root = generate_world(tmp_path / "world", SynthConfig(n_scans=4, seed=3, n_azimuth=512))
    store = tmp_path / "s.zarr"
    build(root, store, until="map", scheduler="threads")
    st = open_store(store)
    for i in range(4):
        kept, fresh = st.read_rings("00", i), recover_rings(st.read_raw("00", i)[0][:, :3])
        np.testing.assert_array_equal(kept.row, fresh.row)
        np.testing.assert_array_equal(kept.beams.tan_e, fresh.beams.tan_e)
        np.testing.assert_array_equal(kept.beams.height, fresh.beams.height)
        assert (kept.beams.n_azimuth, kept.beams.source, kept.as_recorded) == \
               (fresh.beams.n_azimuth, fresh.beams.source, fresh.as_recorded) == (512, "point order", True)
        assert kept.confidence == pytest.approx(fresh.confidence, abs=1e-3) and kept.confidence["assigned"] == 1.0
    with_rings = StoreScenes(st).scene("00", 2, same_origin=True)
    monkeypatch.setattr(Store, "read_rings", lambda self, seq, i, counts=None: None)
    without = StoreScenes(open_store(store)).scene("00", 2, same_origin=True)
    for name in ("xyz", "source", "labels", "intensity"):
        np.testing.assert_array_equal(getattr(with_rings, name), getattr(without, name))
    assert with_rings.counts()["map"] > 0
