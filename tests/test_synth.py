"""The synthetic SemanticKITTI world: structure, conventions, determinism and ground-truth consistency."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from lidpm_data.errors import DataError
from lidpm_data.formats import kitti
from lidpm_data.formats.labels import MOVING_CLASSES, split_label, static_mask
from lidpm_data.sensors import get_sensor
from lidpm_data.synth import SynthConfig, generate_world, load_truth
from lidpm_data.synth.mesh import rot_z

STATIC_IDS = {10, 40, 44, 48, 50, 51, 70, 71, 72, 80, 81}


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _world_points(seq: kitti.Sequence, i: int) -> tuple[np.ndarray, np.ndarray]:
    pts, lab = seq.read(i)
    pose = seq.poses[i]
    return pts[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3], lab


def _mesh_distance(vertices, triangles, xyz) -> tuple[np.ndarray, np.ndarray]:
    """Unsigned distance to the mesh and the closest triangle id."""
    import open3d as o3d

    from lidpm_data.sensors.raycast import make_scene

    scene = make_scene(vertices, triangles)
    q = o3d.core.Tensor(xyz.astype(np.float32))
    ans = scene.compute_closest_points(q)
    d = np.linalg.norm(ans["points"].numpy() - xyz, axis=1)
    return d, ans["primitive_ids"].numpy().astype(np.int64)


def _inside_box(xyz: np.ndarray, box, margin: float = 0.0) -> np.ndarray:
    local = (xyz - box.center) @ rot_z(box.yaw)  # world -> box frame
    return np.all(np.abs(local) <= box.half_extents + margin, axis=1)


@pytest.fixture(scope="module")
def seq(synth_world) -> kitti.Sequence:
    return kitti.open_sequence(synth_world, "00")


@pytest.fixture(scope="module")
def truth(synth_world):
    return load_truth(synth_world / "sequences" / "00")


def test_determinism_per_seed(tmp_path):
    cfg = SynthConfig(sequences=["03"], n_scans=2, n_azimuth=256, seed=7)
    a = _digest(generate_world(tmp_path / "a", cfg))
    b = _digest(generate_world(tmp_path / "b", cfg))
    assert a == b and any(k.endswith(".bin") for k in a)
    c = _digest(generate_world(tmp_path / "c", cfg.model_copy(update={"seed": 8})))
    assert c["sequences/03/velodyne/000000.bin"] != a["sequences/03/velodyne/000000.bin"]
    assert c["sequences/03/synth/mesh.ply"] != a["sequences/03/synth/mesh.ply"]


def test_reads_back_through_kitti_readers(synth_world, seq):
    assert kitti.list_sequences(synth_world) == ["00"]
    assert len(seq) == 8 and seq.scan_ids[0] == "000000"
    np.testing.assert_allclose(seq.tr, kitti.KITTI_TR, atol=1e-12)
    np.testing.assert_allclose(seq.poses[0], np.eye(4), atol=1e-9)
    np.testing.assert_allclose(seq.camera_poses[0], np.eye(4), atol=1e-9)
    for i in range(len(seq)):
        pts, lab = seq.read(i)
        assert pts.dtype == np.float32 and pts.shape[1] == 4 and len(lab) == len(pts) > 10_000
        assert 0.0 <= pts[:, 3].min() and pts[:, 3].max() <= 1.0
    # the ego drives ~1 m per scan and starts turning left
    steps = np.linalg.norm(np.diff(seq.poses[:, :3, 3], axis=0), axis=1)
    assert np.all(np.abs(steps - 1.0) < 0.01)
    yaw = np.arctan2(seq.poses[:, 1, 0], seq.poses[:, 0, 0])
    assert yaw[0] == pytest.approx(0.0, abs=1e-9) and yaw[-1] > 0.02


def test_hdl64e_ring_structure(seq):
    table = np.asarray(get_sensor("hdl64e").elevation_deg)
    pts = seq.read_scan(0)[:, :3].astype(np.float64)
    elev = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
    err = np.abs(elev[:, None] - table[None]).min(axis=1)
    assert err.max() < 0.05
    ring = np.abs(elev[:, None] - table[None]).argmin(axis=1)
    assert len(np.unique(ring)) == 64
    # azimuths sit on the 512-column grid (noise is along the ray)
    az = np.arctan2(pts[:, 1], pts[:, 0])
    col = (np.pi - az) / (2 * np.pi) * 512 - 0.5
    assert np.abs(col - np.round(col)).max() < 0.01


def test_labels_bit_split(seq):
    _, lab = seq.read(0)
    sem, inst = split_label(lab)
    np.testing.assert_array_equal(lab, sem.astype(np.uint32) | (inst.astype(np.uint32) << 16))
    assert set(np.unique(sem).tolist()) <= STATIC_IDS | {252, 254}
    things = np.isin(sem, [10, 252, 254])
    assert np.all(inst[things] > 0) and np.all(inst[~things] == 0)
    for i in np.unique(inst[things]):  # one class per instance
        assert len(np.unique(sem[inst == i])) == 1


def test_contains_moving_points_inside_their_boxes(seq, truth):
    n_moving = 0
    for i in range(len(seq)):
        xyz, lab = _world_points(seq, i)
        sem, inst = split_label(lab)
        moving = np.isin(sem, MOVING_CLASSES)
        n_moving += moving.sum()
        boxes = truth.moving_boxes(i)
        near = np.zeros(len(xyz), bool)
        inside = np.zeros(len(xyz), bool)
        for b in boxes:
            assert b.label in (252, 254)
            near |= _inside_box(xyz, b, margin=0.08)  # 2 cm range noise, 4 sigma
            inside |= _inside_box(xyz, b)
        assert near[moving].all()
        assert not inside[static_mask(sem)].any()  # boxes are clear of the static world
    assert n_moving > 500
    sems = set()
    for i in range(len(seq)):
        sems |= set(np.unique(split_label(seq.read_labels(i))[0]).tolist())
    assert {252, 254} <= sems


def test_static_mesh_clear_of_moving_boxes(truth):
    pts, lab = truth.sample_static(200_000)
    assert set(np.unique(lab).tolist()) == STATIC_IDS
    d, _ = _mesh_distance(truth.vertices, truth.triangles, pts)
    assert np.quantile(d, 0.99) < 1e-4 and d.max() < 0.01  # on the mesh (open3d's float32 closest point)
    from scipy.spatial import cKDTree

    tree = cKDTree(pts)
    for i in range(truth.n_scans):
        boxes = truth.moving_boxes(i)
        assert boxes
        for b in boxes:
            cand = tree.query_ball_point(b.center, float(np.linalg.norm(b.half_extents)))
            assert not _inside_box(pts[cand], b).any()


def test_pose_convention_static_points_coincide(seq, truth):
    """Static points of two scans, taken to the world with the poses read back, lie on the static mesh."""
    for i in (0, len(seq) - 1):
        xyz, lab = _world_points(seq, i)
        keep = static_mask(split_label(lab)[0])
        d, _ = _mesh_distance(truth.vertices, truth.triangles, xyz[keep])
        assert np.median(d) < 0.02 and np.quantile(d, 0.99) < 0.08
    # the same check with raw (camera-frame) poses fails: the convention matters
    pts, lab = seq.read(len(seq) - 1)
    cam = seq.camera_poses[len(seq) - 1]
    wrong = pts[:, :3].astype(np.float64) @ cam[:3, :3].T + cam[:3, 3]
    d, _ = _mesh_distance(truth.vertices, truth.triangles, wrong[static_mask(split_label(lab)[0])])
    assert np.median(d) > 0.2
    # and scans 0 and 7 overlap point to point
    from scipy.spatial import cKDTree

    a, la = _world_points(seq, 0)
    b, lb = _world_points(seq, len(seq) - 1)
    a, b = a[static_mask(split_label(la)[0])], b[static_mask(split_label(lb)[0])]
    near = np.linalg.norm(b, axis=1) < 15  # dense region, seen by both
    dist, _ = cKDTree(a).query(b[near])
    assert np.median(dist) < 0.15


def test_mesh_at_explains_every_point(seq, truth):
    i = 3
    xyz, lab = _world_points(seq, i)
    v, t, fl, fi = truth.mesh_at(i, with_instances=True)
    d, tri = _mesh_distance(v, t, xyz)
    assert np.quantile(d, 0.99) < 0.08
    close = d < 0.02
    sem, inst = split_label(lab)
    assert np.mean(fl[tri[close]] == sem[close]) > 0.99
    assert np.mean(fi[tri[close]] == inst[close]) > 0.99
    assert len(t) > len(truth.triangles)  # the moving objects are added


def test_truth_files_and_mesh_ply(truth, synth_world):
    import open3d as o3d

    assert truth.vertices.dtype == np.float64 and truth.triangles.shape[1] == 3
    assert len(truth.face_labels) == len(truth.triangles)
    assert set(np.unique(truth.face_labels).tolist()) == STATIC_IDS
    road = truth.vertices[np.unique(truth.triangles[truth.face_labels == 40])]
    np.testing.assert_allclose(road[:, 2], -1.73, atol=1e-9)
    m = o3d.io.read_triangle_mesh(str(synth_world / "sequences" / "00" / "synth" / "mesh.ply"))
    assert len(m.triangles) == len(truth.triangles)
    np.testing.assert_allclose(np.asarray(m.vertices), truth.vertices, atol=1e-9)
    assert truth.sensor.name == "hdl64e" and truth.config.n_azimuth == 512
    np.testing.assert_allclose(truth.lidar_poses[0], np.eye(4), atol=1e-9)
    with pytest.raises(IndexError):
        truth.moving_boxes(truth.n_scans)


def test_full_density_scan_has_100k_points(tmp_path):
    root = generate_world(tmp_path, SynthConfig(sequences=["00"], n_scans=1, seed=1))
    pts = kitti.open_sequence(root, "00").read_scan(0)
    assert 100_000 < len(pts) <= 64 * 2048


def test_config_rejects_unknown_and_bad_fields():
    with pytest.raises(ValueError):
        SynthConfig(n_scanz=3)
    with pytest.raises(ValueError):
        SynthConfig(sequences=["x1"])
    assert SynthConfig(sequences=[8, "0"]).sequences == ["08", "00"]


def test_load_truth_refuses_non_synthetic(tmp_path):
    kitti.write_sequence(tmp_path, "00", [np.zeros((5, 4), np.float32)])
    with pytest.raises(DataError, match="not a synthetic sequence"):
        load_truth(tmp_path / "sequences" / "00")


def test_cli_synth_writes_and_refuses(tmp_path):
    from pipelines.cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["synth", str(tmp_path / "out"), "--sequences", "1,8", "--scans", "2",
                              "--azimuth", "128", "--seed", "4"])
    assert res.exit_code == 0, res.output
    assert "wrote 2 sequence(s) (01, 08) x 2 scans" in res.output
    assert kitti.list_sequences(tmp_path / "out") == ["01", "08"]
    res = runner.invoke(app, ["synth", str(tmp_path / "out"), "--scans", "1", "--azimuth", "128", "-s", "01"])
    assert res.exit_code == 0, res.output  # a synthetic sequence may be regenerated
    assert len(kitti.open_sequence(tmp_path / "out", "01")) == 1
    kitti.write_sequence(tmp_path / "real", "00", [np.zeros((5, 4), np.float32)])
    res = runner.invoke(app, ["synth", str(tmp_path / "real"), "--scans", "1", "--azimuth", "64"])
    assert res.exit_code == 2 and "refusing to overwrite" in res.output
    assert len(kitti.open_sequence(tmp_path / "real", "00")) == 1
    res = runner.invoke(app, ["synth", str(tmp_path / "x"), "--sensor", "nosuch"])
    assert res.exit_code == 2 and "unknown sensor" in res.output
    assert not (tmp_path / "x" / "sequences").exists()
