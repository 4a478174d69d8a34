"""Completion: pre/post-processing, determinism, batching, store and file outputs, resampling, rerun, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _buildtools import copy_store
from typer.testing import CliRunner

from lidpm_data import geometry
from pipelines.complete import (
    CompleteConfig,
    postprocess,
    prepare_points,
    run_completion,
    start_cloud,
)

N_COND = 150  # tiny budgets keep each completion well under a second (conftest's completion_store)


@pytest.fixture(scope="module")
def small_store(tmp_path_factory, completion_store) -> Path:
    """This module's copy of the session's completion store (its tests write runs into it)."""
    return copy_store(completion_store, tmp_path_factory.mktemp("complete"))


@pytest.fixture(scope="module")
def checkpoint(tiny_diffusion) -> str:
    """The session's 1-step tiny diffusion model."""
    return tiny_diffusion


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


@pytest.mark.slow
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


@pytest.mark.slow
def test_file_completion_with_resampling_and_rerun(small_store, checkpoint, tmp_path):
    from lidpm_data.formats import kitti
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
    assert rows[f"{base}/fused/observed"] == 2 and rows[f"{base}/fused/added"] == 2
    assert rows[f"{base}/diffusion"] == 2 * 2  # the compact default: steps 0 and 4 (the last) of 5, both scans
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
    res = _cli("complete", small_store, "--checkpoint", checkpoint, "--solver", "euler")
    assert res.exit_code == 2 and "solver" in res.output and "unipc" in res.output
    res = _cli("complete", small_store, "--checkpoint", checkpoint, "--fast", "--steps", "4")
    assert res.exit_code == 2 and "--fast sets the solver and its steps" in res.output
    res = _cli("complete", small_store, "--checkpoint", checkpoint, "--keep", "some")
    assert res.exit_code == 2 and "--keep 'some'" in res.output
    res = _cli("complete", small_store, "--checkpoint", checkpoint, "--samples", "0")
    assert res.exit_code == 2 and "samples" in res.output


def test_cli_store_run(small_store, checkpoint):
    res = _cli("complete", small_store, "--checkpoint", checkpoint, "--scans", "0", "--run", "cli", "--steps", "3")
    assert res.exit_code == 0, res.output
    assert "completed 1 scan(s)" in res.output
    from lidpm_data.store import open_store

    assert open_store(small_store).run_keys("cli") == [("00", 0)]
    from pipelines.commands.complete import FAST

    res = _cli("complete", small_store, "--checkpoint", checkpoint, "--scans", "0", "--run", "fast", "--fast")
    assert res.exit_code == 0, res.output
    assert f"({FAST['solver']}, {FAST['steps']} steps" in res.output
    res = _cli("complete", small_store, "--checkpoint", checkpoint, "--scans", "0", "--run", "unipc", "--solver",
               "unipc", "--steps", "2")
    assert res.exit_code == 0 and "(unipc, 2 steps" in res.output, res.output


@pytest.mark.slow
def test_dask_scheduler_gives_the_same_run(small_store, checkpoint):
    from lidpm_data.store import open_store

    run_completion(small_store, _cfg(checkpoint, seed=5, steps=4), run_name="sync", scans={0, 1})
    run_completion(small_store, _cfg(checkpoint, seed=5, steps=4), run_name="thr", scans={0, 1},
                   scheduler="threads", workers=2)
    st = open_store(small_store)
    assert st.run_keys("thr") == st.run_keys("sync") == [("00", 0), ("00", 1)]
    for k in st.run_keys("sync"):
        np.testing.assert_allclose(st.read_run("thr", *k), st.read_run("sync", *k), atol=1e-4)


def test_cli_keep_confident_or_all_is_recorded_with_the_share_kept(small_store, checkpoint):
    """--keep all fuses every completed point the fusion's own tests pass; the default (confident, 2 samples)
    fuses a subset of them: the first sample is the same draw. The run's config and each fused record say
    which, with the share kept; added points carry the labelled map's votes, 0 where it is unsure."""
    from scipy.spatial import cKDTree

    from lidpm_data.drive.confidence import LabelConfig, vote_labels
    from lidpm_data.store import open_store
    from pipelines.scenes import StoreScenes

    shares = {}
    for keep in ("all", "confident"):
        res = _cli("complete", small_store, "--checkpoint", checkpoint, "--scans", "1", "--run", f"keep-{keep}",
                   "--steps", "3", "--keep", keep)
        assert res.exit_code == 0, res.output
        assert "kept " in res.output and f"--keep {keep}" in res.output
        st = open_store(small_store)
        conf = st.run_config(f"keep-{keep}")["confidence"]
        assert conf["keep"] == keep and conf["samples"] == 2
        arrays, attrs = st.read_fused(f"keep-{keep}", "00", 1)
        shares[keep] = (attrs["kept_share"], arrays, attrs)
    assert shares["all"][0] == 1.0 and shares["all"][2]["unconfident"] == 0
    share, arrays, attrs = shares["confident"]
    assert 0 < share < 1 and attrs["unconfident"] > 0
    assert attrs["added"] + attrs["unconfident"] == shares["all"][2]["added"]
    n = attrs["observed"]
    every = shares["all"][1]["points"][n:]
    added = arrays["points"][n:]
    assert cKDTree(every).query(added)[0].max() == 0.0  # a subset of what --keep all adds
    st = open_store(small_store)
    near, lab = StoreScenes(st).labelled_map("00", st.pose("00", 1), 60.0)
    np.testing.assert_array_equal(arrays["labels"][n:], vote_labels(added, near, lab, LabelConfig())[0])


def test_fused_scene_is_stored_with_the_run_and_resampled_by_default(small_store, checkpoint, tmp_path):
    from lidpm_data.drive.confidence import ConfidenceConfig
    from lidpm_data.drive.fusion import fuse
    from lidpm_data.formats import kitti
    from lidpm_data.store import open_store

    cfg = _cfg(checkpoint, steps=3, confidence=ConfidenceConfig(keep="all"))
    res = run_completion(small_store, cfg, run_name="fz", scans={2}, resample=["32beam"], out=tmp_path / "o")
    st = open_store(small_store)
    assert st.fused_keys("fz") == [("00", 2)]
    arrays, attrs = st.read_fused("fz", "00", 2)
    raw, lab = st.read_raw("00", 2)
    n = attrs["observed"]
    assert n == len(raw)  # every observed point, full density
    np.testing.assert_array_equal(arrays["points"][:n], raw[:, :3])
    np.testing.assert_array_equal(arrays["labels"][:n], lab)
    again = fuse(raw[:, :3], st.read_run("fz", "00", 2), cfg.fusion, labels=lab, intensity=raw[:, 3])
    np.testing.assert_array_equal(arrays["points"], again.xyz)  # the stored scene is the library's fusion
    assert attrs["added"] == int((~again.observed).sum()) > 0
    assert res.fused[0]["added"] == attrs["added"]
    # a store run also keeps the scan's sequence scene: its completed points are completion points no other
    # point explains and that no scan of the window saw through
    assert st.scene_keys("fz") == [("00", 2)]
    scene, sattrs = st.read_scene("fz", "00", 2)
    comp = st.read_run("fz", "00", 2)
    assert len(scene["completed"]) == sattrs["completed"] < len(comp)
    from scipy.spatial import cKDTree

    assert cKDTree(comp).query(scene["completed"])[0].max() == 0.0
    assert sattrs["observed"] == len(raw) and sattrs["map"] > 0
    # the default resampled tree comes from the scene: more returns than from the completion alone, and the
    # provenance of each point beside it
    scene_tree = kitti.open_sequence(res.resampled["hdl32e"], "00")
    assert (tmp_path / "o" / "resampled_hdl32e" / "sequences" / "00" / "source" / "000002.bin").is_file()
    run_completion(small_store, cfg.model_copy(update={"source": "completion"}), run_name="fz", scans={2},
                   resample=["32beam"], out=tmp_path / "o")
    comp_tree = kitti.open_sequence(tmp_path / "o" / "resampled_hdl32e_completion", "00")
    assert len(scene_tree.read_scan(0)) > len(comp_tree.read_scan(0))


def test_file_completion_writes_the_fused_scene_and_mount_offset_moves_the_sensor(small_store, checkpoint,
                                                                                  tmp_path):
    import json

    from lidpm_data.formats import kitti
    from lidpm_data.formats.pointio import read_cloud
    from lidpm_data.store import open_store

    raw, lab = open_store(small_store).read_raw("00", 1)
    src = tmp_path / "in"
    kitti.write_bin(src / "000001.bin", raw)
    outs = {}
    for name, offset in (("here", None), ("up", (0.0, 0.0, 0.5))):
        out = tmp_path / name
        run_completion(src, _cfg(checkpoint, steps=3, mount_offset=offset), out=out, resample=["32beam"])
        outs[name] = out
    fused = read_cloud(outs["here"] / "fused" / "000001.ply")
    side = json.loads((outs["here"] / "fused" / "000001.fused.json").read_text())
    np.testing.assert_array_equal(fused.xyz[:side["observed"]], raw[:, :3])
    assert side["observed"] == len(raw) and len(fused) == len(raw) + side["added"]
    meta = [json.loads((outs[k] / "resampled_hdl32e" / "sequences" / "00" / "resample.json").read_text())
            for k in ("here", "up")]
    assert meta[0]["new_sensor_origin_in_source_frame"] == [0.0, 0.0, 0.0]
    assert meta[1]["new_sensor_origin_in_source_frame"] == [0.0, 0.0, 0.5]
    here = kitti.open_sequence(outs["here"] / "resampled_hdl32e", "00").read_scan(0)[:, :3]
    up = kitti.open_sequence(outs["up"] / "resampled_hdl32e", "00").read_scan(0)[:, :3]
    # seen from 0.5 m higher the ground is 0.5 m further below the sensor
    ground = lambda p: np.median(p[(np.linalg.norm(p[:, :2], axis=1) < 15) & (p[:, 2] < -1.0), 2])  # noqa: E731
    assert ground(up) - ground(here) == pytest.approx(-0.5, abs=0.1)


def test_too_few_points_refused_with_one_line(checkpoint, tmp_path):
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(5, 20, (50, 2)), rng.uniform(-1, 1, 50), np.zeros(50)].astype(np.float32)
    from lidpm_data.formats import kitti

    kitti.write_bin(tmp_path / "few.bin", pts)
    res = _cli("complete", tmp_path / "few.bin", "--checkpoint", checkpoint, "--out", tmp_path / "o")
    assert res.exit_code == 2
    assert "few.bin" in res.output and "50 points" in res.output and "at least 1000" in res.output
    assert len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "o" / "ply").exists() or not any((tmp_path / "o" / "ply").iterdir())


def test_partial_azimuth_scan_is_completed_only_inside_its_sectors(small_store, checkpoint, tmp_path):
    from lidpm_data.formats import kitti
    from lidpm_data.store import open_store
    from pipelines.complete import azimuth_bins

    raw, _ = open_store(small_store).read_raw("00", 1)
    az = np.degrees(np.arctan2(raw[:, 1], raw[:, 0]))
    front = raw[np.abs(az) < 45]  # a 90-degree camera frustum
    kitti.write_bin(tmp_path / "in" / "000001.bin", front)
    res = run_completion(tmp_path / "in", _cfg(checkpoint, steps=3), out=tmp_path / "o")
    c = res.completions[0]
    assert c.coverage == pytest.approx(0.25, abs=0.01)
    bins = azimuth_bins(c.points)
    assert len(c.points) > 0 and np.isin(bins, np.r_[133:227]).all()  # 45 deg either side + 2 deg margin
    out = _cli("complete", tmp_path / "in", "--checkpoint", checkpoint, "--out", tmp_path / "o2", "--steps", "2")
    assert out.exit_code == 0 and "covers 25 % of the azimuth" in out.output


def _measured_hdl32e(path: Path, share: float = 0.6) -> Path:
    """A sensor file: the HDL-32E with a measured ray drop of ``share`` on every ring, range and incidence."""
    import yaml

    from lidpm_data.sensors import get_sensor
    from lidpm_data.sensors.raydrop import RayDropModel, with_ray_drop

    base = get_sensor("hdl32e")
    model = RayDropModel(drop=((share,) * 9,) * base.n_beams, incidence_factor=(1.0,) * 6, rays=1000,
                         drops=int(1000 * share), scans=1, source="test")
    path.write_text(yaml.safe_dump(with_ray_drop(base.model_copy(update={"name": "hdl32e-measured"}), model)
                                   .model_dump(mode="json")))
    return path


def test_resample_of_a_measured_sensor_applies_its_ray_drop(small_store, checkpoint, tmp_path):
    """``--resample MEASURED`` drops rays by the sensor's measured ray drop by default (seeded, recorded in the
    tree's resample.json); ``ray_drop=0`` turns it off; 'measured' for a sensor without one fails before any
    work, as does a bad --ray-drop on the command line."""
    import json

    from lidpm_data.errors import DataError
    from lidpm_data.formats import kitti
    from lidpm_data.store import open_store

    raw, _ = open_store(small_store).read_raw("00", 1)
    src = tmp_path / "in"
    kitti.write_bin(src / "000001.bin", raw)
    sensor = _measured_hdl32e(tmp_path / "m.yaml")
    counts, metas = {}, {}
    for name, drop in (("default", None), ("again", None), ("none", 0.0)):
        out = tmp_path / name
        run_completion(src, _cfg(checkpoint, steps=2, ray_drop=drop), out=out, resample=[str(sensor)])
        tree = out / "resampled_hdl32e-measured"
        counts[name] = kitti.open_sequence(tree, "00").read_scan(0)
        metas[name] = json.loads((tree / "sequences" / "00" / "resample.json").read_text())
        assert json.loads((out / "complete.json").read_text())["ray_drop"] == drop
    assert metas["default"]["ray_drop"]["kind"] == "measured" and metas["default"]["ray_drop"]["seed"] == 0
    assert metas["default"]["ray_drop"]["model"]["drop"][0][0] == 0.6
    assert metas["none"]["ray_drop"]["kind"] == "uniform" and metas["none"]["ray_drop"]["probability"] == 0.0
    np.testing.assert_array_equal(counts["default"], counts["again"])  # seeded
    kept = len(counts["default"]) / len(counts["none"])
    assert 0.3 < kept < 0.5  # 60 % of the rays dropped
    with pytest.raises(DataError, match="no measured ray drop"):
        run_completion(src, _cfg(checkpoint, steps=2, ray_drop="measured"), out=tmp_path / "x", resample=["32beam"])
    assert not (tmp_path / "x").exists()
    res = _cli("complete", str(src), "--checkpoint", checkpoint, "--out", str(tmp_path / "y"), "--resample",
               str(sensor), "--ray-drop", "1.5")
    assert res.exit_code == 2 and "--ray-drop" in res.output
