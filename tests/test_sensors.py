"""Sensor registry: the tables of shared/docs/sensors.md, lookups, custom sensor files, row helpers, the CLI."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from lidpm_data.errors import DataError
from lidpm_data.sensors import ALIASES, SENSORS, Sensor, get_sensor, sensor_names

SENSORS_MD = Path(__file__).resolve().parents[1].parent / "shared" / "docs" / "sensors.md"
NUSCENES = "mmdetection3d/demo/data/nuscenes/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"


def _numbers(text: str) -> list[float]:
    return [float(v.replace("\u2212", "-")) for v in re.findall(r"[\u2212-]?\d+(?:\.\d+)?", text)]


def _table_values(section: str) -> list[float]:
    """All numbers of the markdown table rows (lines starting with '| ' and holding a digit) of a section."""
    rows = [ln for ln in section.splitlines() if ln.startswith("| ") and re.search(r"\d", ln)]
    return [v for ln in rows for v in _numbers(ln)]


@pytest.fixture(scope="module")
def sensors_md() -> str:
    if not SENSORS_MD.is_file():
        pytest.skip("../shared/docs/sensors.md is not present")
    return SENSORS_MD.read_text()


def _between(text: str, start: str, end: str) -> str:
    return text[text.index(start) : text.index(end)]


def test_hdl64e_table_is_the_doc_table(sensors_md):
    doc = _table_values(_between(sensors_md, "Upper block", "Per-unit irregularities"))
    assert doc == list(SENSORS["hdl64e"].elevation_deg)


def test_hdl32e_table_is_the_doc_table(sensors_md):
    doc = _table_values(_between(sensors_md, "### 3.2", "### 3.3"))
    assert doc == list(SENSORS["hdl32e"].elevation_deg)


def test_nuscenes_measured_table_is_the_doc_table(sensors_md):
    section = _between(sensors_md, "### 3.3", "### 3.4")
    elev = [v for ln in section.splitlines() if ln.startswith("| elev") for v in _numbers(ln)]
    assert len(elev) == 32
    assert elev[::-1] == list(SENSORS["nuscenes-top"].elevation_deg)  # the doc lists ring 0 (lowest) first


def test_vlp_tables_are_the_doc_tables(sensors_md):
    vlp16_line = next(ln for ln in sensors_md.splitlines() if ln.startswith("- **VLP-16**"))
    vlp16 = _numbers(vlp16_line.split("beams,", 1)[1])
    assert vlp16 == list(SENSORS["vlp16"].elevation_deg)
    vlp32c = _table_values(_between(sensors_md, "**VLP-32C**", "### 3.5"))
    assert vlp32c[::-1] == list(SENSORS["vlp32c"].elevation_deg)  # listed bottom to top


def test_approximate_tables_span_the_documented_range():
    os1 = SENSORS["os1-64"]
    assert os1.n_beams == 64 and os1.elevation_deg[0] == 16.367 and os1.elevation_deg[-1] == -17.188
    assert np.allclose(-np.diff(os1.elevation_deg), 0.53, atol=0.01)
    carla = SENSORS["carla-default"]
    assert carla.n_beams == 32 and carla.max_range == 10.0 and carla.n_azimuth == 175
    assert np.allclose(-np.diff(carla.elevation_deg), 40 / 31)


def test_hdl64e_blocks():
    el = np.asarray(SENSORS["hdl64e"].elevation_deg)
    assert -np.diff(el[:32]).mean() == pytest.approx(0.340, abs=0.001)
    assert -np.diff(el[32:]).mean() == pytest.approx(0.508, abs=0.001)
    assert el[31] - el[32] == pytest.approx(0.429, abs=1e-9)
    assert SENSORS["kitti64-32"].elevation_deg == tuple(el[::2])


def test_every_builtin_is_sorted_top_to_bottom_and_listed():
    for name, s in SENSORS.items():
        assert s.name == name
        assert np.all(np.diff(s.elevation_deg) < 0)
        assert s.mount_offset == (0.0, 0.0, 0.0)
    assert {"hdl64e", "hdl32e", "vlp16", "vlp32c", "os1-64", "os1-128", "kitti64-32"} <= set(SENSORS)
    assert set(sensor_names()) == set(SENSORS) | set(ALIASES)


@pytest.mark.parametrize(("alias", "name"), [("32beam", "hdl32e"), ("16beam", "vlp16"), ("64beam", "hdl64e"),
                                             ("kitti64->32", "kitti64-32"), ("HDL32E", "hdl32e")])
def test_aliases(alias, name):
    assert get_sensor(alias) is SENSORS[name]


def test_unknown_sensor_lists_the_valid_ones():
    with pytest.raises(DataError) as exc:
        get_sensor("hdl128")
    msg = str(exc.value)
    assert "hdl128" in msg
    for name in sensor_names():
        assert name in msg


def test_custom_sensor_yaml(tmp_path):
    path = tmp_path / "my_lidar.yaml"
    path.write_text("elevation_deg: [4.0, 1.0, -2.0, -8.0]\nn_azimuth: 360\nmax_range: 60\nmount_offset: [0, 0, 0.5]\n")
    s = get_sensor(str(path))
    assert s.name == "my_lidar" and s.n_beams == 4 and s.n_azimuth == 360
    assert s.mount_offset == (0.0, 0.0, 0.5)
    uniform = tmp_path / "uni.yml"
    uniform.write_text("name: uni\nfov_up: 10\nfov_down: -10\nn_beams: 11\n")
    assert np.allclose(get_sensor(uniform).elevation_deg, np.arange(10, -11, -2))


def test_custom_sensor_json(tmp_path):
    path = tmp_path / "s.json"
    path.write_text(json.dumps({"name": "j", "elevation_deg": [1, 0, -1], "n_azimuth": 100}))
    assert get_sensor(path).n_azimuth == 100


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("elevation_deg: [1, 2, 3]\n", "decreasing"),
        ("elevation_deg: [1, 0]\nmin_range: 5\nmax_range: 2\n", "max_range"),
        ("elevation_deg: [1, 0]\ncolour: red\n", "colour"),
        ("elevation_deg: [1, 0\n", "cannot parse"),
        ("- 1\n- 2\n", "mapping"),
        ("elevation_deg: [1, 0]\nazimuth_offset_deg: [0.1]\n", "one value per beam"),
    ],
)
def test_bad_sensor_file(tmp_path, text, problem):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(DataError, match=problem) as exc:
        get_sensor(path)
    assert str(path) in str(exc.value)


def test_missing_sensor_file(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        get_sensor(tmp_path / "none.yaml")


def test_nearest_row_and_tolerance():
    s = SENSORS["hdl32e"]
    el = np.asarray(s.elevation_deg)
    gap = 4 / 3
    deg = np.array([el[0], el[0] + 0.49 * 1.34, el[0] + 0.51 * 1.34, el[5] + 0.3, el[5] - 0.7, el[-1] - 0.6,
                    el[-1] - 0.7])
    rows = s.nearest_row(np.deg2rad(deg))
    assert rows.tolist() == [0, 0, -1, 5, 6, 31, -1]
    # every in-field elevation maps to a beam within half the local gap
    e = np.deg2rad(np.linspace(el[-1] - 0.6, el[0] + 0.6, 5001))
    r = s.nearest_row(e)
    assert (r >= 0).all()
    assert np.abs(np.rad2deg(e) - el[r]).max() <= gap / 2 + 0.01
    assert np.mean(s.nearest_row(e.astype(np.float32)) == r) > 0.999  # float32 differs only at exact midpoints


def test_rings_and_rays():
    s = SENSORS["vlp16"]
    rows = np.arange(16)
    assert s.ring_of_row(rows).tolist() == list(range(15, -1, -1))
    assert s.row_of_ring(s.ring_of_row(rows)).tolist() == rows.tolist()
    d = s.ray_directions()
    assert d.shape == (16, 1800, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0)
    np.testing.assert_allclose(np.rad2deg(np.arcsin(d[:, 0, 2])), s.elevation_deg, atol=1e-9)
    az = np.rad2deg(np.arctan2(d[0, :, 1], d[0, :, 0]))
    assert az[0] == pytest.approx(180 - 0.1) and az[1] == pytest.approx(180 - 0.3)
    assert s.azimuth_step_deg == pytest.approx(0.2)


def test_azimuth_offsets_turn_the_rays():
    s = Sensor(name="t", elevation_deg=(1.0, -1.0), n_azimuth=8, azimuth_offset_deg=(2.0, -3.0))
    base = Sensor(name="b", elevation_deg=(1.0, -1.0), n_azimuth=8)
    diff = np.rad2deg(np.arctan2(s.ray_directions()[..., 1], s.ray_directions()[..., 0])
                      - np.arctan2(base.ray_directions()[..., 1], base.ray_directions()[..., 0]))
    diff = (diff + 180) % 360 - 180
    np.testing.assert_allclose(diff[0], 2.0, atol=1e-9)
    np.testing.assert_allclose(diff[1], -3.0, atol=1e-9)


def test_nuscenes_sweep_rings_match_the_hdl32e_table(shared_data):
    from lidpm_data.formats.pointio import read_cloud

    cloud = read_cloud(shared_data / NUSCENES)
    r = np.linalg.norm(cloud.xyz, axis=1)
    ok = r > 1.0  # the sweep holds ~5K returns within 0.5 m of the origin (ego vehicle), all at one elevation
    elev = np.rad2deg(np.arcsin(cloud.xyz[ok, 2] / r[ok]))
    medians = np.array([np.median(elev[cloud.ring[ok] == k]) for k in range(32)])
    s = SENSORS["hdl32e"]
    table = np.asarray(s.elevation_deg)[s.row_of_ring(np.arange(32))]
    assert np.abs(medians - table).max() < 0.15
    assert np.median(np.abs(medians - table)) < 0.02
    measured = np.asarray(SENSORS["nuscenes-top"].elevation_deg)[::-1]
    assert np.abs(medians - measured).max() < 0.1


def test_sensors_command_lists_everything():
    from pipelines.cli import app

    res = CliRunner().invoke(app, ["sensors"], env={"COLUMNS": "250"})
    assert res.exit_code == 0, res.output
    for name in sensor_names():
        assert name in res.output
    one = CliRunner().invoke(app, ["sensors", "32beam"])
    assert one.exit_code == 0 and '"hdl32e"' in one.output
    bad = CliRunner().invoke(app, ["sensors", "nope"])
    assert bad.exit_code == 2
    assert "hdl64e" in bad.output and "vlp16" in bad.output
