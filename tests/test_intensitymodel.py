"""The measured intensity model (lidpm_data.sensors.intensitymodel): measuring it from scans, the sensor yaml, the
draws in resimulation, and its tables on the real recordings in ../shared."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from lidpm_data.errors import DataError
from lidpm_data.sensors import Sensor, load_sensor_file
from lidpm_data.sensors.intensity import measure_intensity
from lidpm_data.sensors.intensitymodel import IntensityModel, fit_intensity
from lidpm_data.sensors.resample import ResampleConfig, resample
from pipelines.cli import app

H, W = 32, 512
SENSOR = Sensor(name="t32", elevation_deg=tuple(np.linspace(10.0, -20.0, H)), n_azimuth=W, min_range=0.0)
SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
if not SHARED.is_dir():
    SHARED = Path("/work/shared/data")


def truth(range_m: np.ndarray, inc_deg: np.ndarray) -> np.ndarray:
    """The synthetic sensor's intensity: falls with the cosine of the incidence and with range."""
    return 100.0 * np.cos(np.radians(inc_deg)) / (1.0 + range_m / 20.0)


def _walls(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(image (H, W, 3), intensity (H, W), true range, true incidence) of a scan of vertical walls: each sector of
    32 columns sees one plane at its own distance and yaw, so range and incidence vary apart."""
    d = SENSOR.ray_directions()
    gen = np.random.default_rng(seed)
    az = SENSOR.azimuths_rad()
    img, inc = np.zeros((H, W, 3)), np.zeros((H, W))
    for s in range(W // 32):
        cols = slice(32 * s, 32 * s + 32)
        yaw = np.radians(gen.uniform(-72.0, 72.0))
        n = np.array([np.cos(az[32 * s + 16] + yaw), np.sin(az[32 * s + 16] + yaw), 0.0])  # the plane's normal
        cos = d[:, cols] @ n
        img[:, cols] = d[:, cols] * (gen.uniform(3.0, 70.0) / cos)[..., None]
        inc[:, cols] = np.degrees(np.arccos(np.clip(np.abs(cos), 0.0, 1.0)))
    rng = np.linalg.norm(img, axis=-1)
    val = truth(rng, inc) + gen.normal(0.0, 1.0, (H, W))
    return img, val, rng, inc


def _model() -> tuple[IntensityModel, list]:
    scans = [_walls(k) for k in range(6)]
    return measure_intensity([(img, val) for img, val, _, _ in scans], unit="synthetic"), scans


def test_table_recovers_a_known_function_of_range_and_incidence():
    model, scans = _model()
    rng = np.concatenate([s[2].ravel() for s in scans])
    inc = np.concatenate([s[3].ravel() for s in scans])
    val = np.concatenate([s[1].ravel() for s in scans])
    assert model.points == H * W * 6 and model.scans == 6 and "synthetic; observed" in model.unit
    pred = model.median(rng, inc)
    err = np.median(np.abs(pred - truth(rng, inc)))
    trivial = np.median(np.abs(np.median(val) - truth(rng, inc)))
    assert err < 3.5 and trivial > 4 * err, (err, trivial)
    # the medians fall with incidence in every well-filled range bin (the truth's cosine)
    q = np.asarray(model.quantiles)[:, :-1, 3]
    c = np.asarray(model.count)[:, :-1]
    for r in range(q.shape[0]):
        full = c[r] >= 200
        if full.sum() >= 3:
            assert np.all(np.diff(q[r][full]) < 1.0), q[r]


def test_fit_falls_back_and_rejects_no_intensity():
    m = fit_intensity(np.r_[np.full(100, 7.0), 50.0], np.r_[np.full(100, 10.0), 10.0], np.r_[np.full(100, 3.0), 9])
    q = np.asarray(m.quantiles)
    assert m.count[1][0] == 100 and q[1, 0, 3] == 3.0
    assert m.count[6][0] == 1 and np.allclose(q[6, 0], q[6, -1])  # sparse: the pooled (here: overall) values
    assert m.median([7.0], [np.nan])[0] == 3.0
    with pytest.raises(DataError, match="finite intensity"):
        fit_intensity([1.0], [0.0], [np.nan])
    with pytest.raises(ValueError, match="non-decreasing"):
        bad = np.asarray(m.quantiles)
        bad[0, 0, 0] = 5.0  # above the next level's value
        IntensityModel(**{**m.model_dump(), "quantiles": bad.tolist()})


def test_yaml_round_trip_and_old_yaml(tmp_path):
    from pipelines.commands.sensors import write_sensor

    model, _ = _model()
    s = SENSOR.model_copy(update={"intensity": model})
    write_sensor(s, tmp_path / "s.yaml")
    assert load_sensor_file(tmp_path / "s.yaml") == s
    old = {k: v for k, v in SENSOR.model_dump(mode="json").items() if k != "intensity"}
    (tmp_path / "old.yaml").write_text(yaml.safe_dump(old))
    assert load_sensor_file(tmp_path / "old.yaml").intensity is None
    out = CliRunner().invoke(app, ["sensors", str(tmp_path / "s.yaml")], env={"COLUMNS": "200"})
    assert out.exit_code == 0 and '"intensity"' in out.output and "synthetic" in out.output


def test_resample_fills_only_missing_intensities_seeded():
    model, scans = _model()
    img, val, _, _ = scans[0]
    xyz = img.reshape(-1, 3).astype(np.float32)
    inten = val.reshape(-1).astype(np.float32)
    inten[::3] = np.nan  # a third have none, as completed points
    sensor = SENSOR.model_copy(update={"intensity": model})
    cfg = ResampleConfig(surfel_radius=0.0, surface="nearest")
    a, b = resample(xyz, sensor, cfg, intensity=inten, seed=5), resample(xyz, sensor, cfg, intensity=inten, seed=5)
    c = resample(xyz, sensor, cfg, intensity=inten, seed=6)
    src = inten[a.source_index]
    had = np.isfinite(src)
    assert had.sum() > 0.5 * len(a) and (~had).sum() > 0.2 * len(a)
    assert np.array_equal(a.intensity[had], src[had])  # source intensities kept
    assert np.isfinite(a.intensity).all() and a.intensity_modelled == int((~had).sum())
    assert np.array_equal(a.intensity, b.intensity) and not np.array_equal(a.intensity[~had], c.intensity[~had])
    assert np.array_equal(a.intensity[had], c.intensity[had])
    # the draws follow the table: their median near the truth's for those points
    rng, inc = scans[0][2].reshape(-1)[a.source_index], scans[0][3].reshape(-1)[a.source_index]
    assert np.median(np.abs(a.intensity[~had] - truth(rng, inc)[~had])) < 10.0
    # no model: the old behaviour (0 where the source has none at all, NaN kept)
    plain = resample(xyz, SENSOR, cfg, intensity=None, seed=5)
    assert np.all(plain.intensity == 0) and plain.intensity_modelled == 0
    drawn = resample(xyz, sensor, cfg, intensity=None, seed=5)
    assert drawn.intensity_modelled == len(drawn) and np.isfinite(drawn.intensity).all()


def test_resample_json_records_the_intensity(tmp_path):
    from lidpm_data.formats import kitti
    from pipelines.commands.sensors import write_sensor

    model, scans = _model()
    seq = tmp_path / "in" / "sequences" / "00" / "velodyne"
    seq.mkdir(parents=True)
    img, val, _, _ = scans[0]
    raw = np.concatenate([img.reshape(-1, 3), val.reshape(-1, 1)], axis=1).astype(np.float32)
    kitti.write_bin(seq / "000000.bin", raw)
    write_sensor(SENSOR.model_copy(update={"intensity": model}), tmp_path / "t.yaml")
    out = CliRunner().invoke(app, ["resample", str(tmp_path / "in"), "-o", str(tmp_path / "out"), "--sensor",
                                   str(tmp_path / "t.yaml")])
    assert out.exit_code == 0, out.output
    rec = json.loads((tmp_path / "out" / "sequences" / "00" / "resample.json").read_text())["intensity"]
    assert rec["modelled"] is True and rec["modelled_points"] == 0  # every source point had one


@pytest.fixture
def shared_data() -> Path:
    if not SHARED.is_dir():
        pytest.skip("no ../shared/data")
    return SHARED


def test_sfnd_table_falls_with_range_and_incidence(shared_data):
    """KITTI HDL-64E (SFND drive, reflectance 0-1): measured on 5 scans, the pooled median falls from ~0.3 at
    10-20 m to 0 beyond 40 m, and at 10-20 m the median at 80-90 degrees is below the one at 0-30."""
    from pipelines.commands.sensors import sensor_from

    s, how = sensor_from(str(shared_data / "SFND_Lidar_Obstacle_Detection/src/sensors/data/pcd/data_1"))
    m = s.intensity
    assert m is not None and "intensity of" in how and "observed 0 to 0.99" in m.unit
    q, c = np.asarray(m.quantiles), np.asarray(m.count)
    assert np.isfinite(q).all() and m.points > 500_000
    med = q[..., 3]
    assert med[2:4, -1].min() > 0.25 and med[6:8, -1].max() <= 0.05
    assert np.all(med[2:4, 0] > med[2:4, 5] + 0.05) and (c[2:4, [0, 5]] >= 100).all()


def test_ouster_table_reflectivity_falls_with_incidence(shared_data):
    """OS1-128 (reflectivity 1-255, range-compensated by the sensor: no fall with range): at 5-15 m the median at
    0-30 degrees is above the one at 70-90."""
    from pipelines.commands.sensors import sensor_from

    s, _ = sensor_from(str(shared_data / "ouster" / "OS-1-128_v2.3.0_1024x10_lb_n3.pcap"))
    m = s.intensity
    q, c = np.asarray(m.quantiles), np.asarray(m.count)
    assert np.isfinite(q).all() and q.min() >= 0 and q.max() <= 255 and "ouster reader" in m.unit
    med = q[..., 3]
    assert np.all(med[1:3, 0] > med[1:3, 5] + 5) and (c[1:3, [0, 5]] >= 100).all()
