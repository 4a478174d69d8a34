"""The Waymo Open Dataset v2 reader: a synthetic drive written as v2 parquet range images reads back its points
(the column convention is right when every point lands back where the scanner cast it) and builds to the same
store as its SemanticKITTI tree."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from lidpm_data.errors import DataError
from lidpm_data.readers import detect_format, open_dataset
from tests._fixture_waymo import write_waymo
from tests._readertools import assert_same_store, build, kitti_scans, synth_drive

#: what the fixture's Waymo classes read back as (the synthetic world's SemanticKITTI id -> the id the reader must
#: give: the moving classes come back as the class, parking and fence as what Waymo calls them)
EXPECTED = {10: 10, 40: 40, 44: 40, 48: 48, 50: 50, 51: 50, 70: 70, 71: 71, 72: 72, 80: 80, 81: 81, 252: 10,
            254: 30}
#: float32 range rounding: a range of at most 120 m has an ulp of 7.6e-6 m; the SemanticKITTI points are float32
#: too, so the two readings differ by a few ulps (measured: 3.8e-6 m; with per-pixel poses 1.1e-5 m at a 200 m
#: world offset, whose float32 pixel translations round at 1.5e-5 m)
POINT_TOL = 1e-4


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = synth_drive(tmp_path_factory.mktemp("kitti"), n_scans=4, n_azimuth=512)
    return root, kitti_scans(root)


def assert_same_points(got: np.ndarray, want: np.ndarray, tol: float = POINT_TOL) -> None:
    """The same point set in another order: every point's nearest wanted point is within ``tol`` and no wanted
    point is taken twice."""
    from scipy.spatial import cKDTree

    assert len(got) == len(want)
    dist, idx = cKDTree(want).query(got)
    assert dist.max() < tol, dist.max()
    assert len(np.unique(idx)) == len(want)


def test_waymo_segment_builds_the_same_store_as_its_kitti_tree(world, tmp_path):
    root, _ = world
    wroot = write_waymo(root, tmp_path / "waymo")
    assert detect_format(wroot) == "waymo"
    a = build(root, tmp_path / "k.zarr", fmt="semantickitti")
    b = build(wroot, tmp_path / "w.zarr")
    assert_same_store(a, b, labels=False, point_tol=POINT_TOL)
    drive = b.sequence_attrs("00")["drive"]
    assert drive["reader"] == "waymo" and drive["time_source"] == "swept"
    assert drive["name"] == "10023947602400723454_1120_000_1140_000"


def test_points_rings_and_beam_table_follow_the_range_image(world, tmp_path):
    """With the extrinsic turned by 3 columns, each point is still the synthetic one, its ring is its row, and the
    beam table's ray of (ring, column) times the range is the point."""
    root, (pts, _, poses) = world
    wroot = write_waymo(root, tmp_path / "w", yaw_columns=3, labels=False)
    drive = open_dataset(wroot).open("00")
    drive = pickle.loads(pickle.dumps(drive))  # dask ships drives to workers
    np.testing.assert_allclose(drive.poses(), np.linalg.inv(poses[0])[None] @ poses, atol=1e-9)
    sensor = drive.beam_table
    assert sensor.name == "Waymo TOP (64 rows)" and sensor.n_beams == 64 and sensor.n_azimuth == 512
    assert drive.stamps is not None and abs(drive.scan_period() - 0.1) < 1e-6  # float64 s since 1970: 0.2 us
    dirs = sensor.ray_directions()
    for i in range(len(drive)):
        scan = drive.read(i)
        assert len(scan) == len(pts[i]) and scan.labels is None
        assert_same_points(scan.xyz, pts[i][:, :3])
        el = np.degrees(np.arcsin(scan.xyz[:, 2] / np.linalg.norm(scan.xyz, axis=1)))
        np.testing.assert_allclose(el, np.asarray(sensor.elevation_deg)[scan.ring], atol=1e-3)
        r = np.linalg.norm(scan.xyz.astype(np.float64), axis=1)
        az = np.arctan2(scan.xyz[:, 1], scan.xyz[:, 0])
        col = np.round((np.pi - az + np.deg2rad(sensor.azimuth_offset_deg[0])) / (2 * np.pi) * 512 - 0.5)
        col = col.astype(int) % 512
        np.testing.assert_allclose(dirs[scan.ring, col] * r[:, None], scan.xyz, atol=POINT_TOL)


def test_uniform_rows_from_min_and_max(tmp_path):
    """A calibration with only beam_inclination.min / max (uniform rows, Waymo's compute_inclination)."""
    from lidpm_data.synth import SynthConfig, generate_world

    root = generate_world(tmp_path / "k", SynthConfig(n_scans=2, seed=4, n_azimuth=512, sensor="os1-64"))
    pts, _, _ = kitti_scans(root)
    wroot = write_waymo(root, tmp_path / "w", uniform=True, labels=False, other_laser=False)
    drive = open_dataset(wroot).open("00")
    for i in range(len(drive)):
        np.testing.assert_allclose(drive.read(i).xyz, pts[i][:, :3], atol=POINT_TOL)


def test_per_pixel_poses_give_compensated_scans(world, tmp_path):
    root, (pts, _, _) = world
    wroot = write_waymo(root, tmp_path / "w", pixel_poses=True, offset_scale=0.05, labels=False)
    drive = open_dataset(wroot).open("00")
    assert drive.info.time_source == "compensated"
    for i in (0, len(drive) - 1):
        np.testing.assert_allclose(drive.read(i).xyz, pts[i][:, :3], atol=POINT_TOL)


def test_per_pixel_poses_move_a_swept_scan_to_the_frame_pose(tmp_path):
    """A swept world (each column measured at its own pose while the car drives on) with the pose of each column
    in lidar_pose/: every point comes back in the lidar frame at the frame's (mid-sweep) pose,
    ``inv(P_frame) @ P_column @ p``, computed here from the synthetic path."""
    import json

    from tests._fixture_waymo import column_poses, pixels

    root = synth_drive(tmp_path / "k", n_scans=3, n_azimuth=512, sweep=True)
    pts, _, poses = kitti_scans(root)
    meta = json.loads((root / "sequences" / "00" / "synth" / "config.json").read_text())
    el = np.asarray(meta["sensor"]["elevation_deg"])
    wroot = write_waymo(root, tmp_path / "w", pixel_poses=True, offset_scale=0.05, labels=False)
    drive = open_dataset(wroot).open("00")
    assert drive.info.time_source == "compensated"
    for i in range(len(drive)):
        cols = column_poses(meta, i, 512)
        np.testing.assert_allclose(cols[255:257].mean(axis=0)[:3, 3], poses[i][:3, 3], atol=1e-3)  # the middle
        _, col = pixels(pts[i][:, :3], el, 512, 0)
        p = pts[i][:, :3].astype(np.float64)
        rel = np.linalg.inv(poses[i])[None] @ cols[col]  # (N, 4, 4) the column's frame in the scan's
        want = np.einsum("nij,nj->ni", rel[:, :3, :3], p) + rel[:, :3, 3]
        moved = np.linalg.norm(want - p, axis=1)
        assert moved.max() > 0.3  # the sweep moved the points (1 m per scan: up to half a metre)
        np.testing.assert_allclose(drive.read(i).xyz, want, atol=POINT_TOL)


def test_labels_are_mapped_to_semantickitti_ids(world, tmp_path):
    root, (pts, labels, _) = world
    wroot = write_waymo(root, tmp_path / "w", label_every=2)
    drive = open_dataset(wroot).open("00")
    assert drive.has_labels and not drive.info.labels_mark_motion and "2 of 4" in drive.info.label_source
    for i in range(len(drive)):
        got = drive.read(i).labels
        if i % 2:
            assert not got.any()  # an unlabelled frame
            continue
        sem = labels[i] & 0xFFFF
        assert set(np.unique(sem).tolist()) <= set(EXPECTED), np.unique(sem)
        want = np.array([EXPECTED[int(s)] for s in sem], np.uint32) | (labels[i] & 0xFFFF0000)
        np.testing.assert_array_equal(got, want)


def test_second_return_and_scene_selection(world, tmp_path):
    root, (pts, _, _) = world
    for name in ("segment_b", "segment_a"):
        write_waymo(root, tmp_path / "w", segment=name, labels=False)
    ds = open_dataset(tmp_path / "w")
    assert ds.sequences == ["00", "01"] and ds.open("00").info.name == "segment_a"
    ds = open_dataset(tmp_path / "w", scenes="segment_b", second_return=True)
    assert ds.sequences == ["01"]
    scan = ds.open("01").read(1)
    n = len(pts[1])
    assert len(scan) == 2 * n and ds.open("01").point_bound() >= 2 * n
    np.testing.assert_allclose(scan.xyz[n:], 1.5 * scan.xyz[:n], rtol=1e-6, atol=POINT_TOL)  # fixture: 1.5 x range
    np.testing.assert_array_equal(scan.ring[n:], scan.ring[:n])
    with pytest.raises(DataError, match="no segment segment_c"):
        open_dataset(tmp_path / "w", scenes=["segment_c"])


def _cli(*args):
    from typer.testing import CliRunner

    from pipelines.cli import app

    return CliRunner().invoke(app, list(map(str, args)))


def test_the_documented_commands_and_a_truncated_file(world, tmp_path):
    """``check waymo_v2/ --scenes SEGMENT`` and ``build waymo_v2/ waymo.zarr`` (docs/data-and-store.md) run; a
    truncated parquet file is one line naming it, exit 2."""
    from lidpm_data.store import open_store

    root, _ = world
    wroot = write_waymo(root, tmp_path / "waymo_v2", segment="seg_1", labels=False, n_scans=2)
    cfg = tmp_path / "small.yaml"
    cfg.write_text("n_scan: 2000\nn_gt: 4000\nn_disc: 100\n")
    res = _cli("build", wroot, tmp_path / "waymo.zarr", "--config", cfg, "--scheduler", "synchronous")
    assert res.exit_code == 0, res.output
    st = open_store(tmp_path / "waymo.zarr")
    assert st.sequences == ["00"] and st.sequence_attrs("00")["drive"]["name"] == "seg_1"
    write_waymo(root, wroot, segment="seg_0", labels=False, n_scans=2)  # now seg_0 is 00, seg_1 is 01
    res = _cli("check", wroot, "--scenes", "seg_1")
    assert res.exit_code == 0, res.output
    assert "seg_1" in res.output and "seg_0" not in res.output and "waymo" in res.output
    lidar = wroot / "lidar" / "seg_0.parquet"
    data = lidar.read_bytes()
    lidar.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError) as err:
        open_dataset(wroot)
    assert err.value.path == lidar and "parquet" in str(err.value) and "\n" not in str(err.value)
    res = _cli("check", wroot)
    assert res.exit_code == 2 and "seg_0.parquet" in res.output and "Traceback" not in res.output
    assert len(res.output.strip().splitlines()) <= 2, res.output  # one message (rich may wrap a long path)


def test_an_fsspec_url_reads_the_same_drive(world, tmp_path):
    """The same segment on an fsspec filesystem (memory://) reads through the same code to the same drive."""
    import fsspec

    root, _ = world
    wroot = write_waymo(root, tmp_path / "w", pixel_poses=True, offset_scale=0.05, n_scans=2)
    fs = fsspec.filesystem("memory")
    for p in wroot.rglob("*.parquet"):
        fs.pipe(f"/waymo-test-{tmp_path.name}/{p.relative_to(wroot)}", p.read_bytes())
    url = f"memory://waymo-test-{tmp_path.name}"
    assert detect_format(url) == "waymo"
    local, remote = open_dataset(wroot).open("00"), pickle.loads(pickle.dumps(open_dataset(url).open("00")))
    np.testing.assert_array_equal(local.poses(), remote.poses())
    for i in range(len(local)):
        a, b = local.read(i), remote.read(i)
        np.testing.assert_array_equal(a.xyz, b.xyz)
        np.testing.assert_array_equal(a.labels, b.labels)


@pytest.mark.parametrize("per_column", [False, True])
def test_compensation_is_the_product_of_the_published_transforms(per_column):
    """``inv(P_frame E) P_pixel E p`` for each point, with P_pixel from Waymo's 3-2-1 Euler angles (scipy's
    intrinsic Z-Y'-X'' rotation as the independent reading); a pose image with one pose per column (all rows
    equal) takes the per-column path and gives the same."""
    from scipy.spatial.transform import Rotation

    from lidpm_data.readers.waymo import compensate
    from tests._fixture_waymo import extrinsic

    rng = np.random.default_rng(0)
    h, w, n = 4, 8, 200
    image = np.concatenate([rng.normal(0, 0.05, (h, w, 3)), rng.normal(0, 30, (h, w, 3)) + [900, -400, 20]], -1)
    if per_column:
        image[:] = image[:1]
    image = image.astype(np.float32)
    rows, cols = rng.integers(0, h, n), rng.integers(0, w, n)
    xyz = rng.normal(0, 20, (n, 3))
    ext = extrinsic(w, 1)
    frame = np.eye(4)
    frame[:3, :3] = Rotation.from_euler("ZYX", [0.3, 0.02, -0.01]).as_matrix()
    frame[:3, 3] = [905, -395, 21]
    want = np.empty_like(xyz)
    for k in range(n):
        roll, pitch, yaw, *t = image[rows[k], cols[k]].astype(np.float64)
        px = np.eye(4)
        px[:3, :3] = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
        px[:3, 3] = t
        want[k] = (np.linalg.inv(frame @ ext) @ px @ ext @ np.append(xyz[k], 1.0))[:3]
    np.testing.assert_allclose(compensate(xyz, rows, cols, image, frame, ext), want, atol=1e-9)


def test_without_vehicle_poses_the_drive_asks_for_kiss_icp(world, tmp_path):
    import shutil

    root, (pts, _, _) = world
    wroot = write_waymo(root, tmp_path / "w", pixel_poses=True, labels=False, n_scans=2)
    shutil.rmtree(wroot / "vehicle_pose")
    drive = open_dataset(wroot).open("00")
    assert not drive.has_poses and "--poses kiss-icp" in drive.info.pose_source
    assert drive.info.time_source == "swept"  # per-pixel poses need the frame's pose: not used
    np.testing.assert_allclose(drive.read(1).xyz, pts[1][:, :3], atol=POINT_TOL)
