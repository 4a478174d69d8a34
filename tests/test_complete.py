"""Completion: pre/post-processing, determinism, batching, store and file outputs, resampling, rerun, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from lidpm_data import geometry
from pipelines.complete import (
    CompleteConfig,
    postprocess,
    prepare_points,
    run_completion,
    start_cloud,
)

N_COND = 150  # tiny budgets keep each completion well under a second


@pytest.fixture(scope="module")
def small_store(tmp_path_factory, synth_world) -> Path:
    from lidpm_data.build_config import BuildConfig
    from pipelines.build import build

    path = tmp_path_factory.mktemp("complete") / "st.zarr"
    build(synth_world, path, config=BuildConfig(n_scan=N_COND, n_gt=1500, n_disc=100))
    return path


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, small_store) -> str:
    from lidpm_data.store import open_store
    from lidpm_model.training import TrainConfig, train

    st = open_store(small_store)
    samples = [(st.read_samples(*k)["scan"], st.read_samples(*k)["gt"]) for k in st.scan_keys()[:2]]
    res = train(TrainConfig(preset="tiny", max_steps=1, n_points=N_COND * 10, n_cond=N_COND), samples,
                tmp_path_factory.mktemp("run"))
    return str(res.checkpoint)


def _cfg(checkpoint, **kw) -> CompleteConfig:
    return CompleteConfig(checkpoint=checkpoint, **kw)


def test_start_cloud_and_condition():
    rng = np.random.default_rng(0)
    scan = np.c_[rng.uniform(-60, 60, (3000, 2)), rng.uniform(-2, 3, 3000)].astype(np.float32)
    cfg = CompleteConfig(checkpoint="unused")
    cond, start = prepare_points(scan, cfg, 500, np.random.default_rng(1))
    d = np.linalg.norm(cond, axis=1)
    assert cond.shape == (500, 3) and (d > 3.5).all() and (d < 50).all()
    assert start.shape == (5000, 3)
    np.testing.assert_array_equal(start[:500], start[4500:])  # ×10 duplication
    disc = np.abs(start[:500, 2] + 1.73) < 1e-6
    assert disc.any() and (np.linalg.norm(start[:500][disc, :2], axis=1) <= 3.5 + 1e-6).all()
    # FPS starts at index 0 of disc ∪ scan: the first start point is a disc point
    disc_pts = geometry.ground_disc(1000, 3.5, 1.73, np.random.default_rng(1))
    np.testing.assert_array_equal(start_cloud(scan[:100], disc_pts, 50, 2)[0], disc_pts[0])


def test_postprocess_window():
    cond = np.array([[10, 0, -1.0], [10, 0, 0.0], [10, 0, 1.0]], np.float32)  # mean 0, std 0.816, max 1
    pts = np.array([[5, 0, 0.5], [5, 0, 1.5], [5, 0, -1.7], [60, 0, 0], [5, 0, -1.6]], np.float32)
    out = postprocess(pts, cond, 50.0)
    np.testing.assert_array_equal(out, pts[[0, 4]])


def test_store_completion_deterministic_and_batch_independent(small_store, checkpoint, tmp_path):
    from lidpm_data.store import open_store

    r1 = run_completion(small_store, _cfg(checkpoint, seed=3, steps=6), run_name="a", scans={0, 1, 2})
    r2 = run_completion(small_store, _cfg(checkpoint, seed=3, steps=6, batch_size=2), run_name="b", scans={0, 1, 2})
    r3 = run_completion(small_store, _cfg(checkpoint, seed=4, steps=6), run_name="c", scans={0, 1, 2})
    st = open_store(small_store)
    assert st.run_keys("a") == [("00", 0), ("00", 1), ("00", 2)]
    for k in st.run_keys("a"):
        a, b, c = st.read_run("a", *k), st.read_run("b", *k), st.read_run("c", *k)
        np.testing.assert_allclose(a, b, atol=1e-4)  # batching does not change a scan's result
        assert a.shape != c.shape or not np.allclose(a, c)
        assert len(a) <= N_COND * 10 and (np.linalg.norm(a, axis=1) < 50).all()
    assert st.run_config("a")["seed"] == 3 and st.run_config("a")["n_cond"] == N_COND
    assert [c.key for c in r1.completions] == [c.key for c in r2.completions] == [c.key for c in r3.completions]


def test_file_completion_with_resampling_and_rerun(small_store, checkpoint, tmp_path):
    from lidpm_data import kitti
    from lidpm_data.sensors import get_sensor
    from lidpm_data.store import open_store

    raw, _ = open_store(small_store).read_raw("00", 1)
    src = tmp_path / "in"
    kitti.write_bin(src / "000001.bin", raw)
    np.save(src / "scan_b.npy", raw[:, :3])
    out = tmp_path / "out"
    rrd = tmp_path / "c.rrd"
    res = run_completion(src, _cfg(checkpoint, steps=5), out=out, resample=["32beam"], rerun=rrd)
    assert sorted(p.name for p in (out / "ply").iterdir()) == ["000001.ply", "scan_b.ply"]
    assert sorted(p.name for p in (out / "velodyne").iterdir()) == ["000001.bin", "scan_b.bin"]
    assert (out / "complete.json").is_file()
    tree = out / "resampled_hdl32e"
    seq = kitti.open_sequence(tree, "00")
    assert len(seq) == 2
    sensor = get_sensor("hdl32e")
    for i in range(2):
        pts = seq.read_scan(i)[:, :3]
        el = np.degrees(np.arctan2(pts[:, 2], np.linalg.norm(pts[:, :2], axis=1)))
        rows = np.unique(sensor.nearest_row(el))
        assert 0 < len(rows) <= 32
    assert res.resampled == {"hdl32e": str(tree)}

    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    timelines: set[str] = set()
    for chunk in RrdReader(str(rrd)).stream().to_chunks():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        timelines.update(chunk.timeline_names)
    base = "/world/ego/lidar/completion"
    assert rows[f"{base}/completed"] == 2 and rows[f"{base}/condition"] == 2 and rows[f"{base}/start"] == 2
    assert rows[f"{base}/diffusion"] == 2 * 5  # every step of both scans
    assert rows[f"{base}/resampled/hdl32e"] == 2
    assert {"scan", "diffusion_step"} <= timelines


def _cli(*args):
    from pipelines.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


def test_cli_errors(small_store, checkpoint, tmp_path):
    res = _cli("complete", small_store, "--checkpoint", checkpoint, "--resample", "nosuch")
    assert res.exit_code == 2 and "unknown sensor 'nosuch'" in res.output and "hdl32e" in res.output
    bad = tmp_path / "bad.pt"
    bad.write_bytes(Path(checkpoint).read_bytes()[:1000])
    res = _cli("complete", small_store, "--checkpoint", bad)
    assert res.exit_code == 2 and "bad.pt" in res.output
    res = _cli("complete", tmp_path / "missing.bin", "--checkpoint", checkpoint, "--out", tmp_path / "o")
    assert res.exit_code == 2 and "missing.bin" in res.output
    res = _cli("complete", small_store, "--checkpoint", checkpoint, "--scans", "99")
    assert res.exit_code == 2 and "no sampled scan" in res.output
    res = _cli("complete", small_store, "--checkpoint", checkpoint, "--run", "../up")
    assert res.exit_code == 2 and "run name '../up'" in res.output
    res = _cli("complete", small_store, "--checkpoint", checkpoint, "--sampler", "euler")
    assert res.exit_code == 2 and "--sampler" in res.output


def test_cli_store_run(small_store, checkpoint):
    res = _cli("complete", small_store, "--checkpoint", checkpoint, "--scans", "0", "--run", "cli", "--steps", "3")
    assert res.exit_code == 0, res.output
    assert "completed 1 scan(s)" in res.output
    from lidpm_data.store import open_store

    assert open_store(small_store).run_keys("cli") == [("00", 0)]


def test_dask_scheduler_gives_the_same_run(small_store, checkpoint):
    from lidpm_data.store import open_store

    run_completion(small_store, _cfg(checkpoint, seed=5, steps=4), run_name="sync", scans={0, 1})
    run_completion(small_store, _cfg(checkpoint, seed=5, steps=4), run_name="thr", scans={0, 1},
                   scheduler="threads", workers=2)
    st = open_store(small_store)
    assert st.run_keys("thr") == st.run_keys("sync") == [("00", 0), ("00", 1)]
    for k in st.run_keys("sync"):
        np.testing.assert_allclose(st.read_run("thr", *k), st.read_run("sync", *k), atol=1e-4)
