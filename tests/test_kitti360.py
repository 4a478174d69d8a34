"""The KITTI-360 reader (lidpm_data/readers/kitti360.py): the velodyne's pose chain on the real drive in
../shared/data/kitti360 (20 frames of drive 0000, real calibration and poses), the synthetic world written in
KITTI-360's layout (tests/_fixture_kitti360.py) building to its SemanticKITTI tree's store, one-line refusals."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from _fixture_kitti360 import DRIVE, FIRST_FRAME, NO_POSE_FRAME, PERIOD_NS, write_kitti360
from _readertools import assert_same_store, build, synth_drive
from scipy.spatial import cKDTree

from lidpm_data.errors import DataError
from lidpm_data.readers import detect_format, kitti360, open_dataset
from lidpm_data.readers.base import relative_to_first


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
    root = shared_data / "kitti360"
    if not (root / "data_3d_raw" / DRIVE).is_dir():
        pytest.skip("../shared/data/kitti360 is not present")
    return root


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> tuple[Path, Path]:
    """(the synthetic SemanticKITTI root, the same drive as a KITTI-360 root with both pose files)."""
    out = tmp_path_factory.mktemp("k360")
    src = synth_drive(out / "sk")
    return src, write_kitti360(src, out / "k360")


def _cam0_only(real: Path, tmp: Path) -> Path:
    """The real root with cam0_to_world.txt and no poses.txt (links to the shared files)."""
    root = tmp / "cam0"
    (root / "data_poses" / DRIVE).mkdir(parents=True)
    for d in ("data_3d_raw", "calibration"):
        (root / d).symlink_to(real / d)
    (root / "data_poses" / DRIVE / "cam0_to_world.txt").symlink_to(real / "data_poses" / DRIVE / "cam0_to_world.txt")
    return root


# ----------------------------------------------------------------------------- the real drive
def test_real_drive_leaves_out_the_frame_without_a_pose(real):
    """Frame 100 has no pose in poses.txt: left out and counted; scan ids are the frame numbers; the stamps
    come from timestamps.txt (line = frame index)."""
    assert detect_format(real) == "kitti360"
    drive = open_dataset(real).open("00")
    assert drive.info.name == DRIVE and drive.info.time_source == "swept" and drive.info.sensor == "HDL-64E"
    assert len(drive) == 19 and "000100" not in drive.scan_ids and drive.scan_ids[:2] == ["000250", "000360"]
    assert drive.info.notes[0] == "1 of 20 frames have no pose (left out): 0000000100"
    assert "frames are not consecutive (18 gaps of 36-351 frames)" in drive.info.notes[1]  # deskewing's warning
    assert not drive.has_labels and drive.poses().shape == (19, 4, 4)
    np.testing.assert_allclose(drive.poses()[0], np.eye(4), atol=1e-12)  # relative to the first kept frame
    lines = (real / "data_3d_raw" / DRIVE / "velodyne_points" / "timestamps.txt").read_text().splitlines()
    t = [np.datetime64(lines[f], "ns") for f in (250, 947)]
    assert drive.stamps[drive.scan_ids.index("000947")] - drive.stamps[0] == pytest.approx(
        (t[1] - t[0]) / np.timedelta64(1, "s"), abs=1e-6)
    assert drive.point_bound() >= max(len(drive.read(i)) for i in (0, 9, 18))


def test_real_pose_chains_agree(real, tmp_path):
    """poses.txt · T(cam0->pose) · inv(T(cam0->velo)) and cam0_to_world.txt · R_rect_00 · inv(T(cam0->velo))
    give the same velodyne poses: to the files' rounding (1.2 mm over the drive's 762 m) on every one of the
    10514 frames both files have, and through the reader on the 19 kept frames; without R_rect_00, or with its
    inverse, they differ by metres."""
    calib, folder = real / "calibration", real / "data_poses" / DRIVE
    by_pose = kitti360.velodyne_poses(real, DRIVE)[0]
    cam = kitti360._pose_rows(folder / "cam0_to_world.txt", 16)
    frames = sorted(set(by_pose) & set(cam))
    assert len(frames) == 10514
    a = relative_to_first(np.stack([by_pose[f] for f in frames]))
    inv_velo = np.linalg.inv(kitti360.cam0_to_velo(calib))
    rect = kitti360.rect_00(calib)

    def gap(chain) -> tuple[float, float]:
        b = relative_to_first(np.stack([cam[f] @ chain for f in frames]))
        return (float(np.abs(a[:, :3, :3] - b[:, :3, :3]).max()),
                float(np.linalg.norm(a[:, :3, 3] - b[:, :3, 3], axis=1).max()))

    rot, trans = gap(rect @ inv_velo)
    assert rot < 1e-5 and trans < 0.005, (rot, trans)
    for wrong in (inv_velo, np.linalg.inv(rect) @ inv_velo):
        assert gap(wrong)[1] > 1.0
    via_cam = open_dataset(_cam0_only(real, tmp_path)).open("00")
    via_pose = open_dataset(real).open("00")
    assert via_cam.scan_ids == via_pose.scan_ids and "cam0_to_world.txt" in via_cam.info.pose_source
    np.testing.assert_allclose(via_cam.poses(), via_pose.poses(), atol=0.005)


def _overlap(a: np.ndarray, b: np.ndarray, pose_a: np.ndarray, pose_b: np.ndarray) -> float:
    """The share of ``b``'s points at 3-40 m placed by ``pose_b`` within 0.5 m of ``a``'s placed by ``pose_a``."""
    def world(p, pose):
        r = np.linalg.norm(p, axis=1)
        p = p[(r > 3) & (r < 40)].astype(np.float64)
        return p @ pose[:3, :3].T + pose[:3, 3]

    d, _ = cKDTree(world(a, pose_a)).query(world(b, pose_b), distance_upper_bound=0.5)
    return float(np.isfinite(d).mean())


def test_real_frames_20_m_apart_overlap_placed_by_the_poses(real):
    """Frames 947 and 1134 (20 m apart) placed by the reader's poses: 59 % of 1134's points at 3-40 m lie
    within 0.5 m of 947's. A chain without the inverse of T(cam0->velo) or without T(cam0->pose) places them
    metres off (7 % and 7 %)."""
    drive = open_dataset(real).open("00")
    i, j = drive.scan_ids.index("000947"), drive.scan_ids.index("001134")
    a, b = drive.read(i).xyz, drive.read(j).xyz
    poses = drive.poses()
    assert 19 < np.linalg.norm(poses[i, :3, 3] - poses[j, :3, 3]) < 21
    assert _overlap(a, b, poses[i], poses[j]) >= 0.5
    calib = real / "calibration"
    imu = kitti360._pose_rows(real / "data_poses" / DRIVE / "poses.txt", 12)
    c2p, c2v = kitti360.cam0_to_pose(calib), kitti360.cam0_to_velo(calib)
    for wrong in (c2p @ c2v, np.linalg.inv(c2v)):
        assert _overlap(a, b, imu[947] @ wrong, imu[1134] @ wrong) < 0.2


def test_check_reports_the_real_drive(real):
    res = _cli("check", real)
    assert res.exit_code == 0, res.output
    out = res.output
    assert "(kitti360)" in out and DRIVE in out and "│ 19 " in out and "swept" in out and "HDL-64E" in out
    assert "00: 1 of 20 frames have no pose (left out): 0000000100" in out
    assert "ok: 1 sequence(s) read without error" in out


@pytest.mark.slow
def test_build_the_real_drive(real, tmp_path):
    """``build --sequences 00 --config build.yaml`` of the real root: the 19 kept frames build (synchronous;
    they are 36-351 frames apart, so the map is sparse), and the store holds the reader's poses, scan ids and stamps.
    The scans are swept and deskewed (``deskew: auto``), each sweep's motion taken from the neighbouring scans over
    the time between them: deskewed so, 59 % of frame 1134's points at 3-40 m lie within 0.5 m of frame 947's (as
    given: 59 %); with the neighbours taken as a sweep apart (their 27-70 m for 0.1 s), 11 %."""
    from lidpm_data.drive.deskew import deskew, scan_motion
    from lidpm_data.store import open_store

    drive = open_dataset(real).open("00")
    cfg = tmp_path / "build.yaml"
    cfg.write_text("n_scan: 2000\nn_gt: 4000\nn_disc: 100\n")
    res = _cli("build", real, tmp_path / "k360.zarr", "--sequences", "00", "--config", cfg,
               "--scheduler", "synchronous")
    assert res.exit_code == 0, res.output
    st = open_store(tmp_path / "k360.zarr")
    assert st.sequences == ["00"] and st.n_scans("00") == 19
    np.testing.assert_allclose(st.poses("00"), drive.poses(), atol=1e-9)
    assert st.sequence_attrs("00")["scan_ids"] == drive.scan_ids
    np.testing.assert_array_equal(st.stamps("00"), drive.stamps)
    assert st.map_record("00")["done"] and st.map_record("00")["deskewed"] is True
    assert len(st.read_map("00")[0]) > 100_000
    assert st.sequence_attrs("00")["drive"]["reader"] == "kitti360"
    assert 0.09 < st.scan_period("00") < 0.11  # a sweep, from the full timestamps.txt (not the gaps)
    i, j = drive.scan_ids.index("000947"), drive.scan_ids.index("001134")
    poses = st.poses("00")
    raw = {k: st.read_raw("00", k)[0][:, :3] for k in (i, j)}
    fixed = {k: deskew(raw[k], st.sweep_motion("00", k)) for k in (i, j)}
    naive = {k: deskew(raw[k], scan_motion(poses, k)) for k in (i, j)}
    assert np.linalg.norm(st.sweep_motion("00", i)[:3, 3]) < 1.0 < np.linalg.norm(scan_motion(poses, i)[:3, 3])
    assert _overlap(fixed[i], fixed[j], poses[i], poses[j]) >= 0.5
    assert _overlap(naive[i], naive[j], poses[i], poses[j]) < 0.2


# ----------------------------------------------------------------------------- the synthetic world
@pytest.mark.parametrize("pose_file", ["poses.txt", "cam0_to_world.txt"])
def test_fixture_builds_like_the_semantickitti_tree(world, tmp_path, pose_file):
    """Through either pose file the KITTI-360 layout of the synthetic drive builds to the SemanticKITTI
    tree's store (the frame without a pose left out); scan ids are the frame numbers, stamps one period
    apart."""
    src, _ = world
    root = write_kitti360(src, tmp_path / "k360", pose_files=(pose_file,))
    drive = open_dataset(root).open("00")
    assert drive.scan_ids == [f"{FIRST_FRAME + i:06d}" for i in range(len(drive))]
    assert drive.info.notes == (f"1 of {len(drive) + 1} frames have no pose (left out): {NO_POSE_FRAME:010d}",)
    assert pose_file in drive.info.pose_source
    np.testing.assert_allclose(np.diff(drive.stamps), PERIOD_NS * 1e-9, atol=1e-6)  # float64 epoch seconds: 0.2 us
    assert drive.scan_period() == pytest.approx(PERIOD_NS * 1e-9)
    assert_same_store(build(src, tmp_path / "sk.zarr"), build(root, tmp_path / "k.zarr"), labels=False)


def test_fixture_pose_chains_agree(world):
    """On the synthetic drive's made-up calibration (R_rect_00 not the identity) both chains give the lidar
    poses the drive was made with."""
    from _readertools import kitti_scans

    src, root = world
    true = kitti_scans(src)[2]
    drive = open_dataset(root).open("00")
    assert "poses.txt" in drive.info.pose_source  # poses.txt first where both are there
    np.testing.assert_allclose(drive.poses(), relative_to_first(true), atol=1e-9)
    rows = kitti360._pose_rows(root / "data_poses" / DRIVE / "cam0_to_world.txt", 16)
    calib = root / "calibration"
    chain = kitti360.rect_00(calib) @ np.linalg.inv(kitti360.cam0_to_velo(calib))
    assert np.abs(kitti360.rect_00(calib)[:3, :3] - np.eye(3)).max() > 1e-3
    cam = relative_to_first(np.stack([rows[FIRST_FRAME + i] @ chain for i in range(len(drive))]))
    np.testing.assert_allclose(cam, drive.poses(), atol=1e-9)


def _copy(world, tmp_path) -> Path:
    return Path(shutil.copytree(world[1], tmp_path / "bad"))


def _one_line_refusal(root: Path, names: str, *words: str) -> str:
    res = _cli("check", root)
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and names in lines[0] and all(w in lines[0] for w in words), res.output
    return lines[0]


def test_a_malformed_pose_line_is_one_line_naming_the_file(world, tmp_path):
    root = _copy(world, tmp_path)
    poses = root / "data_poses" / DRIVE / "poses.txt"
    lines = poses.read_text().splitlines()
    poses.write_text("\n".join([lines[0], lines[1].replace(lines[1].split()[5], "1.0e-0x"), *lines[2:]]) + "\n")
    _one_line_refusal(root, "poses.txt", "line 2", "not a number")


def test_a_short_pose_line_is_one_line_naming_the_file(world, tmp_path):
    """A line with fewer numbers than a frame index and a 3x4 pose (a file cut mid-line)."""
    root = _copy(world, tmp_path)
    poses = root / "data_poses" / DRIVE / "poses.txt"
    text = poses.read_text()
    poses.write_text(text[: len(text) - 40])
    _one_line_refusal(root, "poses.txt", "values, expected 13")


def test_a_pose_file_without_any_of_the_frames_is_refused(world, tmp_path):
    root = _copy(world, tmp_path)
    poses = root / "data_poses" / DRIVE / "poses.txt"
    poses.write_text("".join(f"{900 + k} " + line.split(" ", 1)[1] + "\n"
                             for k, line in enumerate(poses.read_text().splitlines())))
    _one_line_refusal(root, "poses.txt", "none of the 6 frames", "has a pose")


def test_a_calibration_without_image_00_is_one_line_naming_the_file(world, tmp_path):
    root = _copy(world, tmp_path)
    calib = root / "calibration" / "calib_cam_to_pose.txt"
    calib.write_text("".join(line + "\n" for line in calib.read_text().splitlines() if not line.startswith("image_00")))
    _one_line_refusal(root, "calib_cam_to_pose.txt", "no image_00")


def test_missing_calibration_and_bad_side_files_are_refused(world, tmp_path):
    """A missing calib_cam_to_velo.txt, a rotation that is not one, a bad timestamp line, a frame number
    beyond six digits: each a DataError naming its file."""
    root = _copy(world, tmp_path)
    velo = root / "calibration" / "calib_cam_to_velo.txt"
    good = velo.read_text()
    velo.unlink()
    _one_line_refusal(root, "calib_cam_to_velo.txt", "missing")
    velo.write_text(" ".join(["2"] + good.split()[1:]))
    _one_line_refusal(root, "calib_cam_to_velo.txt", "not a rigid transform")
    velo.write_text(good)
    stamps = root / "data_3d_raw" / DRIVE / "velodyne_points" / "timestamps.txt"
    lines = stamps.read_text().splitlines()
    stamps.write_text("\n".join([*lines[:4], "2013-05-28 08:46:xx", *lines[5:]]) + "\n")
    _one_line_refusal(root, "timestamps.txt", "line 5")
    stamps.write_text("\n".join(lines[:5]) + "\n")
    _one_line_refusal(root, "timestamps.txt", "5 lines")
    stamps.write_text("\n".join(lines) + "\n")
    data = root / "data_3d_raw" / DRIVE / "velodyne_points" / "data"
    shutil.copy(data / f"{FIRST_FRAME:010d}.bin", data / "0001000000.bin")
    with pytest.raises(DataError, match="more than six digits"):
        open_dataset(root)


def test_drives_are_sequences_by_drive_number(world, tmp_path):
    """Each data_3d_raw/<drive> is a sequence named by its drive number; --sequences and --scenes (drive
    names) pick them; poses are optional (none: every frame kept, kiss-icp can estimate them)."""
    root = _copy(world, tmp_path)
    other = "2013_05_28_drive_0010_sync"
    shutil.copytree(root / "data_3d_raw" / DRIVE, root / "data_3d_raw" / other)
    ds = open_dataset(root)
    assert ds.sequences == ["00", "10"] and ds.open("10").info.name == other
    assert not ds.open("10").has_poses and len(ds.open("10")) == len(ds.open("00")) + 1
    assert ds.open("10").info.pose_source.startswith("none")
    assert open_dataset(root, sequences=["10"]).sequences == ["10"]
    assert open_dataset(root, "kitti360", scenes=[other]).sequences == ["10"]
    with pytest.raises(DataError, match="no drive 2013_05_28_drive_0099_sync"):
        open_dataset(root, scenes=["2013_05_28_drive_0099_sync"])


def test_the_reader_reads_fsspec_urls(world):
    """The same drive through an fsspec URL (memory://): same scans, poses, stamps and point bound."""
    import fsspec

    fs = fsspec.filesystem("memory")
    local = world[1]
    for p in local.rglob("*"):
        if p.is_file():
            fs.pipe(f"/k360-url/{p.relative_to(local).as_posix()}", p.read_bytes())
    try:
        a, b = open_dataset(local).open("00"), open_dataset("memory://k360-url").open("00")
        assert b.scan_ids == a.scan_ids and b.point_bound() == a.point_bound() and b.info == a.info
        np.testing.assert_array_equal(b.poses(), a.poses())
        np.testing.assert_array_equal(b.stamps, a.stamps)
        np.testing.assert_array_equal(b.read(1).xyz, a.read(1).xyz)
    finally:
        fs.rm("/k360-url", recursive=True)
