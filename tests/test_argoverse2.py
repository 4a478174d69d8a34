"""The Argoverse 2 reader (lidpm_data/readers/argoverse2.py): the real log in ../shared/data/argoverse2 (two
sweeps of av2-api's test log), the synthetic world written as a log (tests/_fixture_argoverse2.py) building to
its SemanticKITTI tree's store, one-line refusals."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from _fixture_argoverse2 import EGO_SE3_DOWN, EGO_SE3_UP, LOG_ID, sweep_stamps, write_feather, write_log
from _readertools import assert_same_store, build, kitti_scans, synth_drive
from scipy.spatial import cKDTree

from lidpm_data.errors import DataError
from lidpm_data.readers import argoverse2, detect_format, open_dataset
from lidpm_data.readers.base import relative_to_first

REAL_LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


def _cli(*args):
    """``lidpm-data ARGS`` in this process, 250 columns wide (the check table's cells unwrapped)."""
    from unittest import mock

    from typer.testing import CliRunner

    from pipelines.cli import app
    from pipelines.commands._common import console

    with mock.patch.object(console, "_width", None):
        return CliRunner().invoke(app, list(map(str, args)), env={"COLUMNS": "250"})


@pytest.fixture(scope="module")
def real(shared_data) -> Path:
    log = shared_data / "argoverse2" / "sensor" / "val" / REAL_LOG
    if not (log / "sensors" / "lidar").is_dir():
        pytest.skip("../shared/data/argoverse2 is not present")
    return log


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> tuple[Path, Path]:
    """(the synthetic SemanticKITTI root, the same drive as an Argoverse 2 log with float64 x, y, z)."""
    out = tmp_path_factory.mktemp("av2")
    src = synth_drive(out / "sk")
    return src, write_log(src, out / "logs")


# ----------------------------------------------------------------------------- the real log
def _median_gap(drive, near: float = 3.0, far: float = 40.0) -> float:
    """The median distance from each point of sweep 0 at 3-40 m to sweep 1, both placed by their poses."""
    clouds = []
    for i, pose in enumerate(drive.poses()):
        p = drive.read(i).xyz.astype(np.float64)
        r = np.linalg.norm(p, axis=1)
        clouds.append(p[(r > near) & (r < far)] @ pose[:3, :3].T + pose[:3, 3])
    return float(np.median(cKDTree(clouds[1]).query(clouds[0])[0]))


def test_real_sweeps_agree_placed_by_their_poses(real, monkeypatch):
    """The two sweeps (0.1 s apart) in the world by their poses: median nearest-neighbour distance 0.037 m at
    3-40 m (float16 coordinates: 3 cm steps at 32-64 m). Quaternions read x, y, z, w instead of w, x, y, z
    (the files' order) put them 0.086 m apart."""
    assert detect_format(real) == "argoverse2" and detect_format(real.parent) == "argoverse2"
    drive = open_dataset(real).open("00")
    assert len(drive) == 2 and drive.info.name == REAL_LOG
    np.testing.assert_allclose(drive.poses()[0], np.eye(4), atol=1e-12)
    assert 0.03 < np.linalg.norm(drive.poses()[1][:3, 3]) < 0.1  # the car creeps: 0.6 m/s
    assert _median_gap(drive) <= 0.05
    monkeypatch.setattr(argoverse2, "POSE_COLUMNS", ("qx", "qy", "qz", "qw", "tx_m", "ty_m", "tz_m"))
    assert _median_gap(open_dataset(real).open("00")) > 0.05


def test_real_sweep_in_the_up_lidar_frame(real):
    """Points in the up_lidar's frame (its origin 1.35 m ahead of and 1.64 m above the ego origin); rings the
    laser numbers, both lidars (0-31 up, 32-63 down) with the down_lidar's origin 11 cm below; per-point
    times from offset_ns; the stamps from the file names."""
    drive = open_dataset(real).open("00")
    scan = drive.read(0)
    assert len(scan) == 99229 and drive.point_bound() >= 99229
    assert scan.ring.min() == 0 and scan.ring.max() == 63
    np.testing.assert_array_equal(scan.lidar, scan.ring >= 32)
    assert scan.origins.shape == (2, 3) and -0.13 < scan.origins[1, 2] < -0.10
    assert 0 < scan.time.min() and scan.time.max() < 0.11
    assert drive.stamps[0] == 315966265259836000 * 1e-9 and drive.scan_period() == pytest.approx(0.1002, abs=1e-4)
    # the road 3-5 m around the car: 2.0 m below the up_lidar (1.64 m above the ego origin, which is ~0.35 m up)
    r = np.linalg.norm(scan.xyz[:, :2], axis=1)
    assert -2.1 < np.percentile(scan.xyz[(r > 3) & (r < 5), 2], 10) < -1.9


def test_check_reports_the_real_log(real):
    """Two lidars, laser numbers as rings, motion compensation: what check says of the log (and of its split
    folder)."""
    for root in (real, real.parent):
        res = _cli("check", root)
        assert res.exit_code == 0, res.output
        out = res.output
        assert "(argoverse2)" in out and "│ 2 " in out and "compensated" in out and "file (laser_number)" in out
        assert "2x VLP-32C (2 lidars: up_lidar, down_lidar)" in out and "scan frame: up_lidar" in out
        assert "ok: 1 sequence(s) read without error" in out


def test_a_truncated_sweep_is_one_line_naming_it(real, tmp_path):
    log = Path(shutil.copytree(real, tmp_path / REAL_LOG))
    sweep = sorted((log / "sensors" / "lidar").iterdir())[1]
    data = sweep.read_bytes()
    sweep.write_bytes(data[: len(data) // 2])
    res = _cli("check", log)
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and sweep.name in lines[0] and "not a readable Feather file" in lines[0], res.output
    sweep.write_bytes(b"")
    with pytest.raises(DataError, match="not a readable Feather file"):
        open_dataset(log).open("00").read(1)


@pytest.mark.slow
def test_build_the_real_log(real, tmp_path):
    """``build LOG av2.zarr`` of the real log: the two sweeps build (synchronous; the default settings: no
    labels, so the map drops movers by visibility; compensated, so nothing is deskewed), and the store holds
    the reader's poses and what it said of the drive."""
    from lidpm_data.store import open_store

    drive = open_dataset(real).open("00")
    res = _cli("build", real, tmp_path / "av2.zarr", "--scheduler", "synchronous")
    assert res.exit_code == 0, res.output
    st = open_store(tmp_path / "av2.zarr")
    assert st.n_scans("00") == 2 and st.map_record("00")["done"] and st.map_record("00")["dynamic"] == "visibility"
    np.testing.assert_allclose(st.poses("00"), drive.poses(), atol=1e-9)
    said = st.sequence_attrs("00")["drive"]
    assert said["lidars"] == ["up_lidar", "down_lidar"] and said["time_source"] == "compensated"


# ----------------------------------------------------------------------------- the synthetic world
def test_fixture_builds_like_the_semantickitti_tree(world, tmp_path):
    """The synthetic drive as a log (ego frame != sensor frame, float64 x, y, z) builds to the SemanticKITTI
    tree's store."""
    src, log = world
    assert detect_format(log) == "argoverse2"
    drive = open_dataset(log).open("00")
    assert drive.info.name == LOG_ID and drive.info.time_source == "compensated"
    pts, _, lidar = kitti_scans(src)
    np.testing.assert_allclose(drive.poses(), relative_to_first(lidar), atol=1e-9)
    np.testing.assert_array_equal(drive.read(2).xyz, pts[2][:, :3])
    assert_same_store(build(src, tmp_path / "sk.zarr"), build(log, tmp_path / "a.zarr"), labels=False)


def test_float16_coordinates_read_within_their_rounding(world, tmp_path):
    """x, y, z as the real logs store them (float16, in the ego frame): the points come back in the lidar frame
    within float16's rounding of the ego coordinates (2^-11 of each); rings are the laser numbers, lidar 1
    from 32 on, times offset_ns in seconds."""
    src, _ = world
    log = write_log(src, tmp_path, dtype=np.float16)
    drive = open_dataset(log).open("00")
    pts = kitti_scans(src)[0]
    for i in (0, len(drive) - 1):
        scan = drive.read(i)
        ego = pts[i][:, :3].astype(np.float64) @ EGO_SE3_UP[:3, :3].T + EGO_SE3_UP[:3, 3]
        bound = np.linalg.norm(ego, axis=1) * 2.0 ** -11 * np.sqrt(3) + 1e-5
        err = np.linalg.norm(scan.xyz - pts[i][:, :3], axis=1)
        assert (err <= bound).all() and err.max() > 1e-3  # rounded, within the rounding
        assert scan.ring.max() == 63 and (scan.lidar == (scan.ring >= 32)).all()
        assert 0 <= scan.time.min() and scan.time.max() <= 0.1
    down = np.linalg.inv(EGO_SE3_UP) @ EGO_SE3_DOWN
    np.testing.assert_allclose(scan.origins, [[0, 0, 0], down[:3, 3]], atol=1e-12)


def test_a_sweep_without_an_ego_pose_at_its_stamp_is_refused(world, tmp_path):
    """Poses are looked up by the sweep's exact stamp: one that city_SE3_egovehicle lacks is a DataError
    naming the file and the stamp."""
    log = Path(shutil.copytree(world[1], tmp_path / LOG_ID))
    lidar = log / "sensors" / "lidar"
    first = sweep_stamps(1)[0]
    (lidar / f"{first}.feather").rename(lidar / f"{first + 1}.feather")
    with pytest.raises(DataError, match=f"no ego pose at the sweep's stamp {first + 1}") as exc:
        open_dataset(log)
    assert exc.value.path.name == "city_SE3_egovehicle.feather"


def test_calibration_without_the_down_lidar_and_missing_columns_are_refused(world, tmp_path):
    import pyarrow.feather as feather

    log = Path(shutil.copytree(world[1], tmp_path / LOG_ID))
    calib = log / "calibration" / "egovehicle_SE3_sensor.feather"
    table = feather.read_table(str(calib))
    keep = [i for i, n in enumerate(table.column("sensor_name").to_pylist()) if n != "down_lidar"]
    write_feather(calib, {c: table.column(c).to_numpy(zero_copy_only=False)[keep] for c in table.column_names})
    res = _cli("check", log)
    assert res.exit_code == 2 and "egovehicle_SE3_sensor.feather: no down_lidar row" in res.output, res.output
    shutil.copy(world[1] / "calibration" / "egovehicle_SE3_sensor.feather", calib)
    sweep = sorted((log / "sensors" / "lidar").iterdir())[0]
    table = feather.read_table(str(sweep))
    write_feather(sweep, {c: table.column(c).to_numpy() for c in table.column_names if c != "laser_number"})
    res = _cli("check", log)
    assert res.exit_code == 2 and f"{sweep.name}: no column laser_number" in res.output, res.output


def test_a_split_folder_holds_one_sequence_per_log(world, tmp_path):
    """A folder of logs: sequences 00, 01, ... in sorted log id order, named by the log id; --scenes picks
    logs by id."""
    split = tmp_path / "val"
    for name in ("b-log", "a-log"):
        shutil.copytree(world[1], split / name)
    (split / "not-a-log").mkdir()
    ds = open_dataset(split)
    assert ds.reader == "argoverse2" and ds.sequences == ["00", "01"]
    assert [ds.open(s).info.name for s in ds.sequences] == ["a-log", "b-log"]
    assert open_dataset(split, scenes=["b-log"]).sequences == ["01"]
    assert open_dataset(split, sequences=["00"]).open("00").info.name == "a-log"
    with pytest.raises(DataError, match="no log c-log"):
        open_dataset(split, scenes=["c-log"])


def test_the_reader_reads_fsspec_urls(world):
    """The same log through an fsspec URL (memory://): same sweeps, poses and point bound."""
    import fsspec

    fs = fsspec.filesystem("memory")
    local = world[1]
    for p in local.rglob("*"):
        if p.is_file():
            fs.pipe(f"/av2-url/{local.name}/{p.relative_to(local).as_posix()}", p.read_bytes())
    try:
        a, b = open_dataset(local).open("00"), open_dataset("memory://av2-url").open("00")
        assert b.info == a.info and b.point_bound() == a.point_bound()
        np.testing.assert_array_equal(b.poses(), a.poses())
        sa, sb = a.read(1), b.read(1)
        np.testing.assert_array_equal(sb.xyz, sa.xyz)
        np.testing.assert_array_equal(sb.ring, sa.ring)
    finally:
        fs.rm("/av2-url", recursive=True)
