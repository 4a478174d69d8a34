"""``lidpm-data build``: the map, crops and samples on small synthetic worlds, equal stores on every
scheduler, resuming after SIGKILL, idempotence, --force, bad scans, the rerun recording."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from _buildtools import SMALL, assert_same_store, store_arrays, tiny_world
from typer.testing import CliRunner

from lidpm_data import geometry as G
from lidpm_data.formats import kitti
from lidpm_data.formats.labels import MOVING_CLASSES, static_mask
from lidpm_data.store import open_store
from lidpm_data.store.build_config import BuildConfig
from pipelines import build as B
from pipelines import runner as R
from pipelines.cli import app

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args: str, env: dict | None = None):
    return CliRunner().invoke(app, list(args), env={"COLUMNS": "160", **(env or {})})


@pytest.fixture(scope="module")
def synth_store(tmp_path_factory):
    """A small synthetic world (moving cars and pedestrians) and its store."""
    from lidpm_data.synth import SynthConfig, generate_world

    root = tmp_path_factory.mktemp("synth")
    generate_world(root, SynthConfig(sequences=["00"], n_scans=12, seed=0, n_azimuth=384))
    store = tmp_path_factory.mktemp("synth_store") / "s.zarr"
    B.build(root, store, config=BuildConfig(**SMALL), scheduler="threads")
    return root, store


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tiny_world(tmp_path_factory.mktemp("tiny"), n_scans=6)
    store = tmp_path_factory.mktemp("tiny_store") / "ref.zarr"
    B.build(root, store, config=BuildConfig(**SMALL), scheduler="synchronous")
    return root, store


def _world_static(root: Path, seq: str = "00") -> tuple[list[np.ndarray], list[np.ndarray]]:
    s = kitti.open_sequence(root, seq)
    pts, labs = [], []
    for i in range(len(s)):
        p, lab = s.read(i)
        keep = static_mask(lab & 0xFFFF) & G.range_mask(p, 3.5)
        pts.append(G.to_world(p[keep], s.poses[i]))
        labs.append((lab & 0xFFFF)[keep])
    return pts, labs


def _in_box(points: np.ndarray, center, half, yaw, shrink: float = 0.1) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.asarray(points, np.float64) - center
    local = np.c_[c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]]
    return np.all(np.abs(local) < np.asarray(half) - shrink, axis=1)


# ----------------------------------------------------------------------------- the map
@pytest.mark.parametrize("which", ["tiny", "synth_store"])
def test_map_is_a_deduplicated_subset_of_the_static_input(which, request):
    root, store = request.getfixturevalue(which)
    st = open_store(store)
    pts, labels = st.read_map("00")
    world, wlab = _world_static(root)
    world, wlab = np.concatenate(world), np.concatenate(wlab)
    keys = G.voxel_keys(pts, 0.1)
    assert len(np.unique(keys)) == len(pts)  # at most one point per 0.1 m voxel
    # every map point is an input point (exactly, with its label), and every input voxel is in the map
    rows = {p.tobytes(): k for k, p in enumerate(world)}
    idx = np.array([rows.get(p.tobytes(), -1) for p in pts])
    assert (idx >= 0).all()
    np.testing.assert_array_equal(labels, wlab[idx])
    assert set(np.unique(G.voxel_keys(world, 0.1)).tolist()) == set(keys.tolist())
    # the kept point of a voxel is its first in scan order
    first = G.first_per_voxel(G.voxel_keys(world, 0.1))
    assert set(map(bytes, world[first])) == set(map(bytes, pts))
    assert not np.isin(labels, list(MOVING_CLASSES) + [0, 1]).any()


@pytest.mark.slow
def test_no_moving_object_in_the_map_or_any_ground_truth(synth_store):
    from lidpm_data.synth import load_truth

    root, store = synth_store
    st = open_store(store)
    truth = load_truth(root / "sequences" / "00")
    map_pts, map_lab = st.read_map("00")
    assert not np.isin(map_lab, MOVING_CLASSES).any()
    seen_moving = 0
    for i in range(st.n_scans("00")):
        boxes = truth.moving_boxes(i)
        pose = st.pose("00", i)
        gt_world = G.to_world(st.read_gt("00", i), pose)
        raw, raw_lab = st.read_raw("00", i)
        raw_world = G.to_world(raw, pose)
        for label, center, half, yaw in boxes:
            assert not _in_box(map_pts, center, half, yaw).any()
            assert not _in_box(gt_world, center, half, yaw).any()
            inside = _in_box(raw_world, center, half, yaw)
            seen_moving += int(inside.sum())
            assert ((raw_lab[inside] & 0xFFFF) == label).all()
    assert seen_moving > 100  # the scans do see moving objects, so the checks above are not vacuous


# ----------------------------------------------------------------------------- crops and samples
@pytest.mark.parametrize("which", ["tiny", "synth_store"])
def test_crop_bounds_viewpoint_mask_and_samples(which, request):
    root, store = request.getfixturevalue(which)
    st = open_store(store)
    cfg = st.build_config
    map_pts, _ = st.read_map("00")
    for i in range(st.n_scans("00")):
        pose = st.pose("00", i)
        raw, _ = st.read_raw("00", i)
        inp, gt = st.read_input("00", i), st.read_gt("00", i)
        d = G.ranges(inp)
        assert (d > 3.5).all() and (d < 50).all() and (inp[:, 2] > -4).all()
        expect_in = raw[G.range_mask(raw, 3.5, 50) & G.z_mask(raw, -4)][:, :3]
        np.testing.assert_array_equal(inp, expect_in)
        # brute force over the whole map: same points, so the column index misses nothing
        near = G.within(map_pts, pose[:3, 3], 50.0)
        local = G.to_lidar(map_pts[near], pose)
        local = local[local[:, 2] > -4]
        local = local[G.viewpoint_mask(inp, local, 10.0)]
        np.testing.assert_array_equal(gt, local)
        assert (G.ranges(gt) < 50 + 1e-3).all() and (gt[:, 2] > -4).all()
        s = st.read_samples("00", i)
        assert s["scan"].shape == (cfg.n_scan, 3) and s["gt"].shape == (cfg.n_gt, 3)
        assert set(map(bytes, s["scan"])) <= set(map(bytes, inp))
        assert set(map(bytes, s["gt"])) <= set(map(bytes, gt))
        if len(inp) >= cfg.n_scan:
            np.testing.assert_array_equal(s["scan"], G.fps_sample(inp, cfg.n_scan, cfg.fps_method))
        r = np.hypot(s["disc"][:, 0], s["disc"][:, 1])
        assert (r <= 3.5 + 1e-5).all() and np.allclose(s["disc"][:, 2], -1.73)


def test_samples_are_seeded_per_scan(tiny):
    st = open_store(tiny[1])
    a, b = st.read_samples("00", 1), st.read_samples("00", 2)
    assert not np.array_equal(a["disc"], b["disc"])
    c = B.sample_scan(st.read_input("00", 1), st.read_gt("00", 1), "00", 1, st.build_config)
    for k in a:
        np.testing.assert_array_equal(a[k], c[k])


# ----------------------------------------------------------------------------- schedulers
@pytest.mark.slow
def test_equal_stores_on_every_scheduler(tiny, tmp_path, monkeypatch):
    from distributed import LocalCluster

    root, ref = tiny
    cfg = BuildConfig(**SMALL, map_chunk_scans=2)  # a deeper reduction tree; the map must not change
    monkeypatch.setattr(R, "AUTO_PROCESSES_MIN", 2)  # auto: crop + sample of this small world in processes
    for sched in ("threads", "processes", "auto"):
        out = tmp_path / f"{sched}.zarr"
        B.build(root, out, config=cfg, scheduler=sched, workers=2)
        assert store_arrays(out).keys() == store_arrays(ref).keys()
        _same_except_chunking(ref, out)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        out = tmp_path / "cluster.zarr"
        B.build(root, out, config=cfg, scheduler=cluster.scheduler_address)
        _same_except_chunking(ref, out)


def _same_except_chunking(ref: Path, out: Path) -> None:
    xa, xb = store_arrays(ref), store_arrays(out)
    assert sorted(xa) == sorted(xb)
    for k in xa:
        np.testing.assert_array_equal(xa[k], xb[k], err_msg=k)


# ----------------------------------------------------------------------------- resumable, idempotent, --force
def _write_cfg(path: Path, **extra) -> Path:
    path.write_text(yaml.safe_dump({**SMALL, **extra}))
    return path


@pytest.mark.slow
@pytest.mark.parametrize("kill_at", ["crop", "sample"])
def test_sigkill_then_resume_equals_uninterrupted(tmp_path, kill_at, kill_world):
    root, cfg, ref = kill_world  # 16 scans, the SMALL budgets, a clean build (shared with the fault suite)
    out = tmp_path / "killed.zarr"
    cmd = [sys.executable, "-m", "pipelines", "build", str(root), str(out), "--scheduler", "synchronous",
           "-c", str(cfg)]
    env = {**os.environ, "LIDPM_RECORD_FLUSH_SECONDS": "0"}  # records written as each scan finishes
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    marker = out / "sequences/00/records" / kill_at / "zarr.json"
    t0 = time.time()
    while proc.poll() is None and time.time() - t0 < 120:
        if marker.is_file() and '"000002"' in marker.read_text():
            os.kill(proc.pid, signal.SIGKILL)
            break
        time.sleep(0.005)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()
    st = open_store(out)
    done = st.scan_keys(kill_at)
    assert 0 < len(done) < 16  # killed in the middle of the stage
    for s, i in done:  # whatever is visible as done is complete and correct
        if kill_at == "sample":
            a, b = st.read_samples(s, i), open_store(ref).read_samples(s, i)
            for k in a:
                np.testing.assert_array_equal(a[k], b[k])
        else:
            np.testing.assert_array_equal(st.read_gt(s, i), open_store(ref).read_gt(s, i))
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env={**os.environ, "COLUMNS": "160"})
    assert res.returncode == 0, res.stderr
    assert_same_store(ref, out)
    if kill_at == "sample":
        again = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env={**os.environ, "COLUMNS": "160"})
        assert again.returncode == 0 and "nothing to do" in again.stdout


def test_idempotent_and_force(tiny, tmp_path):
    import shutil

    root, ref = tiny
    out = tmp_path / "s.zarr"
    shutil.copytree(ref, out)
    res = _cli("build", str(root), str(out))
    assert res.exit_code == 0, res.output
    assert "nothing to do" in res.output
    res = B.build(root, out, force=["crop"])
    assert {r.stage: r.computed for r in res.reports} == {"raw": 0, "map": 0, "crop": 6, "sample": 6}
    res = B.build(root, out, force=["aggregate"])
    assert {r.stage: r.computed for r in res.reports} == {"raw": 0, "map": 1, "crop": 6, "sample": 6}
    assert_same_store(ref, out)
    res = _cli("build", str(root), str(out), "--force", "nonsense")
    assert res.exit_code == 2 and "unknown stage" in res.output


def test_build_without_dataset_uses_the_cached_synthetic_world(tmp_path, monkeypatch):
    monkeypatch.setattr(B, "DEMO_SYNTH", {"sequences": ["00"], "n_scans": 3, "seed": 0, "n_azimuth": 128})
    cache = tmp_path / "cache"
    cfg = _write_cfg(tmp_path / "b.yaml")
    res = _cli("build", str(tmp_path / "demo.zarr"), "-c", str(cfg), env={"LIDPM_CACHE": str(cache)})
    assert res.exit_code == 0, res.output
    worlds = list(cache.glob("synth-v1-*"))
    assert len(worlds) == 1 and (worlds[0] / "sequences/00/velodyne/000002.bin").is_file()
    stamp = (worlds[0] / "synth-config.json").stat().st_mtime_ns
    res = _cli("build", str(tmp_path / "demo2.zarr"), "-c", str(cfg), env={"LIDPM_CACHE": str(cache)})
    assert res.exit_code == 0, res.output
    assert (worlds[0] / "synth-config.json").stat().st_mtime_ns == stamp  # generated once, reused
    assert open_store(tmp_path / "demo2.zarr").scan_keys() == [("00", 0), ("00", 1), ("00", 2)]


# ----------------------------------------------------------------------------- bad scans
def _corrupt(root: Path, kind: str) -> Path:
    seq = root / "sequences" / "00"
    if kind == "truncated":
        p = seq / "velodyne" / "000003.bin"
        p.write_bytes(p.read_bytes()[:-6])
    elif kind == "labels":
        p = seq / "labels" / "000003.label"
        p.write_bytes(p.read_bytes()[:-8])
    else:
        p = seq / "velodyne" / "000003.bin"
        a = np.fromfile(p, np.float32).reshape(-1, 4)
        a[5, 1] = np.nan
        a.tofile(p)
    return p


@pytest.mark.parametrize("kind, message", [("truncated", "not a multiple of 16"), ("labels", "labels for"),
                                           ("nan", "NaN/Inf")])
def test_bad_scan_exits_2_or_is_recorded_with_skip_bad(tmp_path, kind, message):
    root = tiny_world(tmp_path / "data", n_scans=5)
    bad_file = _corrupt(root, kind)
    cfg = _write_cfg(tmp_path / "b.yaml")
    store = tmp_path / "s.zarr"
    res = _cli("build", str(root), str(store), "-c", str(cfg), "--scheduler", "synchronous")
    assert res.exit_code == 2
    assert str(bad_file) in res.output and message in res.output
    st = open_store(store)
    assert ("00", 3) not in st.scan_keys("raw") and len(st.scan_keys("raw")) == 4  # others kept, bad not done
    assert st.scan_keys("sample") == []
    res = _cli("build", str(root), str(store), "-c", str(cfg), "--skip-bad")
    assert res.exit_code == 0, res.output
    st = open_store(store)
    assert st.bad("00", 3)["path"] == str(bad_file) and message in st.bad("00", 3)["problem"]
    assert st.scan_keys("sample") == [("00", i) for i in (0, 1, 2, 4)]
    assert "bad" in _cli("info", str(store)).output
    assert "nothing to do" in _cli("build", str(root), str(store), "-c", str(cfg), "--skip-bad").output


# ----------------------------------------------------------------------------- rerun
def test_rerun_recording_entities_and_counts(tiny, tmp_path):
    from rerun.chunk import RrdReader

    root, ref = tiny
    import shutil

    out = tmp_path / "s.zarr"
    shutil.copytree(ref, out)
    rrd = tmp_path / "build.rrd"
    res = _cli("build", str(root), str(out), "--rerun", str(rrd))
    assert res.exit_code == 0, res.output
    rows: dict[str, int] = {}
    static: dict[str, bool] = {}
    positions: dict[str, list[int]] = {}
    for chunk in RrdReader(str(rrd)).stream().to_chunks():
        path = str(chunk.entity_path)
        rows[path] = rows.get(path, 0) + chunk.num_rows
        static[path] = chunk.is_static
        if not chunk.is_static:
            assert "scan" in chunk.timeline_names
        batch = chunk.to_record_batch()
        if "Points3D:positions" in batch.schema.names:
            col = batch.column("Points3D:positions")
            positions.setdefault(path, []).extend(len(col[r].values) for r in range(chunk.num_rows))
    st = open_store(out)
    n = st.n_scans("00")
    for path in ("/world/ego", "/world/ego/lidar/raw", "/world/ego/lidar/input", "/world/ego/lidar/gt",
                 "/world/ego/lidar/sample/scan", "/world/ego/lidar/sample/gt", "/world/ego/lidar/sample/disc"):
        assert rows.get(path) == n, path
        assert not static[path]
    assert static["/world/map/00"] and static["/world/trajectory/00"] and static["/world"]
    assert positions["/world/map/00"] == [len(st.read_map("00")[0])]
    assert positions["/world/ego/lidar/sample/scan"] == [SMALL["n_scan"]] * n
    assert positions["/world/ego/lidar/gt"] == [len(st.read_gt("00", i)) for i in range(n)]
