"""Measured ray drop (lidpm_data.sensors.raydrop): measuring drop shares on range images, applying them in
resample, the sensor file round trip and the CLI's ``--ray-drop measured``."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from lidpm_data.sensors import Sensor, get_sensor
from lidpm_data.sensors.raydrop import (
    RayDropModel,
    classify,
    incidence_deg,
    measure_ray_drop,
    with_ray_drop,
)
from lidpm_data.sensors.resample import ResampleConfig, resample
from pipelines.cli import app

H, W = 32, 512
SENSOR = Sensor(name="t32", elevation_deg=tuple(np.linspace(10.0, -20.0, H)), n_azimuth=W, min_range=0.0)
NEAR, FAR = 8.0, 25.0  # horizontal distance (m) of the wall: columns < W/2 near, the others far


def _wall_image() -> tuple[np.ndarray, np.ndarray]:
    """(points (H, W, 3) of a vertical cylinder wall around the sensor, below 2 degrees; NaN above = sky, and
    the wall mask)."""
    d = SENSOR.ray_directions()
    rho = np.where(np.arange(W) < W // 2, NEAR, FAR)[None, :]
    el = np.deg2rad(np.asarray(SENSOR.elevation_deg))[:, None]
    rng = rho / np.cos(el)
    img = d * rng[..., None]
    wall = np.broadcast_to(np.asarray(SENSOR.elevation_deg)[:, None] < 2.0, (H, W)).copy()
    img[~wall] = np.nan
    return img, wall


def _true_rate(row: np.ndarray) -> np.ndarray:
    return np.where(row < 20, 0.05, 0.25)


def _with_drops(img: np.ndarray, wall: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rows = np.broadcast_to(np.arange(H)[:, None], (H, W))
    drop = wall & (np.random.default_rng(seed).random((H, W)) < _true_rate(rows))
    out = img.copy()
    out[drop] = np.nan
    return out, drop


def test_measure_recovers_known_drop_rates():
    img, wall = _wall_image()
    scans, injected = [], 0
    for seed in range(4):
        s, drop = _with_drops(img, wall, seed)
        scans.append(s)
        injected += int(drop.sum())
    model = measure_ray_drop(scans, source="constructed")
    assert model.scans == 4 and model.n_rows == H
    # sky is no ray: every counted ray is a wall cell, and (nearly) every injected drop is found
    assert model.rays <= 4 * int(wall.sum())
    assert model.drops <= injected and model.drops >= 0.99 * injected
    rows = np.broadcast_to(np.arange(H)[:, None], (H, W))
    rng = np.linalg.norm(np.nan_to_num(img), axis=-1)
    inc = incidence_deg(img)
    for group in (wall & (rows < 20), wall & (rows >= 20)):
        for side in (np.arange(W) < W // 2, np.arange(W) >= W // 2):
            m = group & side[None, :]
            p_true = float(_true_rate(rows[m])[0])
            p_hat = float(model.probability(rows[m], rng[m], inc[m]).mean())
            sigma = np.sqrt(p_true * (1 - p_true) / (4 * m.sum()))
            assert abs(p_hat - p_true) < 4 * sigma + 0.01, (p_hat, p_true)


def test_sky_and_wide_holes_are_not_drops():
    img, wall = _wall_image()
    holed = img.copy()
    top = int(np.argmax(wall[:, 0]))
    holed[top + 4: top + 12, 100:112] = np.nan  # a window 8 rows x 12 columns: no surface seen through it
    returned, dropped, _ = classify(holed)
    assert not dropped[~wall].any()  # sky
    assert not dropped[top + 4: top + 12, 100:112].any()
    assert returned.sum() == wall.sum() - 8 * 12
    model = measure_ray_drop([holed])
    assert model.drops == 0 and model.rays == wall.sum() - 8 * 12
    # one missing cell inside the wall is a drop, its point interpolated between its neighbours
    one = img.copy()
    one[top + 5, 300] = np.nan
    _, dropped, filled = classify(one)
    assert dropped.sum() == 1 and dropped[top + 5, 300]
    assert np.allclose(filled[top + 5, 300], img[top + 5, 300], atol=0.05)


def test_incidence_on_ground_plane():
    d = SENSOR.ray_directions()
    below = d[..., 2] < -0.08
    img = np.where(below[..., None], d * (-1.7 / np.where(below, d[..., 2], -1.0))[..., None], np.nan)
    inc = incidence_deg(img)
    truth = np.degrees(np.arccos(np.abs(d[..., 2])))
    inner = below & np.roll(below, -1, axis=0) & np.roll(below, 1, axis=0)
    inner[-1] = False
    assert np.isfinite(inc[inner]).all()
    assert np.abs(inc[inner] - truth[inner]).max() < 1.0


def _model(near_top=0.1, near_bottom=0.3, far_extra=0.1) -> RayDropModel:
    edges = (0.0, 10.0, 120.0)
    table = tuple((near_top if r < H // 2 else near_bottom, (near_top if r < H // 2 else near_bottom) + far_extra)
                  for r in range(H))
    return RayDropModel(range_edges_m=edges, drop=table, incidence_factor=(1.0,) * 6, rays=1, drops=0,
                        source="constructed")


def _every_cell_scan() -> np.ndarray:
    """One point on every ray of SENSOR: the wall at NEAR / FAR for every row (no sky)."""
    d = SENSOR.ray_directions()
    rho = np.where(np.arange(W) < W // 2, NEAR, FAR)[None, :]
    rng = rho / np.cos(np.deg2rad(np.asarray(SENSOR.elevation_deg)))[:, None]
    return (d * rng[..., None]).reshape(-1, 3).astype(np.float32)


def test_applied_drop_matches_model_rates():
    sensor = Sensor(**{**SENSOR.model_dump(), "ray_drop": _model()})
    xyz = _every_cell_scan()
    full = resample(xyz, sensor, ResampleConfig(ray_drop=0.0))
    assert len(full) == H * W
    kept = np.zeros((H, W), bool)
    res = resample(xyz, sensor, ResampleConfig(ray_drop="measured", seed=3))
    kept[res.row, res.col] = True
    rows = np.arange(H)[:, None]
    for top in (True, False):
        for near in (True, False):
            m = np.broadcast_to((rows < H // 2) == top, (H, W)) & ((np.arange(W) < W // 2) == near)[None, :]
            p = (0.1 if top else 0.3) + (0.0 if near else 0.1)
            share = 1.0 - kept[m].mean()
            assert abs(share - p) < 4 * np.sqrt(p * (1 - p) / m.sum()), (top, near, share, p)


def test_drop_is_seeded():
    sensor = Sensor(**{**SENSOR.model_dump(), "ray_drop": _model()})
    xyz = _every_cell_scan()
    a = resample(xyz, sensor, ResampleConfig(ray_drop="measured"), seed=11)
    b = resample(xyz, sensor, ResampleConfig(ray_drop="measured"), seed=11)
    c = resample(xyz, sensor, ResampleConfig(ray_drop="measured"), seed=12)
    assert np.array_equal(a.row * W + a.col, b.row * W + b.col)
    assert set((a.row * W + a.col).tolist()) != set((c.row * W + c.col).tolist())


def test_measured_without_model_is_refused():
    from lidpm_data.errors import DataError

    with pytest.raises(DataError, match="no measured ray drop"):
        resample(_every_cell_scan(), SENSOR, ResampleConfig(ray_drop="measured"))
    with pytest.raises(ValueError):
        ResampleConfig(ray_drop=1.5)
    with pytest.raises(ValueError):
        ResampleConfig(ray_drop="sometimes")


def test_yaml_round_trip(tmp_path):
    img, wall = _wall_image()
    model = measure_ray_drop([_with_drops(img, wall, 0)[0]], source="constructed")
    sensor = Sensor(**{**SENSOR.model_dump(), "ray_drop": model})
    path = tmp_path / "mine.yaml"
    path.write_text(yaml.safe_dump(sensor.model_dump(mode="json")))
    back = get_sensor(path)
    assert back == sensor and hash(back) == hash(sensor)
    assert back.ray_drop.rays == model.rays and back.ray_drop.source == "constructed"
    bad = sensor.model_dump(mode="json")
    bad["ray_drop"]["drop"] = bad["ray_drop"]["drop"][:-1]  # one row short of the beams
    path.write_text(yaml.safe_dump(bad))
    from lidpm_data.errors import DataError

    with pytest.raises(DataError, match="ray_drop"):
        get_sensor(path)
    assert with_ray_drop(SENSOR, model) == sensor and with_ray_drop(sensor, None) == SENSOR
    with pytest.raises(DataError, match="does not fit"):
        with_ray_drop(get_sensor("hdl64e"), model)  # 32 rows for 64 beams


def test_cli_measured(tmp_path):
    scan = tmp_path / "scan.npy"
    np.save(scan, _every_cell_scan())
    res = CliRunner().invoke(app, ["resample", str(scan), "--sensor", "hdl64e", "--ray-drop", "measured",
                                   "--out", str(tmp_path / "o")])
    assert res.exit_code == 2
    assert "no measured ray drop" in res.output and len(res.output.strip().splitlines()) == 1
    # a sensor file with a model: measured is the default, recorded with the seed in resample.json
    path = tmp_path / "t32.yaml"
    path.write_text(yaml.safe_dump(Sensor(**{**SENSOR.model_dump(), "ray_drop": _model()}).model_dump(mode="json")))
    res = CliRunner().invoke(app, ["resample", str(scan), "--sensor", str(path), "--out", str(tmp_path / "m"),
                                   "--seed", "5"])
    assert res.exit_code == 0, res.output
    meta = json.loads((tmp_path / "m/sequences/00/resample.json").read_text())
    assert meta["config"]["ray_drop"] == "measured" and meta["ray_drop"]["seed"] == 5
    assert meta["ray_drop"]["model"]["drop"][0] == [0.1, 0.2]
    pts = np.fromfile(next((tmp_path / "m/sequences/00/velodyne").glob("*.bin")), np.float32)
    assert 0.6 * H * W < len(pts) // 4 < 0.9 * H * W
    res = CliRunner().invoke(app, ["resample", str(scan), "--sensor", str(path), "--out", str(tmp_path / "z"),
                                   "--ray-drop", "0"])
    assert res.exit_code == 0, res.output
    assert len(np.fromfile(next((tmp_path / "z/sequences/00/velodyne").glob("*.bin")), np.float32)) // 4 == H * W


def test_blocked_cells_measured_and_never_returned():
    img, wall = _wall_image()
    scans = []
    for seed in range(5):
        s, _ = _with_drops(img, wall, seed)
        s[-4:, 200:240] = np.nan  # the car's body hides these cells of the 4 lowest rows in every scan
        if seed == 0:
            s[-4:, 200] = img[-4:, 200]  # one scan in five sees the first column: below 90 %, not blocked
        scans.append(s)
    model = measure_ray_drop(scans)
    assert model.n_azimuth == W
    for r in range(H - 4, H):
        assert (201, 240) in model.blocked[r]
    assert all(run[1] - run[0] >= 3 for runs in model.blocked for run in runs)
    assert not any(201 <= a < 240 for r in range(H - 4) for a, _ in model.blocked[r])
    sensor = with_ray_drop(SENSOR, model)
    res = resample(_every_cell_scan(), sensor, ResampleConfig(ray_drop="measured"), seed=1)
    hit = np.zeros((H, W), bool)
    hit[res.row, res.col] = True
    assert not hit[-4:, 201:240].any() and hit[-4:, 240:].mean() > 0.5
    with pytest.raises(ValueError, match="columns"):
        Sensor(**{**SENSOR.model_dump(), "n_azimuth": 256, "ray_drop": model})


def test_ouster_held_out_frame_per_ring_counts(shared_data):
    """Real OS1-128: measured on frames 0-1, frame 2 resimulated from the three frames' scene with the measured
    drop has every ring's count within 10 % of the real frame's (without drop the scene overshoots)."""
    root = shared_data / "ouster" / "OS-1-128_v2.3.0_1024x10_lb_n3"
    z = np.load(f"{root}_decoded.npz")
    poses = np.loadtxt(f"{root}_poses_kitti.txt").reshape(-1, 3, 4)
    imgs = []
    for k in range(3):
        img = z[f"frame{k}_xyz"].astype(np.float64)
        img[z[f"frame{k}_range_mm"] == 0] = np.nan
        imgs.append(img)
    returned, dropped, _ = classify(imgs[0])
    sky = np.arange(128) < 8  # the top rows: mostly sky
    assert dropped[sky].sum() < 0.2 * (~returned[sky]).sum()
    model = measure_ray_drop(imgs[:2], source="os1-128 frames 0-1")
    assert 0.01 < model.mean_drop < 0.15 and model.blocked is None  # two scans: too few for blocked cells
    sensor = Sensor(name="os1-128-rec", elevation_deg=tuple(float(v) for v in z["beam_altitude_deg"]),
                    n_azimuth=1024, min_range=0.0, ray_drop=model)
    inv = np.linalg.inv(np.vstack([poses[2], [0, 0, 0, 1]]))
    scene = []
    for k in range(3):
        t = inv @ np.vstack([poses[k], [0, 0, 0, 1]])
        p = imgs[k][~np.isnan(imgs[k][..., 0])]
        scene.append(p @ t[:3, :3].T + t[:3, 3])
    xyz = np.concatenate(scene).astype(np.float32)
    real = (~np.isnan(imgs[2][..., 0])).sum(axis=1)
    full = np.bincount(resample(xyz, sensor, ResampleConfig(ray_drop=0.0)).row, minlength=128)
    dropped_counts = np.bincount(resample(xyz, sensor, ResampleConfig(ray_drop="measured")).row, minlength=128)
    ok = real >= 100
    assert full.sum() > 1.02 * real.sum()
    ratio = dropped_counts[ok] / real[ok]
    assert np.all(np.abs(ratio - 1) <= 0.10), ratio.min()


def _uneven_ring_scan(n_rings: int = 8, nominal: int = 1000, seed: int = 0) -> tuple[np.ndarray, int]:
    """A KITTI-like scan (points ring by ring) whose lasers fire at uneven steps: six steps of 360/nominal
    degrees, then half a step, over and over (7 firings per 6.5 nominal steps), on a cylinder wall 10 m away;
    and its firings per turn."""
    step = 2 * np.pi / nominal
    pattern = np.array([1, 1, 1, 1, 1, 1, 0.5]) * step
    n_fire = int(2 * np.pi / pattern.mean())
    turn = np.cumsum(np.tile(pattern, n_fire // 7 + 1))[:n_fire]
    phase = np.random.default_rng(seed).uniform(0, 7 * step, n_rings)  # each laser its own phase
    pts = []
    for el, ph in zip(np.linspace(2.0, -15.0, n_rings), phase, strict=True):
        az = turn + ph
        pts.append(np.stack([10 * np.cos(az), 10 * np.sin(az), np.full_like(az, 10 * np.tan(np.deg2rad(el)))], 1))
    return np.concatenate(pts), n_fire


def test_uneven_firing_counted_per_turn_and_one_cell_each():
    """The median step gives the nominal columns; the firings per turn count the half steps too, and on that
    grid ``spread`` gives every firing its own cell (the floor of the azimuth alone doubles some up)."""
    from lidpm_data.drive.cones import azimuth_columns, firings_per_turn
    from lidpm_data.sensors.raydrop import image_from_points

    xyz, n_fire = _uneven_ring_scan()
    row = np.repeat(np.arange(8), len(xyz) // 8)
    assert azimuth_columns(xyz, row) == 1000
    fpt = firings_per_turn(xyz, row)
    assert abs(fpt - 2 * np.pi / (6.5 / 7 * 2 * np.pi / 1000)) < 1.0 and abs(fpt - n_fire) < 2
    w = int(round(fpt))
    plain = ~np.isnan(image_from_points(xyz, row, 8, w, spread=False)[..., 0])
    spread = ~np.isnan(image_from_points(xyz, row, 8, w)[..., 0])
    assert plain.sum() < 0.97 * len(xyz)
    assert spread.sum() >= len(xyz) - 8  # at most one point per ring shares a cell at the seam
    # a grid with fewer columns than firings cannot hold them all, spread or not
    assert (~np.isnan(image_from_points(xyz, row, 8, 1000)[..., 0])).sum() <= 8 * 1000


def test_uneven_firing_measured_drop_and_columns():
    """A sensor measured from uneven-firing scans gets the firings per turn as its columns, and the drop measured
    on them is the injected one, over one ray per firing."""
    from lidpm_data.sensors.measure import measure_sensor

    rng = np.random.default_rng(3)
    scans = []
    for seed in range(3):
        xyz, n_fire = _uneven_ring_scan(seed=seed)
        keep = rng.random(len(xyz)) >= 0.05
        scans.append(xyz[keep])
    sensor = measure_sensor((s, None) for s in scans).sensor
    assert abs(sensor.n_azimuth - n_fire) <= 2
    model = measure_ray_drop(scans, n_rows=sensor.n_beams, n_azimuth=sensor.n_azimuth)
    assert 0.035 < model.mean_drop < 0.065
    assert model.rays >= 0.99 * 3 * 8 * n_fire  # every firing a ray
    nominal = measure_ray_drop(scans, n_rows=sensor.n_beams, n_azimuth=1000)
    assert nominal.rays <= 3 * 8 * 1000 < 0.95 * model.rays  # the nominal grid has no ray for 7 % of the firings


def test_sfnd_kitti_rings_fire_2157_times_per_turn(shared_data):
    """Real KITTI HDL-64E (SFND): the median azimuth step says ~2005 columns, but each laser fires ~2157 times
    per turn (a half step every 7th firing); on that many columns with one cell per firing the range image
    keeps (nearly) every point, which neither the nominal grid nor the plain azimuth floor does."""
    from lidpm_data.drive.rings import recover_rings
    from lidpm_data.formats.pointio import read_cloud
    from lidpm_data.sensors.measure import measure_sensor
    from lidpm_data.sensors.raydrop import image_from_points

    files = sorted((shared_data / "SFND_Lidar_Obstacle_Detection/src/sensors/data/pcd/data_1").glob("*.pcd"))
    xyz = [read_cloud(f).xyz for f in (files[0], files[15])]
    sensor = measure_sensor((x, None) for x in xyz).sensor
    assert 2145 <= sensor.n_azimuth <= 2170
    for x in xyz:
        rings = recover_rings(x)
        assert rings.beams.n_azimuth < 2020  # the median step
        n = int((rings.row >= 0).sum())
        cells = {(w, s): int((~np.isnan(image_from_points(x, rings.row, 64, w, spread=s)[..., 0])).sum())
                 for w in (rings.beams.n_azimuth, sensor.n_azimuth) for s in (False, True)}
        assert cells[(sensor.n_azimuth, True)] >= 0.995 * n
        assert max(v for k, v in cells.items() if k != (sensor.n_azimuth, True)) < 0.95 * n
