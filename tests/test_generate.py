"""``lidpm-data generate``: layout start clouds, γ = 0 generation, its outputs and its refusals.

The generation runs use the bundled tiny model with few points and steps (2K start points, 2-3 DPM-Solver
steps): the properties tested do not depend on the sample's quality.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from lidpm_data.errors import DataError
from lidpm_data.formats import kitti
from lidpm_data.synth.layouts import (
    BUILDING,
    CAR,
    PARKING,
    POLE,
    ROAD,
    SIDEWALK,
    LayoutConfig,
    layout_points,
    layout_start_cloud,
    named_layout,
    read_layout_file,
)
from pipelines.cli import app

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CFG = LayoutConfig()
DENSITY = 2.0  # samples per m²: ~16K points per layout, enough to find every surface


def run(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def points_of(layout, seed: int = 0, cfg: LayoutConfig = CFG):
    return layout_points(layout, cfg, DENSITY, np.random.default_rng(seed))


def in_box(xyz, x0, x1, y0, y1):
    return (xyz[:, 0] >= x0) & (xyz[:, 0] <= x1) & (xyz[:, 1] >= y0) & (xyz[:, 1] <= y1)


# ----------------------------------------------------------------------------- layouts
def test_straight_layout_puts_each_surface_where_the_cross_section_says():
    xyz, lab = points_of(named_layout("straight"))
    d = np.abs(xyz[:, 1] - CFG.lane_offset)  # distance to the road's centre line (y = 1.75)
    assert np.linalg.norm(xyz, axis=1).max() < CFG.max_range
    road = lab == ROAD
    assert road.sum() > 1000
    assert (d[road] <= 0.5 * CFG.road_width + 1e-5).all() and np.allclose(xyz[road, 2], CFG.ground_z)
    ground_band = (d < 0.5 * CFG.road_width - 0.01) & (np.abs(xyz[:, 2] - CFG.ground_z) < 1e-5)
    assert (lab[ground_band] == ROAD).all()  # nothing else lies flat on the road
    park = lab == PARKING
    assert park.any() and ((d[park] > 0.5 * CFG.road_width) & (d[park] <= CFG.kerb + 1e-5)).all()
    walk = (lab == SIDEWALK) & (d > CFG.kerb + 0.01)
    assert walk.any() and np.allclose(xyz[walk, 2], CFG.z_walk) and (d[walk] <= CFG.frontage + 1e-5).all()
    facade = lab == BUILDING
    assert facade.sum() > 500
    assert (d[facade] >= CFG.frontage + CFG.setback[0] - 1e-3).all()
    assert (d[facade] <= CFG.frontage + CFG.setback[1] + 1e-3).all()
    assert xyz[facade, 2].max() > CFG.z_walk + CFG.seen_height[0] and (xyz[facade, 2] >= CFG.z_walk - 1e-5).all()
    assert xyz[facade, 2].max() <= CFG.z_walk + CFG.seen_height[1]  # no higher than a lidar sees
    cars = lab == CAR
    assert cars.any() and (d[cars] > 0.5 * CFG.road_width - 0.05).all() and (d[cars] < CFG.kerb + 0.05).all()
    poles = lab == POLE
    assert poles.any() and np.allclose(d[poles], CFG.kerb + 0.35, atol=0.1)
    assert (points_of(named_layout("straight"), cfg=CFG.model_copy(update={"cars": False, "poles": False}))[1]
            != CAR).all()


def test_a_turn_puts_road_where_a_straight_does_not_and_the_crossing_adds_a_cross_street():
    straight = points_of(named_layout("straight"))
    turn = points_of(named_layout("turn"))
    crossing = points_of(named_layout("crossing"))

    def road_in(cloud, *box):
        xyz, lab = cloud
        return int((in_box(xyz, *box) & (lab == ROAD)).sum())

    ahead_left = (25.0, 35.0, 20.0, 40.0)  # the turn's road continues toward +y around x = 30
    straight_ahead = (38.0, 48.0, 0.0, 3.5)
    cross_street = (-2.0, 2.0, -40.0, -15.0)
    assert road_in(turn, *ahead_left) > 50 and road_in(straight, *ahead_left) == 0
    assert road_in(straight, *straight_ahead) > 20 and road_in(turn, *straight_ahead) == 0
    assert road_in(crossing, *cross_street) > 50 and road_in(straight, *cross_street) == 0
    # the turn's road follows its arc: every road point is within half the width of the centre line
    r, x0, c = CFG.turn_radius, CFG.turn_start, CFG.lane_offset
    xyz, lab = turn
    p = xyz[lab == ROAD]
    on_arc = (p[:, 0] > x0) & (p[:, 1] < c + r)
    dist = np.abs(np.hypot(p[on_arc, 0] - x0, p[on_arc, 1] - (c + r)) - r)
    assert dist.max() <= 0.5 * CFG.road_width + 0.01
    # a façade never stands in the cross street's corridor
    xyz, lab = crossing
    f = xyz[lab == BUILDING]
    assert (np.minimum(np.abs(f[:, 1] - c), np.abs(f[:, 0])) >= CFG.frontage - 0.1).all()


def test_start_cloud_counts_duplication_and_seed():
    lay = named_layout("crossing")
    start, labels = layout_start_cloud(lay, CFG, 300, 10, np.random.default_rng(5), density=DENSITY)
    assert start.shape == (3000, 3) and start.dtype == np.float32 and labels.shape == (300,)
    assert np.array_equal(start, np.tile(start[:300], (10, 1)))  # 10x duplicated like a scan
    assert len(np.unique(start[:300], axis=0)) == 300
    assert (np.linalg.norm(start, axis=1) < CFG.max_range).all()
    assert (labels == ROAD).sum() > 10 and (labels == BUILDING).sum() > 10
    again, lab2 = layout_start_cloud(lay, CFG, 300, 10, np.random.default_rng(5), density=DENSITY)
    assert again.tobytes() == start.tobytes() and np.array_equal(lab2, labels)
    other, _ = layout_start_cloud(lay, CFG, 300, 10, np.random.default_rng(6), density=DENSITY)
    assert not np.array_equal(other, start)
    # the farthest-point sample spreads over the whole disc, not only the dense near field
    assert np.linalg.norm(start[:300, :2], axis=1).max() > 40


def test_polyline_file_matches_the_named_layout(tmp_path):
    f = tmp_path / "road.txt"
    f.write_text("# the straight road, as a file\n-65, 1.75\n65 1.75   # two vertices\n")
    lay = read_layout_file(f)
    assert lay.name == "road.txt" and len(lay.roads) == 1
    a, la = points_of(lay, seed=3)
    b, lb = points_of(named_layout("straight"), seed=3)
    assert a.tobytes() == b.tobytes() and np.array_equal(la, lb)
    f.write_text("-65 1.75\n65 1.75\n\n\n0 -65\n0 65\n")  # two roads: the crossing
    lay = read_layout_file(f)
    assert len(lay.roads) == 2
    assert points_of(lay)[0].tobytes() == points_of(named_layout("crossing"))[0].tobytes()


@pytest.mark.parametrize("text, problem", [
    ("0 0\nten 5\n", "line 2: expected two numbers"),
    ("0 0 0\n5 5 5\n", "line 1: expected two numbers"),
    ("0 0\n\n5 5\n6 6\n", "line 1: a road needs at least two vertices"),
    ("0 0\n0 0\n", "line 2: repeats the previous vertex"),
    ("0 0\nnan 4\n", "line 2: non-finite"),
    ("# only a comment\n\n", "no road"),
    ("200 0\n300 0\n", "no road comes within 50 m of the sensor"),
])
def test_bad_polyline_files_are_refused_in_one_line(tmp_path, text, problem):
    f = tmp_path / "bad.txt"
    f.write_text(text)
    with pytest.raises(DataError) as info:
        read_layout_file(f)
    assert problem in str(info.value) and str(f) in str(info.value)
    assert len(str(info.value).splitlines()) == 1


def test_cli_refuses_a_bad_layout_file_and_writes_nothing(tmp_path):
    (tmp_path / "bin.txt").write_bytes(b"\xff\xfe\x00\x01")
    for bad, problem in (("bin.txt", "not a text file"), ("missing.txt", "no such layout file")):
        out = tmp_path / f"out_{bad}"
        res = run("generate", "--layout", tmp_path / bad, "--out", out)
        assert res.exit_code == 2, res.output
        assert problem in res.output and bad in res.output
        assert len(res.output.strip().splitlines()) == 1
        assert not out.exists()


# ----------------------------------------------------------------------------- the model
def test_t0_1000_is_refused_for_a_model_trained_on_t_below_300(tmp_path):
    out = tmp_path / "g"
    res = run("generate", "--layout", "straight", "--out", out, "--t0", 1000)
    assert res.exit_code == 2, res.output
    line = res.output.strip()
    assert len(line.splitlines()) == 1
    assert "t0 = 1000" in line and "t < 300 only" in line and "t-max 300" in line and "tiny_synthetic.pt" in line
    assert not out.exists()


def small_config(layout="straight", **kw):
    from pipelines.complete import default_checkpoint
    from pipelines.generate import GenerateConfig

    return GenerateConfig(**{"layout": layout, "checkpoint": default_checkpoint(), "points": 2000, "steps": 3,
                             **kw})


def test_gamma_zero_runs_only_the_unconditional_branch_once_per_step(tmp_path, monkeypatch):
    from lidpm_model.samplers import dpm_solver_timesteps
    from pipelines.generate import generation_model, resolve_config, run_generation

    cfg = resolve_config(small_config())
    net = generation_model(cfg).net
    calls, encoded = [], []
    forward, encode = net.model.forward, net.partial_enc.forward

    def counting_forward(x, field, cond, t):
        calls.append((int(t.shape[0]), int(t[0]), int(cond.batch_size)))
        return forward(x, field, cond, t)

    def counting_encode(points):
        encoded.append(points.detach().clone() if hasattr(points, "detach") else points)
        return encode(points)

    def no_pair(*a, **k):
        raise AssertionError("γ = 0 must not run the conditional pass")

    monkeypatch.setattr(net.model, "forward", counting_forward)
    monkeypatch.setattr(net.partial_enc, "forward", counting_encode)
    monkeypatch.setattr(net, "predict_eps_pair", no_pair)
    res = run_generation(cfg, tmp_path / "g", scheduler="synchronous")
    assert len(res.scenes) == 1
    assert [c[0] for c in calls] == [1, 1, 1]  # three steps, one network pass each, one sample (no doubled batch)
    assert [c[1] for c in calls] == dpm_solver_timesteps(300, 3)  # the solver's steps from t0 = 300
    assert all(c[2] == 1 for c in calls)
    assert len(encoded) == 1 and tuple(encoded[0].shape) == (1, 1, 3) and not encoded[0].any()  # the null condition


def test_outputs_resampled_tree_recording_and_byte_identical_scenes(tmp_path):
    from lidpm_data.sensors import get_sensor
    from pipelines.complete import default_refine_checkpoint
    from pipelines.generate import GenerateConfig, run_generation

    refine = default_refine_checkpoint()
    a = tmp_path / "a"
    res = run_generation(small_config("turn", scenes=2, steps=2, refine=refine, resample=["hdl32e"]), a,
                         scheduler="synchronous", rerun=tmp_path / "g.rrd")
    assert [s.index for s in res.scenes] == [0, 1]
    for name in ("000000", "000001"):
        for folder in ("ply", "diffusion", "start"):
            assert (a / folder / f"{name}.ply").is_file()
    seq = kitti.open_sequence(a, "00")
    assert seq.scan_ids == ["000000", "000001"]
    assert np.allclose(seq.poses, np.eye(4)) and np.allclose(kitti.read_calib(a / "sequences/00/calib.txt")["Tr"],
                                                              np.eye(4))
    s0 = res.scenes[0]
    assert np.array_equal(seq.read_scan(0)[:, :3], s0.points)
    assert len(s0.start) == 200 and len(s0.diffusion) <= 2000 and len(s0.points) > 3 * len(s0.diffusion)
    # the config beside the outputs
    doc = json.loads((a / "generate.json").read_text())
    assert doc["kind"] == "lidpm-generation" and doc["guidance"] == 0.0 and doc["points"] == 2000
    assert doc["model"]["t_max"] == 300 and [s["index"] for s in doc["scenes_written"]] == [0, 1]
    GenerateConfig(**{k: doc[k] for k in GenerateConfig.model_fields})  # it validates as the run's config
    # the resampled tree: every scene resimulated with the HDL-32E, each point on one of its beams
    root = Path(res.resampled["hdl32e"])
    assert root == a / "resampled_hdl32e"
    rs = kitti.open_sequence(root, "00")
    assert rs.scan_ids == ["000000", "000001"]
    sensor = get_sensor("hdl32e")
    for i in range(2):
        pts = rs.read_scan(i)[:, :3] - np.asarray(sensor.mount_offset)
        assert len(pts) > 500
        elev = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
        beams = np.asarray(sensor.elevation_deg)
        assert np.abs(elev[:, None] - beams[None]).min(axis=1).max() < 0.05
    assert (tmp_path / "g.rrd").stat().st_size > 0
    # a finished tree holds the dataset and its record, no writer lock (neither the run's nor its resampled tree's)
    assert not list(a.rglob(".lidpm-writer.lock")), list(a.rglob(".lidpm-writer.lock"))
    # the same scene from another run: alone (--first), in another count, byte for byte
    b = tmp_path / "b"
    run_generation(small_config("turn", scenes=1, first=1, steps=2, refine=refine), b, scheduler="synchronous")
    c = tmp_path / "c"
    run_generation(small_config("turn", scenes=1, steps=2, refine=refine), c, scheduler="synchronous")
    for run_dir, name in ((b, "000001"), (c, "000000")):
        for rel in (f"ply/{name}.ply", f"diffusion/{name}.ply", f"start/{name}.ply",
                    f"sequences/00/velodyne/{name}.bin"):
            assert (run_dir / rel).read_bytes() == (a / rel).read_bytes(), rel
    assert (a / "ply/000000.ply").read_bytes() != (a / "ply/000001.ply").read_bytes()
    assert len(kitti.read_poses(b / "sequences/00/poses.txt")) == 2  # poses[int(stem)] for scene 1


def test_record_generation_logs_every_part(tmp_path):
    from pipelines.generate import Scene
    from pipelines.recording import record_generation

    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    scene = Scene(3, 7, pts, np.full(50, ROAD, np.uint32), pts[:40], pts, 50, 1.0, 0.1, [pts, pts], [299, 15],
                  refined=True)
    counts = record_generation(tmp_path / "r.rrd", [scene], {"hdl32e": {"000003": pts[:10]}})
    assert counts == {"name": 1, "start": 1, "diffusion": 2, "diffusion_t": 2, "unrefined": 1, "scene": 1,
                      "resampled": 1}
    assert (tmp_path / "r.rrd").stat().st_size > 0


def test_refusals_before_any_work(tmp_path):
    from lidpm_model.errors import CheckpointError
    from pipelines.generate import run_generation

    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("x")
    with pytest.raises(DataError, match="not empty and holds no generate.json"):
        run_generation(small_config(), full)
    with pytest.raises(DataError, match="at most t0 = 300 steps"):
        run_generation(small_config(steps=400), tmp_path / "x")
    with pytest.raises(DataError, match="unknown sensor|no sensor|not a registered"):
        run_generation(small_config(resample=["no-such-lidar"]), tmp_path / "x")
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        run_generation(small_config(checkpoint=str(tmp_path / "none.pt")), tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_resample_of_a_measured_sensor_applies_its_ray_drop(tmp_path):
    """``generate --resample MEASURED`` drops rays by the sensor's measured ray drop by default (seeded by
    --seed, recorded in the tree's resample.json and the run's config); 'measured' for a sensor without one
    fails before any work."""
    import yaml

    from lidpm_data.sensors import get_sensor
    from lidpm_data.sensors.raydrop import RayDropModel, with_ray_drop
    from pipelines.generate import CONFIG_NAME, run_generation

    base = get_sensor("hdl32e")
    model = RayDropModel(drop=((0.6,) * 9,) * base.n_beams, incidence_factor=(1.0,) * 6, source="test")
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(with_ray_drop(base.model_copy(update={"name": "m32"}), model)
                                   .model_dump(mode="json")))
    pts, meta = {}, {}
    for name, drop in (("measured", None), ("none", 0.0)):
        out = tmp_path / name
        run_generation(small_config(steps=1, refine=None, resample=[str(path)], ray_drop=drop), out,
                       scheduler="synchronous")
        tree = out / "resampled_m32"
        pts[name] = len(kitti.open_sequence(tree, "00").read_scan(0))
        meta[name] = json.loads((tree / "sequences" / "00" / "resample.json").read_text())["ray_drop"]
        assert json.loads((out / CONFIG_NAME).read_text())["ray_drop"] == drop
    assert meta["measured"]["kind"] == "measured" and meta["none"]["kind"] == "uniform"
    assert 0.3 < pts["measured"] / pts["none"] < 0.5
    with pytest.raises(DataError, match="no measured ray drop"):
        run_generation(small_config(resample=["hdl32e"], ray_drop="measured"), tmp_path / "x")
    assert not (tmp_path / "x").exists()
