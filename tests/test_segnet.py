"""The downstream benchmark's instrument (benchmarks/segnet.py): it learns a constructed two-class case, its
confusion matrix and IoU agree with a direct count, and the benchmark's two sensors see the same world."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import segnet  # noqa: E402

CAR, ROAD, BUILDING = 1, 9, 13  # learning classes


def _two_class_cloud(seed: int = 0) -> segnet.Scan:
    """A road plane 1.7 m below the sensor and a car-sized box standing on it, 8 m ahead."""
    rng = np.random.default_rng(seed)
    road = np.column_stack([rng.uniform(-15, 15, (800, 2)), rng.normal(-1.7, 0.01, 800)])
    box = rng.uniform([6.0, -1.0, -1.7], [10.0, 1.0, -0.2], (300, 3))
    road = road[~((road[:, 0] > 5.5) & (road[:, 0] < 10.5) & (np.abs(road[:, 1]) < 1.5))]
    xyz = np.concatenate([road, box]).astype(np.float32)
    return segnet.Scan(xyz, np.r_[np.full(len(road), ROAD), np.full(len(box), CAR)].astype(np.int64))


SMALL = segnet.SegNetConfig(channels=(8, 16, 24), voxel_size=0.4, steps=30, batch=1, lr=5e-3, augment=False)


def test_training_learns_a_two_class_scene():
    scan = _two_class_cloud()
    net, info = segnet.train([scan], SMALL, seed=0)
    assert info["losses"][-1] < 0.5 * info["losses"][0]
    pred = segnet.predict(net, scan.xyz)
    assert (pred == scan.labels).mean() > 0.95
    iou = segnet.iou_per_class(segnet.confusion(net, [scan]))
    assert set(iou) == {CAR, ROAD}  # only the classes present in the truth
    assert min(iou.values()) > 0.8


def test_confusion_and_iou_match_a_direct_count():
    rng = np.random.default_rng(3)
    scans = []
    for k in range(2):
        s = _two_class_cloud(k)
        lab = s.labels.copy()
        lab[rng.random(len(lab)) < 0.1] = 0  # ignored points
        lab[rng.random(len(lab)) < 0.1] = BUILDING
        far = rng.uniform(60, 80, (50, 3)).astype(np.float32)  # beyond max_range: left out
        scans.append(segnet.Scan(np.concatenate([s.xyz, far]), np.r_[lab, np.full(50, CAR)]))
    net = segnet.SegNet(SMALL.model_copy(update={"n_classes": 20})).eval()
    conf = segnet.confusion(net, scans)
    truth, pred = [], []
    for s in scans:
        p = segnet.predict(net, s.xyz)
        near = np.linalg.norm(s.xyz, axis=1) < SMALL.max_range
        assert (p[~near] == 0).all() and (p[near] != 0).all()
        keep = near & (s.labels != 0)
        truth.append(s.labels[keep])
        pred.append(p[keep])
    truth, pred = np.concatenate(truth), np.concatenate(pred)
    assert conf.sum() == len(truth)
    for t in range(20):
        for q in range(20):
            assert conf[t, q] == np.sum((truth == t) & (pred == q))
    half = [np.arange(len(s.xyz)) % 2 == 0 for s in scans]  # a mask: the network sees all, every 2nd point counts
    masked = segnet.confusion(net, scans, half)
    keep_half = np.concatenate([m[(np.linalg.norm(s.xyz, axis=1) < SMALL.max_range) & (s.labels != 0)]
                                for s, m in zip(scans, half, strict=True)])
    assert masked.sum() == keep_half.sum()
    assert (masked == np.bincount(truth[keep_half] * 20 + pred[keep_half], minlength=400).reshape(20, 20)).all()
    iou = segnet.iou_per_class(conf)
    assert set(iou) == {CAR, ROAD, BUILDING}
    for c, v in iou.items():
        union = np.sum((truth == c) | (pred == c))
        assert v == pytest.approx(np.sum((truth == c) & (pred == c)) / union)


def test_source_and_target_scans_of_one_pose_see_the_same_world(tmp_path):
    """The 64-beam scan the world wrote and the 32-beam scan the benchmark casts at the same pose and time: where
    a target point lies on (within 3 cm of) a source point, both carry the same label."""
    import bench_downstream as bd
    from scipy.spatial import cKDTree

    from lidpm_data.formats import kitti
    from lidpm_data.sensors import get_sensor
    from lidpm_data.synth import load_truth

    root = bd.world(tmp_path / "w", ("00",), 3, seed=5, n_azimuth=720)
    truth = load_truth(root / "sequences" / "00")
    src, src_lab = kitti.open_sequence(root, "00").read(2)
    tgt, tgt_lab = bd.target_scan(truth, 2, get_sensor(bd.TARGET_SENSOR), seed=5)
    assert len(tgt) > 5000
    d, j = cKDTree(src[:, :3]).query(tgt[:, :3])
    close = d < 0.03
    assert close.sum() > 200
    agree = bd.learning(tgt_lab[close]) == bd.learning(src_lab[j[close]])
    assert agree.mean() > 0.97
    # the target sensor's own elevations: its rings are not the source's
    el = np.degrees(np.arctan2(tgt[:, 2], np.hypot(tgt[:, 0], tgt[:, 1])))
    assert el.max() > 5.0 > np.degrees(np.arctan2(src[:, 2], np.hypot(src[:, 0], src[:, 1]))).max()


def test_the_source_field_of_view_is_the_hdl64e_beams_and_half_their_outer_gap():
    import bench_downstream as bd

    deg = np.array([2.1, 2.3, 5.0, 10.0, 0.0, -24.8, -25.1, -30.0])
    xyz = np.column_stack([np.full(len(deg), 20.0), np.zeros(len(deg)), 20.0 * np.tan(np.radians(deg))])
    assert bd.in_source_fov(xyz).tolist() == [True, False, False, False, True, True, False, False]


def test_every_mode_setting_has_its_own_cache(tmp_path):
    """The benchmark caches worlds, stores and training sets per mode; a changed data setting (any field but the
    training budget) must not pick up the scans of the old one, and the budget must not throw the data away."""
    import dataclasses

    import bench_downstream as bd

    quick = bd.MODES["quick"]
    key = bd.mode_dir(tmp_path, "quick", quick, 7)
    assert key == bd.mode_dir(tmp_path, "quick", dataclasses.replace(quick), 7)
    assert key != bd.mode_dir(tmp_path, "quick", quick, 11)
    assert key == bd.mode_dir(tmp_path, "quick", quick, 7, "64to32")  # the first direction's caches keep their names
    assert key != bd.mode_dir(tmp_path, "quick", quick, 7, "32to64")
    assert bd.mode_dir(tmp_path, "full", bd.MODES["full"], 7) not in (key, bd.mode_dir(tmp_path, "full", quick, 7))
    for field in dataclasses.fields(bd.Mode):
        value = getattr(quick, field.name)
        changed = value + ("09",) if isinstance(value, tuple) else value + 1
        other = bd.mode_dir(tmp_path, "quick", dataclasses.replace(quick, **{field.name: changed}), 7)
        assert (other == key) == (field.name in bd.TRAINING_FIELDS), field.name


def test_unknown_training_set_is_refused_before_anything_is_written(tmp_path):
    import subprocess

    bench = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_downstream.py"
    r = subprocess.run([sys.executable, str(bench), "--quick", "--sets", "raw,bogus", "--work", str(tmp_path / "w")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "bench_downstream.py: --sets: unknown training sets bogus; "
        "valid: source, raw, fused, scene, scene-comp, target"]
    assert not (tmp_path / "w").exists()


def test_a_mounted_target_is_cast_from_its_mount_and_names_its_caches(tmp_path, monkeypatch):
    """--mount-offset: the target scan is cast from the offset origin (the road 0.5 m farther below a sensor
    mounted 0.5 m higher, the same labels), the source's field of view is measured from the source's origin, and
    every cache but the source's own scans carries the mount in its name (the same-mount names stay)."""
    import bench_downstream as bd

    from lidpm_data.sensors import get_sensor
    from lidpm_data.synth import load_truth

    root = bd.world(tmp_path / "w", ("00",), 3, seed=5, n_azimuth=720)
    truth = load_truth(root / "sequences" / "00")
    sensor = get_sensor(bd.TARGET_SENSOR)
    here, here_lab = bd.target_scan(truth, 1, sensor, seed=5, offset=(0.0, 0.0, 0.0))
    up, up_lab = bd.target_scan(truth, 1, sensor, seed=5, offset=(0.0, 0.0, 0.5))
    road = 40  # the SemanticKITTI raw label of road
    near = lambda p, lab: (lab & 0xFFFF == road) & (np.hypot(p[:, 0], p[:, 1]) < 15)  # noqa: E731
    dz = np.median(here[near(here, here_lab), 2]) - np.median(up[near(up, up_lab), 2])
    assert dz == pytest.approx(0.5, abs=0.05)
    assert bd.set_file("raw", "onepass") == "raw" and bd.mount_tag((0.0, 0.0, 0.0)) == ""
    monkeypatch.setattr(bd, "MOUNT", (0.0, 0.0, 0.5))
    assert [bd.set_file(n, "onepass") for n in ("source", "raw", "fused", "test")] == [
        "source", "raw_at0_0_0.5", "fused-onepass_at0_0_0.5", "test_at0_0_0.5"]
    # 20 m ahead: target-frame z -0.5 is the source's horizon (0 deg), z 0.5 its +2.9 deg (above the HDL-64E's top)
    xyz = np.array([[20.0, 0.0, -0.5], [20.0, 0.0, 0.0], [20.0, 0.0, 0.5]])
    assert bd.in_source_fov(xyz).tolist() == [True, True, False]
    with pytest.raises(SystemExit):
        bd.parse_mount("0,0")


def test_a_bad_mount_offset_is_refused_before_anything_is_written(tmp_path):
    import subprocess

    bench = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_downstream.py"
    r = subprocess.run([sys.executable, str(bench), "--quick", "--mount-offset", "0,up,1", "--work",
                        str(tmp_path / "w")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "bench_downstream.py: --mount-offset: expected three numbers X,Y,Z in metres, got '0,up,1'"]
    assert not (tmp_path / "w").exists()


def test_completion_caches_are_named_by_the_completers_content(tmp_path, monkeypatch):
    """bench_downstream's completion run, sets and trained runs carry a digest of the completer's settings and
    checkpoint contents: a copy of the bundled refiner names the same caches, a changed refiner other ones."""
    import shutil

    import bench_downstream as bd

    import pipelines.complete as pc

    bundled = bd.completer_id("onepass")
    assert bundled.startswith("onepass-") and bd.completer_id("diffusion").startswith("diffusion-")
    copy = tmp_path / "refine.pt"
    shutil.copyfile(pc.default_refine_checkpoint(), copy)
    monkeypatch.setattr(pc, "default_refine_checkpoint", lambda: str(copy))
    assert bd.completer_id("onepass") == bundled
    with open(copy, "ab") as f:
        f.write(b"\0")
    other = bd.completer_id("onepass")
    assert other != bundled and bd.set_file("fused", other) == f"fused-{other}"
    assert bd.completion_run_name(other) == f"down-{other}" and bd.set_file("scene", other) == "scene"
