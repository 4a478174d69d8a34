"""Posed PCD folders (``lidpm_data.readers.posed_pcd``, the KTH DynamicMap benchmark's layout): the synthetic world
written as the benchmark writes a drive (``tests/_fixture_posed_pcd.py``) builds to the store of its SemanticKITTI
tree; points in either frame come back in the sensor frame; unposed folders stay plain folders; a malformed
VIEWPOINT is one line naming the file."""

from __future__ import annotations

import shutil
from unittest import mock

import numpy as np
import pytest
from _fixture_posed_pcd import pcd_bytes, write_posed_pcd
from _readertools import assert_same_store, build, kitti_scans, synth_drive
from typer.testing import CliRunner

from lidpm_data.errors import DataError
from lidpm_data.formats import kitti
from lidpm_data.formats.plypcd import IDENTITY_VIEWPOINT, decode_pcd, pcd_viewpoint
from lidpm_data.readers import detect_format, open_dataset
from lidpm_data.readers import posed_pcd as P


def _cli(*args):
    from pipelines.cli import app
    from pipelines.commands._common import console

    with mock.patch.object(console, "_width", None):
        return CliRunner().invoke(app, list(map(str, args)), env={"COLUMNS": "250"})


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return synth_drive(tmp_path_factory.mktemp("posed_world"))


@pytest.fixture(scope="module")
def bench(world, tmp_path_factory):
    """The world as a benchmark sequence folder: pcd/NNNNNN.pcd (points in the world frame) and gt_cloud.pcd."""
    return write_posed_pcd(tmp_path_factory.mktemp("posed") / "seq", world)


def test_a_benchmark_folder_builds_to_the_semantickitti_store(world, bench, tmp_path):
    """The folder, or its pcd/ subfolder, is a posed-pcd drive (gt_cloud.pcd beside pcd/ is no scan); its poses
    are the VIEWPOINTs relative to the first, its points back in the sensor frame: the same store as the
    SemanticKITTI build of the world."""
    assert detect_format(bench) == "posed-pcd" and detect_format(bench / "pcd") == "posed-pcd"
    pts, _, poses = kitti_scans(world)
    d = open_dataset(bench).open("00")
    assert d.info.reader == "posed-pcd" and d.info.pose_source == "dataset (PCD VIEWPOINT)" and d.info.name == "seq"
    assert "world frame" in d.info.notes[0]
    assert d.scan_ids == [f"{i:06d}" for i in range(5)] and [f.parent.name for f in d.sources] == ["pcd"] * 5
    np.testing.assert_allclose(d.poses(), np.linalg.inv(poses[0])[None] @ poses, atol=1e-6)
    for i in range(len(d)):
        scan = d.read(i)
        np.testing.assert_allclose(scan.xyz, pts[i][:, :3], atol=2e-5)
        np.testing.assert_array_equal(scan.intensity, pts[i][:, 3])
    ref = build(world, tmp_path / "kitti.zarr")
    st = build(bench, tmp_path / "posed.zarr")
    assert_same_store(st, ref, labels=False)
    assert st.sequence_attrs("00")["pose_source"] == "dataset (PCD VIEWPOINT)"
    assert st.sequence_attrs("00")["drive"]["reader"] == "posed-pcd"


def test_points_in_the_sensor_frame_are_read_as_they_are(world, tmp_path):
    """Files whose points are in the sensor frame (PCL's, CloudCompare 2.12+'s reading of VIEWPOINT): judged so
    and read unchanged; ``frame`` says it instead of the judgement."""
    pts, _, _ = kitti_scans(world)
    root = write_posed_pcd(tmp_path / "seq", world, frame="sensor", gt_cloud=False)
    d = open_dataset(root).open("00")
    assert "judged in the sensor frame" in d.info.notes[0]
    np.testing.assert_array_equal(d.read(3).xyz, pts[3][:, :3])
    forced = open_dataset(root, "posed-pcd", frame="world").open("00")
    assert forced.info.notes[0] == "points in the world frame (frame=world)"
    assert np.abs(forced.read(3).xyz - pts[3][:, :3]).max() > 1.0
    with pytest.raises(DataError, match="--frame 'map'"):
        open_dataset(root, frame="map")


def test_a_folder_of_unposed_pcd_files_stays_a_plain_folder(world, tmp_path):
    pts, _, _ = kitti_scans(world)
    folder = tmp_path / "plain"
    folder.mkdir()
    for i, p in enumerate(pts[:2]):
        (folder / f"{i}.pcd").write_bytes(pcd_bytes(p[:, :3], p[:, 3], IDENTITY_VIEWPOINT))
    assert not P.detect(folder) and detect_format(folder) == "folder"
    with pytest.raises(DataError, match="every VIEWPOINT is the identity"):
        open_dataset(folder, "posed-pcd")


@pytest.mark.parametrize("viewpoint", ["1.5 2.0 0.1 1 0 0", "1.5 2.0 0.1 x 0 0 0", "1 2 3 0 0 0 0", "1 2 nan 1 0 0 0"])
def test_a_malformed_viewpoint_is_one_line_naming_the_file(bench, tmp_path, viewpoint):
    root = tmp_path / "seq"
    shutil.copytree(bench, root)
    bad = root / "pcd" / "000003.pcd"
    data = bad.read_bytes()
    head, rest = data.split(b"VIEWPOINT ", 1)
    bad.write_bytes(head + b"VIEWPOINT " + viewpoint.encode() + b"\n" + rest.split(b"\n", 1)[1])
    assert len(decode_pcd(bad, bad.read_bytes())["x"])  # the points themselves decode
    with pytest.raises(DataError) as err:
        open_dataset(root)
    assert err.value.path.name == "000003.pcd" and "PCD VIEWPOINT" in err.value.problem
    res = _cli("check", root)
    assert res.exit_code == 2
    out = res.output.strip()
    assert out.startswith("error: ") and len(out.splitlines()) == 1 and "000003.pcd: PCD VIEWPOINT" in out


def test_the_viewpoint_of_a_header():
    head = b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\n"
    assert pcd_viewpoint("a.pcd", head + b"POINTS 1\nDATA ascii\n1 2 3\n") == IDENTITY_VIEWPOINT
    vp = pcd_viewpoint("a.pcd", head + b"VIEWPOINT -15.6504 17.981 -0.934952 0.882959 -0.0239536 -0.0058903 "
                                       b"-0.468802\nPOINTS 1\nDATA binary\n")
    assert vp == (-15.6504, 17.981, -0.934952, 0.882959, -0.0239536, -0.0058903, -0.468802)
    m = P.viewpoint_pose(vp)
    np.testing.assert_allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(m[:3, 3], vp[:3])


def test_resample_a_benchmark_folder_from_its_sensor_poses(world, bench, tmp_path):
    """``resample`` of a posed folder resimulates each scan from its sensor (not the world origin) and writes the
    VIEWPOINT poses: as the resample of the SemanticKITTI tree."""
    res = _cli("resample", bench, "--sensor", "32beam", "--out", tmp_path / "posed")
    assert res.exit_code == 0, res.output
    assert _cli("resample", world, "--sensor", "32beam", "--out", tmp_path / "kitti").exit_code == 0
    mine, ref = kitti.open_sequence(tmp_path / "posed", "00"), kitti.open_sequence(tmp_path / "kitti", "00")
    assert len(mine) == len(ref) == 5
    np.testing.assert_allclose(mine.poses, ref.poses, atol=1e-5)
    for i in (0, 4):
        a, b = mine.read_scan(i), ref.read_scan(i)
        assert abs(len(a) - len(b)) <= 0.01 * len(b)


@pytest.mark.slow
def test_build_a_benchmark_folder(bench, tmp_path):
    """``build BENCH_SEQ STORE`` with the default settings: no labels, so the map drops movers by visibility."""
    from lidpm_data.store import open_store

    res = _cli("build", bench, tmp_path / "dm.zarr", "--scheduler", "synchronous")
    assert res.exit_code == 0, res.output
    st = open_store(tmp_path / "dm.zarr")
    assert st.sequences == ["00"] and st.n_scans("00") == 5
    assert st.map_record("00")["dynamic"] == "visibility" and st.map_record("00")["done"]
