"""The nuScenes v1.0 reader (``lidpm_data.readers.nuscenes``): the synthetic world written as a nuScenes tree
(``tests/_fixture_nuscenes.py``) builds to the store of its SemanticKITTI tree; poses, stamps, rings, lidarseg
labels, scene selection, bad input in one line, ``check``, ``resample`` both ways, and a real LIDAR_TOP sweep."""

from __future__ import annotations

import json
import shutil
from unittest import mock

import numpy as np
import pytest
from _fixture_nuscenes import (
    LIDARSEG_INDEX,
    SEMANTICKITTI_TO_LIDARSEG,
    load,
    ring_column,
    save,
    write_nuscenes,
)
from _readertools import assert_same_store, build, kitti_scans, synth_drive
from typer.testing import CliRunner

from lidpm_data.errors import DataError
from lidpm_data.formats import kitti
from lidpm_data.readers import detect_format, open_dataset
from lidpm_data.readers import nuscenes as N

NUSCENES_SWEEP = "mmdetection3d/demo/data/nuscenes/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"


def _cli(*args):
    from pipelines.cli import app
    from pipelines.commands._common import console

    with mock.patch.object(console, "_width", None):  # rich keeps the width it found first; 250 columns here
        return CliRunner().invoke(app, list(map(str, args)), env={"COLUMNS": "250"})


def _expected_labels(labels: np.ndarray) -> np.ndarray:
    """The SemanticKITTI ids the reader gives for the world's labels written as lidarseg classes."""
    return np.array([N.LIDARSEG_TO_SEMANTICKITTI[SEMANTICKITTI_TO_LIDARSEG[int(s)]] for s in labels & 0xFFFF],
                    np.uint32)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The synthetic world: 5 scans of 512 columns (SemanticKITTI tree, sequence 00)."""
    return synth_drive(tmp_path_factory.mktemp("nus_world"))


@pytest.fixture(scope="module")
def nus(world, tmp_path_factory):
    """The world as a nuScenes v1.0-mini dataroot: scene-0061 (all 5 scans; keyframes 0, 2, 4, the last without
    lidarseg) and scene-0103 (scans 0-2)."""
    return write_nuscenes(tmp_path_factory.mktemp("nus") / "nuscenes", world,
                          {"scene-0061": None, "scene-0103": [0, 1, 2]}, unlabelled_keyframes=(2,))


@pytest.fixture(scope="module")
def stores(world, nus, tmp_path_factory):
    """(SemanticKITTI store, nuScenes store of scene-0061) of the same world."""
    tmp = tmp_path_factory.mktemp("nus_stores")
    return build(world, tmp / "kitti.zarr"), build(nus, tmp / "nus.zarr", scenes=["scene-0061"])


def test_the_nuscenes_tree_builds_to_the_semantickitti_store(stores):
    """Same poses (1e-6), raw points, map, crops and samples as the SemanticKITTI build of the world; the ring ids
    of the .pcd.bin give the rings the KITTI build recovers from the point order; the store records the reader."""
    ref, st = stores
    assert st.sequences == ["61"]
    assert_same_store(st, ref, seq_a="61", labels=False, pose_tol=1e-6)
    for i in range(st.n_scans("61")):
        mine, theirs = st.read_rings("61", i), ref.read_rings("00", i)
        assert mine.beams.source == "ring ids" and theirs.beams.source == "point order"
        np.testing.assert_array_equal(mine.row, theirs.row)
    drive = st.sequence_attrs("61")["drive"]
    assert drive["reader"] == "nuscenes" and drive["name"] == "scene-0061"
    assert drive["time_source"] == "compensated" and drive["labels_mark_motion"] is False
    assert abs(drive["scan_period"] - 0.1) < 1e-5
    assert st.sequence_attrs("61")["pose_source"].startswith("dataset (ego_pose · calibrated_sensor")


def test_the_reader_follows_the_lidar_top_chain(nus, world):
    """Scans = the LIDAR_TOP chain from the first sample's keyframe (the sweep before it and the camera records
    left out), in time order; sensor poses = ego_pose · calibrated_sensor relative to the first sweep; stamps in
    seconds; points and ring ids as written."""
    pts, _, poses = kitti_scans(world)
    assert detect_format(nus) == "nuscenes" and N.detect(nus / "v1.0-mini")
    ds = open_dataset(nus)
    assert ds.reader == "nuscenes" and ds.sequences == ["61", "103"]
    d = ds.open("61")
    assert d.info.name == "scene-0061" and d.scan_ids == [f"{k:06d}" for k in range(5)]
    assert [p.parent.parent.name for p in d.sources] == ["samples", "sweeps", "samples", "sweeps", "samples"]
    np.testing.assert_allclose(d.poses(), np.linalg.inv(poses[0])[None] @ poses, atol=1e-6)
    np.testing.assert_allclose(np.diff(d.stamps), 0.1, atol=1e-5)
    assert d.stamps[0] == pytest.approx(1532402927.647951)
    for i in range(len(d)):
        scan = d.read(i)
        np.testing.assert_array_equal(scan.xyz, pts[i][:, :3])
        np.testing.assert_array_equal(scan.intensity, pts[i][:, 3])
        np.testing.assert_array_equal(scan.ring, ring_column(pts[i][:, :3]))
        assert scan.time is None
    assert d.point_bound() == max(len(p) for p in pts)
    short = ds.open("103")
    assert len(short) == 3 and short.info.name == "scene-0103"
    np.testing.assert_allclose(short.poses(), np.linalg.inv(poses[0])[None] @ poses[:3], atol=1e-6)
    # the table folder itself is a root too, and names the version
    assert open_dataset(nus / "v1.0-mini", "nuscenes").sequences == ["61", "103"]


def test_the_chain_ends_where_the_next_scene_begins(nus, tmp_path):
    """A chain whose last sweep names the next scene's first keyframe (one log, consecutive scenes) stops there."""
    root = tmp_path / "nuscenes"
    shutil.copytree(nus, root)
    recs = load(root, "sample_data")
    lidar = [r for r in recs if r["filename"].endswith(".pcd.bin")]
    first_b = next(r for r in lidar if r["is_key_frame"] and r["sample_token"] ==
                   next(s for s in load(root, "scene") if s["name"] == "scene-0103")["first_sample_token"])
    last_a = [r for r in lidar if r["next"] == "" and r["token"] != first_b["token"]][0]
    last_a["next"] = first_b["token"]
    save(root, "sample_data", recs)
    ds = open_dataset(root)
    assert len(ds.open("61")) == 5 and len(ds.open("103")) == 3


def test_lidarseg_labels_are_mapped_and_every_scan_of_a_labelled_drive_has_labels(nus, world, stores):
    """Keyframes with lidarseg: the class of each index (category.json) as SemanticKITTI ids; sweeps and the
    keyframe without lidarseg: all 0 (unlabelled), so the store has a label row for every scan."""
    _, labels, _ = kitti_scans(world)
    d = open_dataset(nus).open("61")
    assert d.has_labels and d.info.label_source.startswith("dataset (nuScenes-lidarseg")
    assert any("1 keyframe without lidarseg" in n for n in d.info.notes)
    for i in range(len(d)):
        got = d.read(i).labels
        want = _expected_labels(labels[i]) if i in (0, 2) else np.zeros(len(labels[i]), np.uint32)
        np.testing.assert_array_equal(got, want)
    assert set(np.unique(d.read(0).labels)) >= {40, 48, 50, 70, 10}  # road, sidewalk, building, vegetation, car
    _, st = stores
    for i in range(st.n_scans("61")):
        _, stored = st.read_raw("61", i)
        assert stored is not None
        np.testing.assert_array_equal(stored, d.read(i).labels)


def test_the_label_tables_cover_the_32_classes():
    """The mapping names each of nuScenes-lidarseg's 32 classes once and maps it to a SemanticKITTI id; the
    classes that can move are among them; the class of a label value is read from category.json's index."""
    from lidpm_data.formats.labels import label_names

    assert set(N.LIDARSEG_TO_SEMANTICKITTI) == set(LIDARSEG_INDEX) and len(LIDARSEG_INDEX) == 32
    assert set(N.LIDARSEG_TO_SEMANTICKITTI.values()) <= set(label_names())
    assert N.LIDARSEG_TO_SEMANTICKITTI["noise"] == 0 and N.CAN_MOVE <= set(LIDARSEG_INDEX)
    assert {"vehicle.car", "human.pedestrian.adult", "animal"} <= N.CAN_MOVE
    assert not {"static.manmade", "flat.driveable_surface", "vehicle.ego"} & N.CAN_MOVE
    swapped = [{"token": "a", "name": "vehicle.car", "index": 24}, {"token": "b", "name": "flat.driveable_surface",
                                                                      "index": 17}]
    lut, unmapped = N.label_lut(swapped + [{"token": "c", "name": "vehicle.hovercraft", "index": 40}], "category.json")
    assert lut[24] == 10 and lut[17] == 40 and lut[40] == 0 and unmapped == ["vehicle.hovercraft"]
    with pytest.raises(DataError, match="index"):
        N.label_lut([{"token": "a", "name": "vehicle.car"}], "category.json")


def test_scenes_select_the_drives(nus):
    assert open_dataset(nus, scenes=["scene-0103"]).sequences == ["103"]
    assert open_dataset(nus, scenes=["scene-0103", "scene-0061"]).sequences == ["61", "103"]
    assert open_dataset(nus, sequences=["103"]).sequences == ["103"]
    with pytest.raises(DataError) as err:
        open_dataset(nus, scenes=["scene-9999"])
    assert err.value.path.name == "scene.json" and "scene-9999" in err.value.problem
    assert "scene-0061" in err.value.problem  # the scenes there are
    with pytest.raises(DataError, match="no sequence 07"):
        open_dataset(nus, sequences=["07"])
    with pytest.raises(DataError, match="--topic does not apply"):
        open_dataset(nus, topic="/points")
    res = _cli("check", nus, "--scenes", "scene-0103")
    assert res.exit_code == 0, res.output
    assert "scene-0103" in res.output and "scene-0061" not in res.output


def test_the_version_picks_the_table_folder(nus, tmp_path):
    root = tmp_path / "two"
    shutil.copytree(nus, root)
    shutil.copytree(root / "v1.0-mini", root / "v1.0-trainval")
    with pytest.raises(DataError, match="several table folders .*v1.0-mini, v1.0-trainval.*version"):
        open_dataset(root)
    assert open_dataset(root, version="v1.0-trainval").open("61").path.name == "v1.0-trainval"
    with pytest.raises(DataError, match="no such table folder"):
        open_dataset(root, version="v1.0-test")


def _break(root, problem: str) -> tuple[str, str]:
    """Damage the tree ``root``: (the file the error must name, what it must say)."""
    if problem == "missing table":
        (root / "v1.0-mini" / "ego_pose.json").unlink()
        return "ego_pose.json", "missing"
    if problem == "broken chain":
        recs = load(root, "sample_data")
        lidar = [r for r in recs if r["filename"].endswith(".pcd.bin") and r["prev"]]
        lidar[1]["next"] = "0123456789abcdef0123456789abcdef"
        save(root, "sample_data", recs)
        return "sample_data.json", f"sample_data {lidar[1]['token']} names next 0123456789abcdef"
    if problem == "missing pcd.bin":
        sweep = sorted((root / "sweeps" / "LIDAR_TOP").glob("*.pcd.bin"))[1]
        sweep.unlink()
        return sweep.name, "missing (LIDAR_TOP sample_data"
    raise AssertionError(problem)


@pytest.mark.parametrize("problem", ["missing table", "broken chain", "missing pcd.bin"])
def test_bad_input_is_one_line_naming_the_file(nus, tmp_path, problem):
    root = tmp_path / "nuscenes"
    shutil.copytree(nus, root)
    name, message = _break(root, problem)
    with pytest.raises(DataError) as err:
        ds = open_dataset(root, "nuscenes")
        for s in ds.sequences:
            drive = ds.open(s)
            for i in range(len(drive)):
                drive.read(i)
    assert err.value.path.name == name and message in err.value.problem
    for argv in (("check", root), ("build", root, tmp_path / "s.zarr")):
        res = _cli(*argv)
        assert res.exit_code == 2, res.output
        out = res.output.strip()
        assert out.startswith("error: ") and len(out.splitlines()) == 1, res.output
        assert name in out and message in out and "Traceback" not in out
    if problem != "missing pcd.bin":  # refused when the tables are read, before a store is made
        assert not (tmp_path / "s.zarr").exists()


def test_check_reports_the_reader_poses_rings_and_labels(nus):
    res = _cli("check", nus, "--sequences", "61")
    assert res.exit_code == 0, res.output
    out = res.output
    assert f"{nus} (nuscenes)" in out and "scene-0061" in out and "scene-0103" not in out
    assert "ego_pose · calibrated_sensor" in out and "compensated" in out
    assert "file (pcd.bin ring column)" in out and "nuScenes-lidarseg" in out and "LIDAR_TOP" in out
    assert "61: lidarseg labels on 2 of 5 scans" in out and "1 sequence(s) read without error" in out


def test_a_real_lidar_top_sweep_is_read_exactly(shared_data, world, tmp_path):
    """The real nuScenes sweep (34,688 points, rings 0-31) as the first keyframe of a fixture tree: the reader gives
    its points, intensities and ring ids exactly, and its rings are the file's 32."""
    from lidpm_data.drive.rings import recover_rings

    root = write_nuscenes(tmp_path / "nuscenes", world, {"scene-0061": [0, 1]}, lidarseg=False)
    first = next(r for r in load(root, "sample_data") if r["is_key_frame"] and r["filename"].endswith(".pcd.bin"))
    shutil.copyfile(shared_data / NUSCENES_SWEEP, root / first["filename"])
    raw = np.fromfile(shared_data / NUSCENES_SWEEP, np.float32).reshape(-1, 5)
    d = open_dataset(root).open("61")
    assert not d.has_labels and d.info.label_source.startswith("none")
    scan = d.read(0)
    assert len(scan) == 34688
    np.testing.assert_array_equal(scan.xyz, raw[:, :3])
    np.testing.assert_array_equal(scan.intensity, raw[:, 3])
    np.testing.assert_array_equal(scan.ring, raw[:, 4].astype(np.int16))
    assert scan.ring.min() == 0 and scan.ring.max() == 31 and scan.labels is None
    rings = recover_rings(scan.xyz, scan.ring)
    assert rings.beams.n_beams == 32 and rings.beams.source == "ring ids"
    assert _cli("check", root).exit_code == 0


@pytest.mark.slow
def test_resample_a_nuscenes_root_to_64_beams(world, tmp_path):
    """``resample NUSCENES_ROOT --sensor 64beam --out OUT``: every scene a sequence of the KITTI tree, with its poses
    and a label file for every scan (the sweep's all 0)."""
    root = write_nuscenes(tmp_path / "nuscenes", world, {"scene-0061": [0, 1]})
    res = _cli("resample", root, "--sensor", "64beam", "--out", tmp_path / "out")
    assert res.exit_code == 0, res.output
    seq = kitti.open_sequence(tmp_path / "out", "61")
    assert len(seq) == 2 and seq.has_labels
    _, _, poses = kitti_scans(world)
    np.testing.assert_allclose(seq.poses, np.linalg.inv(poses[0])[None] @ poses[:2], atol=1e-5)
    key, sweep = seq.read(0), seq.read(1)
    assert len(key[0]) > 10000 and set(np.unique(key[1] & 0xFFFF)) >= {40, 50}
    assert not (sweep[1] & 0xFFFF).any()
    assert json.loads((tmp_path / "out" / "sequences" / "61" / "resample.json").read_text())


def test_resample_a_kitti_tree_to_the_nuscenes_sensor(world, tmp_path):
    """``resample KITTI_TREE --sensor nuscenes-top``: the world's scans on the nuScenes LIDAR_TOP's 32 beams."""
    from lidpm_data.sensors import get_sensor

    res = _cli("resample", world, "--sensor", "nuscenes-top", "--out", tmp_path / "out")
    assert res.exit_code == 0, res.output
    seq = kitti.open_sequence(tmp_path / "out", "00")
    assert len(seq) == 5 and seq.has_labels
    pts = seq.read_scan(2)
    el = np.degrees(np.arctan2(pts[:, 2], np.linalg.norm(pts[:, :2], axis=1)))
    beams = np.asarray(get_sensor("nuscenes").elevation_deg)
    assert len(pts) > 5000 and np.abs(el[:, None] - beams[None]).min(axis=1).max() < 0.05


@pytest.mark.slow
def test_build_a_scene_by_its_number(nus, tmp_path):
    """``build NUSCENES_ROOT STORE --sequences 103``: scene-0103 alone, with the default settings (its labels mark
    what can move: the map drops movers by labels and visibility)."""
    from lidpm_data.store import open_store

    res = _cli("build", nus, tmp_path / "nus.zarr", "--sequences", "103", "--scheduler", "synchronous")
    assert res.exit_code == 0, res.output
    st = open_store(tmp_path / "nus.zarr")
    assert st.sequences == ["103"] and st.n_scans("103") == 3
    assert st.map_record("103")["dynamic"] == "both" and st.map_record("103")["deskewed"] is False
    assert st.sequence_attrs("103")["drive"]["name"] == "scene-0103"
