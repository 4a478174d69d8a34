"""Dataset and point-cloud I/O: round trips, layouts, the pose convention, bad input through the CLI."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from lidpm_data.errors import DataError
from lidpm_data.formats import kitti, labels
from lidpm_data.formats.pointio import Cloud, read_cloud, write_cloud

RNG = np.random.default_rng(0)


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    a = rng.uniform(-np.pi, np.pi)
    p = np.eye(4)
    p[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    p[:3, 3] = rng.normal(size=3) * 10
    return p


def _tree(tmp_path, n_scans=3, n=100, sequence="08"):
    scans = [RNG.normal(size=(n, 4)).astype(np.float32) for _ in range(n_scans)]
    labs = [labels.join_label(RNG.integers(0, 260, n), RNG.integers(0, 5, n)) for _ in range(n_scans)]
    poses = np.stack([_random_pose(RNG) for _ in range(n_scans)])
    kitti.write_sequence(tmp_path / "ds", sequence, scans, labs, lidar_pose=poses)
    return tmp_path / "ds", scans, labs, poses


def test_sequence_round_trip(tmp_path):
    root, scans, labs, poses = _tree(tmp_path)
    seq = kitti.open_sequence(root, "8")
    assert seq.sequence == "08" and len(seq) == 3
    for i in range(3):
        pts, lab = seq.read(i)
        np.testing.assert_array_equal(pts, scans[i])
        np.testing.assert_array_equal(lab, labs[i])
    # camera-frame poses on disk, lidar poses back through inv(Tr) P Tr
    np.testing.assert_allclose(seq.poses, poses, atol=1e-9)
    assert not np.allclose(seq.camera_poses, poses, atol=1e-3)
    np.testing.assert_allclose(seq.tr, kitti.KITTI_TR)


def test_raw_poses_without_calib(tmp_path):
    poses = np.stack([_random_pose(RNG) for _ in range(2)])
    kitti.write_sequence(tmp_path, "00", [np.zeros((4, 4), np.float32)] * 2, lidar_pose=poses, tr=None)
    seq = kitti.open_sequence(tmp_path, "00")
    assert seq.calib is None
    np.testing.assert_allclose(seq.poses, poses, atol=1e-9)


@pytest.mark.parametrize("layout", ["root", "dataset", "single"])
def test_three_root_layouts(tmp_path, layout):
    root, *_ = _tree(tmp_path, n_scans=1)
    if layout == "dataset":
        (tmp_path / "wrap").mkdir()
        root.rename(tmp_path / "wrap" / "dataset")
        root = tmp_path / "wrap"
        assert kitti.list_sequences(root) == ["08"]
        seq = kitti.open_sequence(root, "08")
    elif layout == "single":
        seq = kitti.open_sequence(root / "sequences" / "08")
        assert kitti.list_sequences(root / "sequences" / "08") == ["08"]
    else:
        assert kitti.list_sequences(root) == ["08"]
        seq = kitti.open_sequence(root, 8)
    assert seq.sequence == "08" and len(seq) == 1


def test_natural_scan_order(tmp_path):
    vel = tmp_path / "sequences" / "00" / "velodyne"
    for name in ("10", "9", "000100"):
        kitti.write_bin(vel / f"{name}.bin", np.zeros((1, 4), np.float32))
    assert kitti.open_sequence(tmp_path, "00").scan_ids == ["9", "10", "000100"]


def test_label_bit_split():
    raw = np.array([(7 << 16) | 252, 40, (65535 << 16) | 65535], dtype=np.uint32)
    sem, inst = labels.split_label(raw)
    assert sem.tolist() == [252, 40, 65535] and inst.tolist() == [7, 0, 65535]
    np.testing.assert_array_equal(labels.join_label(sem, inst), raw)
    assert labels.static_mask(np.array([0, 1, 2, 40, 251, 252, 259, 260])).tolist() == [
        False, False, True, True, True, False, False, False]


def test_label_table_is_rgb():
    table = labels.label_table()
    assert table["labels"]["10"]["name"] == "car"
    assert table["labels"]["10"]["rgb"] == [100, 150, 245]  # the yaml stores BGR [245, 150, 100]
    assert labels.MOVING_CLASSES == tuple(range(252, 260))
    assert all(labels.label_names()[m].startswith("moving") for m in labels.MOVING_CLASSES)
    assert labels.learning_lut()[252] == labels.learning_lut()[10] == 1
    assert table["split"]["valid"] == ["08"]


@pytest.mark.parametrize("suffix", [".bin", ".pcd.bin", ".ply", ".pcd", ".npy"])
def test_cloud_round_trip(tmp_path, suffix):
    xyz = RNG.normal(size=(500, 3)).astype(np.float32) * 20
    inten = RNG.uniform(0, 1, 500).astype(np.float32)
    ring = RNG.integers(0, 32, 500).astype(np.int32)
    label = ((RNG.integers(0, 1 << 16, 500) << 16) | RNG.integers(0, 260, 500)).astype(np.uint32)
    path = write_cloud(tmp_path / f"c{suffix}", Cloud(xyz, inten, ring, label))
    back = read_cloud(path)
    if suffix in (".ply", ".pcd"):
        np.testing.assert_array_equal(back.label, label)  # full 32-bit labels survive
    np.testing.assert_array_equal(back.xyz, xyz)
    np.testing.assert_allclose(back.intensity, inten, rtol=0, atol=1e-7)
    if suffix in (".pcd.bin", ".ply", ".pcd", ".npy"):
        np.testing.assert_array_equal(back.ring, ring)
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no temp files left


def _cli(*args):
    from pipelines.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


def _bad_tree(tmp_path, problem):
    root, *_ = _tree(tmp_path, n_scans=2, n=10, sequence="00")
    seq = root / "sequences" / "00"
    if problem == "bin_size":
        with open(seq / "velodyne" / "000001.bin", "ab") as fh:
            fh.write(b"\0" * 6)
        return root, "000001.bin", "not a multiple of 16"
    if problem == "label_count":
        kitti.write_label(seq / "labels" / "000000.label", np.zeros(7, np.uint32))
        return root, "000000.label", "7 labels for 10 points"
    if problem == "poses":
        (seq / "poses.txt").write_text((seq / "poses.txt").read_text().splitlines()[0] + "\n")
        return root, "poses.txt", "1 poses for 2 scans"
    if problem == "calib":
        (seq / "calib.txt").write_text("Tr: 1 0 0\n")
        return root, "calib.txt", "3 numbers, expected 12"
    if problem == "nan":
        pts = np.zeros((10, 4), np.float32)
        pts[3, 1] = np.nan
        kitti.write_bin(seq / "velodyne" / "000000.bin", pts)
        return root, "000000.bin", "NaN/Inf"
    if problem == "missing":
        return tmp_path / "nowhere", "nowhere", "does not exist"
    raise AssertionError(problem)


@pytest.mark.parametrize("problem", ["bin_size", "label_count", "poses", "calib", "nan", "missing"])
def test_bad_input_errors(tmp_path, problem):
    root, name, message = _bad_tree(tmp_path, problem)
    with pytest.raises(DataError) as info:
        seq = kitti.open_sequence(root, "00")
        for i in range(len(seq)):
            seq.read(i)
    assert name in str(info.value) and message in str(info.value)
    res = _cli("check", root)
    assert res.exit_code == 2
    assert res.output.strip().startswith("error: ") and name in res.output and message in res.output
    assert "Traceback" not in res.output


def test_check_good_tree(tmp_path):
    root, *_ = _tree(tmp_path, n_scans=2, n=10, sequence="00")
    res = _cli("check", root)
    assert res.exit_code == 0, res.output
    assert "1 sequence(s) read without error" in res.output
    assert _cli("check", root, "--sequences", "07").exit_code == 2


def test_bad_cloud_files(tmp_path):
    bad = tmp_path / "scan.bin"
    bad.write_bytes(b"\0" * 20)
    with pytest.raises(DataError, match="scan.bin: size 20 bytes"):
        read_cloud(bad)
    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"not a ply at all")
    with pytest.raises(DataError, match="junk.ply"):
        read_cloud(junk)
    with pytest.raises(DataError, match="unknown point-cloud format"):
        read_cloud(tmp_path / "x.xyzrgb")
    arr = np.zeros((3, 2))
    np.save(tmp_path / "flat.npy", arr)
    with pytest.raises(DataError, match="flat.npy: array of shape"):
        read_cloud(tmp_path / "flat.npy")
    res = _cli("sensors", "no-such-sensor")
    assert res.exit_code == 2 and "unknown sensor" in res.output and "hdl64e" in res.output


def test_missing_folder_prints_expected_tree(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError) as info:
        kitti.list_sequences(tmp_path / "empty")
    assert "expected a SemanticKITTI tree" in str(info.value) and "velodyne/NNNNNN.bin" in str(info.value)


def test_version_and_help_import_nothing_heavy():
    """``--help`` and ``--version`` stay instant: the CLI module imports no heavy package (the time itself is
    a benchmark's business, not a test's)."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "pipelines", "--version"], capture_output=True, text=True, check=True)
    assert out.stdout.startswith("lidpm-data ")
    subprocess.run([sys.executable, "-m", "pipelines", "--help"], capture_output=True, check=True)
    heavy = subprocess.run(
        [sys.executable, "-c", "import sys, pipelines.cli; print(sorted(m for m in ('torch','open3d','dask','zarr',"
         "'rerun','diffusers','matplotlib') if m in sys.modules))"], capture_output=True, text=True, check=True)
    assert heavy.stdout.strip() == "[]"


def test_real_shared_files(shared_data):
    ply = read_cloud(shared_data / "LiDiff/lidiff/Datasets/test/000123.ply")
    assert len(ply) == 125_773 and ply.xyz.dtype == np.float32
    r = np.linalg.norm(ply.xyz, axis=1)
    assert 1.0 < r.min() and r.max() < 81
    nus = next((shared_data / "mmdetection3d/demo/data/nuscenes").glob("*.pcd.bin"))
    c = read_cloud(nus)
    assert len(c) == 34_688 and c.ring.min() == 0 and c.ring.max() == 31
    assert np.bincount(c.ring).tolist() == [1084] * 32
    seq = kitti.open_sequence(shared_data / "mmdetection3d/tests/data/semantickitti", "00")
    pts, lab = seq.read(0)
    assert pts.shape == (50, 4) and lab.shape == (50,)
    sem, inst = labels.split_label(lab)
    assert dict(zip(*np.unique(sem, return_counts=True), strict=True)) == {0: 2, 50: 25, 52: 1, 70: 17, 71: 3, 80: 2}
    assert (inst == 0).all()
    obj = read_cloud(shared_data / "mmdetection3d/demo/data/kitti/000008.bin")
    assert len(obj) == 17_238


def test_errors_survive_pickling():
    """Bad-input errors cross process boundaries (dask workers) with their file and problem intact."""
    import pickle

    from lidpm_data.errors import DataError
    from lidpm_model.errors import CheckpointError

    for err in (DataError("/x/scan.bin", "truncated"), DataError(None, "no path"), CheckpointError("/c.pt", "bad")):
        back = pickle.loads(pickle.dumps(err))
        assert type(back) is type(err) and str(back) == str(err)
        assert back.path == err.path and back.problem == err.problem
