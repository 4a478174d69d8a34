"""Any drive in: folders of point-cloud files, drives without labels or poses (KISS-ICP), one-line refusals."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from lidpm_data.formats import kitti
from lidpm_data.formats.pointio import Cloud, read_cloud, write_cloud


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """A short synthetic drive (10 scans, 1 m apart, 1024 columns) and its true lidar poses."""
    from lidpm_data.synth import SynthConfig, generate_world

    root = generate_world(tmp_path_factory.mktemp("drive"), SynthConfig(n_scans=10, seed=5, n_azimuth=1024))
    return root, kitti.open_sequence(root, "00").poses


def _cli(*args):
    from pipelines.cli import app

    return CliRunner().invoke(app, list(map(str, args)))


def _unlabelled_tree(src_root, dst, poses: bool):
    """The drive's scan files (and poses) without labels, in a SemanticKITTI tree."""
    seq = dst / "sequences" / "00"
    seq.mkdir(parents=True)
    src = src_root / "sequences" / "00"
    shutil.copytree(src / "velodyne", seq / "velodyne")
    if poses:
        shutil.copy(src / "poses.txt", seq / "poses.txt")
        shutil.copy(src / "calib.txt", seq / "calib.txt")
    shutil.copytree(src / "synth", seq / "synth")  # declares the scans instantaneous (no sweep to undo)
    return dst


def test_a_drive_without_poses_is_refused_naming_the_option(drive, tmp_path):
    tree = _unlabelled_tree(drive[0], tmp_path / "noposes", poses=False)
    res = _cli("build", tree, tmp_path / "s.zarr")
    assert res.exit_code == 2
    line = " ".join(res.output.split())
    assert "poses.txt" in line and "--poses kiss-icp" in line and "Traceback" not in res.output
    assert not (tmp_path / "s.zarr").exists()


@pytest.mark.slow
def test_kiss_icp_recovers_the_poses_of_a_short_drive(drive, tmp_path):
    """KISS-ICP registered forward and backward: the store's poses match the true ones to centimetres per step
    (a feature-poor synthetic street drifts along itself by about 1 % of the distance), and the store records
    how they were made."""
    from lidpm_data.store import open_store

    root, true = drive
    tree = _unlabelled_tree(root, tmp_path / "noposes", poses=False)
    res = _cli("build", tree, tmp_path / "s.zarr", "--poses", "kiss-icp", "--scheduler", "synchronous")
    assert res.exit_code == 0, res.output
    st = open_store(tmp_path / "s.zarr")
    est = st.poses("00")
    rel_true = np.linalg.inv(true[0])[None] @ true
    err = np.linalg.norm(est[:, :3, 3] - rel_true[:, :3, 3], axis=1)
    assert err.max() < 0.12, err
    steps = np.linalg.norm(np.diff(est[:, :3, 3], axis=0) - np.diff(rel_true[:, :3, 3], axis=0), axis=1)
    assert steps.mean() < 0.05, steps
    yaw = [np.degrees(np.arccos(np.clip((np.trace(e[:3, :3].T @ t[:3, :3]) - 1) / 2, -1, 1)))
           for e, t in zip(est, rel_true, strict=True)]
    assert max(yaw) < 0.3
    how = st.sequence_attrs("00")["pose_source"]
    assert how["method"] == "kiss-icp" and how["deskew"] is False  # the synthetic scans are instantaneous
    assert st.map_record("00")["dynamic"] == "visibility"  # no labels: the map is label-free
    # a rerun reuses the estimate (nothing to do)
    again = _cli("build", tree, tmp_path / "s.zarr", "--poses", "kiss-icp")
    assert again.exit_code == 0 and "nothing to do" in again.output


@pytest.mark.slow
def test_build_a_folder_of_pcd_files(drive, tmp_path):
    """A folder of consecutive .pcd files is one sequence (00), in natural name order, with intensities; with
    poses estimated it builds a label-free store whose raw scans are the files' points."""
    from lidpm_data.store import open_store

    root, _ = drive
    folder = tmp_path / "pcds"
    folder.mkdir()
    seq = kitti.open_sequence(root, "00")
    for i in range(len(seq)):
        pts = seq.read_scan(i)
        write_cloud(folder / f"{i}.pcd", Cloud(pts[:, :3], pts[:, 3]))  # 0.pcd ... 9.pcd: natural order
    res = _cli("build", folder, tmp_path / "p.zarr", "--poses", "kiss-icp", "--scheduler", "synchronous")
    assert res.exit_code == 0, res.output
    st = open_store(tmp_path / "p.zarr")
    assert st.sequences == ["00"] and st.n_scans("00") == len(seq)
    raw, labels = st.read_raw("00", 7)
    cloud = read_cloud(folder / "7.pcd")
    np.testing.assert_allclose(raw[:, :3], cloud.xyz)
    np.testing.assert_allclose(raw[:, 3], cloud.intensity)
    assert labels is None and st.map_record("00")["done"]
    assert len(st.read_map("00")[0]) > 1000
    # sequence ids other than 00 do not exist in a folder of clouds
    bad = _cli("build", folder, tmp_path / "q.zarr", "--sequences", "03", "--poses", "kiss-icp")
    assert bad.exit_code == 2 and "03" in bad.output


def test_labels_mode_on_a_label_free_drive_is_refused(drive, tmp_path):
    tree = _unlabelled_tree(drive[0], tmp_path / "nolab", poses=True)
    cfg = tmp_path / "b.yaml"
    cfg.write_text("map_dynamic: labels\n")
    res = _cli("build", tree, tmp_path / "s.zarr", "--config", cfg)
    assert res.exit_code == 2 and "map_dynamic" in res.output and "labels" in res.output
