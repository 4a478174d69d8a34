"""Sweep distortion: per-point times, deskew against exact truth (``synth --sweep``), reskew as its inverse."""

from __future__ import annotations

import numpy as np
import pytest

from lidpm_data.drive.deskew import Sweep, deskew, reskew, scan_motion, sweep_times
from lidpm_data.formats import kitti


@pytest.fixture(scope="module")
def swept_world(tmp_path_factory):
    """A straight synthetic drive scanned like a real sensor: each column measured at its own time."""
    from lidpm_data.synth import SynthConfig, generate_world

    root = tmp_path_factory.mktemp("swept")
    cfg = SynthConfig(n_scans=10, seed=3, sweep=True, n_azimuth=1024, range_noise=0.0, drop_prob=0.0)
    return generate_world(root, cfg)


def _distance_to_mesh(points_world: np.ndarray, truth) -> np.ndarray:
    import open3d as o3d

    from lidpm_data.sensors.raycast import make_scene

    scene = make_scene(truth.vertices, truth.triangles)
    return scene.compute_distance(o3d.core.Tensor(points_world.astype(np.float32))).numpy()


def test_sweep_times_of_a_ring_ordered_scan_are_the_columns_times(swept_world):
    """The synthetic sweep measures column c at (c + 0.5) / W of the sweep; the file order gives it back."""
    pts = kitti.read_bin(swept_world / "sequences/00/velodyne/000002.bin")[:, :3]
    az = np.arctan2(pts[:, 1], pts[:, 0])
    col = np.clip(np.floor((np.pi - az) * 1024 / (2 * np.pi)), 0, 1023)
    expected = (col + 0.5) / 1024 - 0.5
    got = sweep_times(pts)
    assert np.abs(got - expected).max() < 2.5 / 1024  # within a couple of columns (the sweep moved the azimuths)
    np.testing.assert_allclose(sweep_times(pts, Sweep.kitti()), got, atol=2.5 / 1024)  # KITTI's own convention


def test_deskew_undoes_the_synthetic_sweep(swept_world):
    from lidpm_data.synth import load_truth

    seq = kitti.open_sequence(swept_world, "00")
    truth = load_truth(swept_world / "sequences/00")
    poses = seq.poses
    for i in (1, 2, 6, 7):  # straight, then within the left turn (it begins after scan 3)
        pts, lab = seq.read(i)
        static = (lab & 0xFFFF) < 252
        xyz = pts[static, :3].astype(np.float64)
        raw = _distance_to_mesh(xyz @ poses[i][:3, :3].T + poses[i][:3, 3], truth)
        full = deskew(pts[:, :3], scan_motion(poses, i))[static]  # times from the whole scan in file order
        fixed = _distance_to_mesh(full @ poses[i][:3, :3].T + poses[i][:3, 3], truth)
        assert np.percentile(raw, 95) > 0.1  # 1 m per scan: the distortion is real
        assert np.percentile(fixed, 95) < 0.02 and np.percentile(fixed, 95) < 0.1 * np.percentile(raw, 95)


def test_reskew_inverts_deskew():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(5000, 3)) * [20, 20, 2]
    motion = np.eye(4)
    c, s = np.cos(0.05), np.sin(0.05)
    motion[:2, :2] = [[c, -s], [s, c]]
    motion[:3, 3] = [1.2, 0.1, 0.02]
    sweep = Sweep(direction="cw", start_deg=180.0)
    ref = deskew(pts, motion, sweep=sweep)
    back = reskew(ref, motion, sweep, iterations=4)
    near_seam = np.abs(np.abs(np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))) - 180) < 3  # measured at either end
    far = np.linalg.norm(pts, axis=1) > 3.0  # nearer than the car moves in a sweep, the time is ambiguous
    ok = far & ~near_seam
    assert ok.mean() > 0.9
    np.testing.assert_allclose(back[ok], pts[ok], atol=1e-4)
    with pytest.raises(ValueError, match="resolved"):
        reskew(ref, motion, Sweep())


def test_a_still_sensor_is_not_moved():
    pts = np.random.default_rng(1).normal(size=(1000, 3)) * 10
    np.testing.assert_allclose(deskew(pts, np.eye(4), sweep=Sweep.kitti()), pts)
    np.testing.assert_allclose(scan_motion(np.eye(4)[None], 0), np.eye(4))


@pytest.mark.parametrize("seed", [3, 11])
def test_pair_reading_tells_swept_from_instantaneous_scans(tmp_path, seed):
    """Two scans a few apart, placed by their poses, agree better under the right reading: deskewed for a swept
    drive, as given for an instantaneous one (seeds 3 and 11: two streets)."""
    from lidpm_data.drive.deskew import pair_says_swept
    from lidpm_data.synth import SynthConfig, generate_world

    for sweep in (False, True):
        root = generate_world(tmp_path / f"w{int(sweep)}", SynthConfig(n_scans=6, seed=seed, sweep=sweep,
                                                                     n_azimuth=512))
        seq = kitti.open_sequence(root, "00")
        poses = seq.poses
        a, b = 1, 4
        said = pair_says_swept(seq.read_scan(a), seq.read_scan(b), poses[a], poses[b], scan_motion(poses, a),
                               scan_motion(poses, b))
        assert said is sweep, (seed, sweep)
    still = np.eye(4)
    assert pair_says_swept(seq.read_scan(a), seq.read_scan(a), still, still, still, still) is None  # no motion


@pytest.mark.slow
def test_deskew_auto_judges_an_undeclared_world_from_its_scans(tmp_path):
    """Without synth/config.json (as CARLA and other simulators write instantaneous scans) ``deskew: auto`` leaves
    an instantaneous world as it is and deskews a swept one, judged from the scans and poses alone."""
    import shutil

    from _readertools import build, synth_drive

    for sweep in (False, True):
        root = synth_drive(tmp_path / f"w{int(sweep)}", n_scans=7, seed=5, sweep=sweep)
        shutil.rmtree(root / "sequences/00/synth")  # no declaration: judged from the data
        st = build(root, tmp_path / f"s{int(sweep)}.zarr", config={"deskew": "auto"})
        assert st.map_record("00")["deskewed"] is sweep
        assert st.drive_info("00")["time_source"] == "none"
