"""The ROS bag / MCAP reader: a synthetic drive written as PointCloud2 messages (ROS 1 and ROS 2, several field
layouts) reads back its points exactly; topic choice and missing pieces are refused in one line."""

from __future__ import annotations

import pickle
import sys

import numpy as np
import pytest

pytest.importorskip("rosbags")

from lidpm_data.errors import DataError  # noqa: E402
from lidpm_data.readers import detect_format, open_dataset  # noqa: E402
from tests._fixture_rosbag import PERIOD_NS, START_NS, world_scans, write_bag  # noqa: E402
from tests._readertools import synth_drive  # noqa: E402


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = synth_drive(tmp_path_factory.mktemp("kitti"), n_scans=3, n_azimuth=512)
    return root, world_scans(root)[0]


CASES = [("ros1", "velodyne", False, "drive.bag"), ("ros2", "ouster", False, "drive"),
         ("ros2-mcap", "ouster", True, "drive"), ("mcap", "velodyne", False, "drive.mcap")]


@pytest.mark.parametrize(("kind", "layout", "bigendian", "name"), CASES)
def test_each_bag_reads_back_the_points(world, tmp_path, kind, layout, bigendian, name):
    """x, y, z, intensity and ring exactly as written (float32 in, float32 out; an organised cloud's NaN pixels
    dropped, its row padding skipped); per-point times in seconds about the sweep's middle; header stamps."""
    root, scans = world
    bag = write_bag(root, tmp_path / name, kind, layout, bigendian=bigendian)
    assert detect_format(bag) == "rosbag"
    ds = open_dataset(bag)
    assert ds.sequences == ["00"]
    drive = pickle.loads(pickle.dumps(ds.open("00")))
    assert drive.info.name == name and drive.info.time_source == "per point" and not drive.has_poses
    assert drive.info.pose_source.startswith("none") and "kiss-icp" in drive.info.pose_source
    np.testing.assert_allclose(drive.stamps, (START_NS + PERIOD_NS * np.arange(3)) * 1e-9, rtol=0, atol=1e-6)
    assert len(drive) == len(scans) and drive.scan_ids == ["000000", "000001", "000002"]
    for i, want in enumerate(scans):
        scan = drive.read(i)
        np.testing.assert_array_equal(scan.xyz, want["xyz"])
        np.testing.assert_array_equal(scan.intensity, want["intensity"])
        np.testing.assert_array_equal(scan.ring, want["ring"])
        # the written times: (col + 0.5) / W of a 0.1 s sweep; read back relative to the middle of their span
        t = want["t_s"] if layout == "velodyne" else np.round(want["t_s"] * 1e9) * 1e-9
        if layout == "velodyne":
            t = t.astype(np.float32).astype(np.float64)
        np.testing.assert_allclose(scan.time, t - (t.min() + t.max()) / 2, atol=1e-9)
        assert drive.point_bound() >= len(scan)


def test_topics_are_chosen_or_refused_in_one_line(world, tmp_path):
    root, scans = world
    bag = write_bag(root, tmp_path / "two.bag", extra_topics=("/os_cloud",), n_scans=2)
    with pytest.raises(DataError) as err:
        open_dataset(bag)
    msg = str(err.value)
    assert "/points" in msg and "/os_cloud" in msg and "--topic" in msg and "\n" not in msg
    drive = open_dataset(bag, topic="/os_cloud").open("00")
    assert len(drive) == 2 and drive.info.notes == ("topic /os_cloud",)
    np.testing.assert_array_equal(drive.read(1).xyz, scans[1]["xyz"])
    with pytest.raises(DataError, match="no PointCloud2 topic /nope"):
        open_dataset(bag, topic="/nope")
    none = write_bag(root, tmp_path / "chat.bag", clouds=False)
    with pytest.raises(DataError) as err:
        open_dataset(none, fmt="rosbag")
    assert err.value.path == none and "no sensor_msgs/msg/PointCloud2 topic" in str(err.value)
    assert "/chatter" in str(err.value)


def test_a_missing_rosbags_package_names_the_extra(world, tmp_path, monkeypatch):
    root, _ = world
    bag = write_bag(root, tmp_path / "d.bag", n_scans=1)
    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)  # import fails as if rosbags were not installed
    with pytest.raises(DataError) as err:
        open_dataset(bag)
    assert 'pip install "lidpm[rosbag]"' in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize(("kind", "name"), [("ros1", "cut.bag"), ("mcap", "cut.mcap"), ("ros2", "cut")])
def test_a_truncated_bag_is_one_error_naming_it(world, tmp_path, kind, name):
    root, _ = world
    bag = write_bag(root, tmp_path / name, kind, n_scans=2)
    f = bag if bag.is_file() else next(bag.glob("*.db3"))
    data = f.read_bytes()
    f.write_bytes(data[: len(data) - 100])
    with pytest.raises(DataError) as err:
        drive = open_dataset(bag, fmt="rosbag").open("00")
        for i in range(len(drive)):
            drive.read(i)
    assert err.value.path == bag and "\n" not in str(err.value)


def test_truncated_cloud_data_is_refused_naming_the_message(world):
    from rosbags.typesys import Stores, get_typestore

    from lidpm_data.readers.rosbag import scan_of_message
    from tests._fixture_rosbag import encode, message

    _, scans = world
    enc = encode(scans[0], "ouster", 64, 512)
    enc["data"] = enc["data"][: len(enc["data"]) // 2]
    msg = message(get_typestore(Stores.ROS2_HUMBLE), enc, START_NS)
    with pytest.raises(DataError, match="truncated") as err:
        scan_of_message("bag.mcap (/points message 0)", msg)
    assert "bag.mcap" in str(err.value)


def _cli(*args):
    from typer.testing import CliRunner

    from pipelines.cli import app

    return CliRunner().invoke(app, list(map(str, args)))


@pytest.mark.slow
def test_a_bag_builds_with_kiss_icp_poses(tmp_path):
    """A short bag (no poses) builds with ``--poses kiss-icp`` and the estimate follows the synthetic drive. The
    world is swept (each column measured at its own time while the car drives on), so the bag's per-point times
    are true and KISS-ICP deskews with them. Measured on this 6-scan street: 0.05-0.2 m off for scans 1-4, 0.64 m
    for the last (KISS-ICP deskewing on the feature-poor synthetic street drifts more than without it: 0.14 m over
    10 scans undeskewed, 0.55 m deskewed with these times or with times from the azimuth alike)."""
    from lidpm_data.formats import kitti
    from lidpm_data.store import open_store

    root = synth_drive(tmp_path / "k", n_scans=6, seed=5, n_azimuth=1024, sweep=True)
    true = kitti.open_sequence(root, "00").poses
    bag = write_bag(root, tmp_path / "drive.bag")
    cfg = tmp_path / "small.yaml"
    cfg.write_text("n_scan: 2000\nn_gt: 4000\nn_disc: 100\n")
    res = _cli("check", bag, "--topic", "/points")
    assert res.exit_code == 0 and "rosbag" in res.output, res.output
    res = _cli("build", bag, tmp_path / "drive.zarr", "--poses", "kiss-icp", "--config", cfg,
               "--scheduler", "synchronous")
    assert res.exit_code == 0, res.output
    st = open_store(tmp_path / "drive.zarr")
    est = st.poses("00")
    rel = np.linalg.inv(true[0])[None] @ true
    assert est.shape == (6, 4, 4)
    err = np.linalg.norm(est[:, :3, 3] - rel[:, :3, 3], axis=1)
    assert err.max() < 1.0 and np.median(err) < 0.2, err
    travelled = np.linalg.norm(est[-1, :3, 3])
    assert 4.0 < travelled < 5.5, travelled  # the car drove 5 m
    attrs = st.sequence_attrs("00")
    assert attrs["drive"]["reader"] == "rosbag" and attrs["pose_source"]["method"] == "kiss-icp"
    assert attrs["pose_source"]["deskew"] is True  # the bag's per-point times say the scans are swept
