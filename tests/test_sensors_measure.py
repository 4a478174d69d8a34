"""``lidpm-data sensors --from``: a sensor from an Ouster recording's vendor tables, or measured from points alone
(the real OS1-32 / OS1-128 points decoded by ouster-sdk, in ring order and in firing order, without their
metadata)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from lidpm_data.sensors import get_sensor, load_sensor_file
from lidpm_data.sensors.measure import fit_rings, measure_sensor

RECORDINGS = {"os1-32": ("OS-1-32-G_v2.1.1_1024x10", "OS-1-32-G_v2.1.1_1024x10", 32, 1),
              "os1-128": ("OS-1-128_v2.3.0_1024x10_lb_n3", "OS-1-128_v2.3.0_1024x10", 128, 3)}


def _rec(shared_data: Path, key: str):
    stem, js, n_rings, n_frames = RECORDINGS[key]
    folder = shared_data / "ouster"
    if not (folder / f"{stem}_decoded.npz").is_file():
        pytest.skip("the Ouster recordings are not present")
    return folder / f"{stem}.pcap", folder / f"{js}.json", np.load(folder / f"{stem}_decoded.npz"), n_rings, n_frames


def _lidpm(*args: str):
    from pipelines.cli import app

    return CliRunner().invoke(app, list(args), env={"COLUMNS": "200"})


@pytest.mark.parametrize("key", list(RECORDINGS))
def test_from_vendor_tables(shared_data, tmp_path, key):
    pcap, js, npz, n_rings, _ = _rec(shared_data, key)
    alt = np.asarray(json.loads(js.read_text())["beam_altitude_angles"])
    for src, out in ((js, tmp_path / "from_json.yaml"), (pcap, tmp_path / "from_pcap.yaml")):
        res = _lidpm("sensors", "--from", str(src), "-o", str(out))
        assert res.exit_code == 0, res.output
        sensor = get_sensor(out)  # the file reads back through the registry's loader
        assert sensor == load_sensor_file(out)
        assert sensor.n_beams == n_rings and sensor.n_azimuth == 1024
        assert np.abs(np.asarray(sensor.elevation_deg) - alt).max() < 0.05
        np.testing.assert_allclose(sensor.azimuth_offset_deg, npz["beam_azimuth_deg"])
        assert all(0.02 < h < 0.05 for h in sensor.beam_height_m)  # 36 mm up, 16 mm out from the axis
        shown = _lidpm("sensors", str(out))
        assert shown.exit_code == 0 and json.loads(shown.output)["elevation_deg"] == list(sensor.elevation_deg)
        if src == js:
            assert sensor.ray_drop is None  # vendor tables alone: nothing was recorded
        else:  # a recording: its ray drop measured on its own frames, one table row per beam
            assert sensor.ray_drop is not None and sensor.ray_drop.n_rows == n_rings
            assert 0.005 < sensor.ray_drop.mean_drop < 0.2 and sensor.ray_drop.rays > 20000
    res = _lidpm("sensors", "--from", str(pcap), "--no-ray-drop", "-o", str(tmp_path / "plain.yaml"))
    assert res.exit_code == 0 and get_sensor(tmp_path / "plain.yaml").ray_drop is None
    # the pcap's range limits are those of its returns (sensor frame, metres)
    ranges = np.concatenate([npz[k][npz[k] > 0] for k in npz.files if k.endswith("_range_mm")]) / 1000.0
    assert abs(sensor.min_range - ranges.min()) < 0.1 and abs(sensor.max_range - ranges.max()) < 0.1


def _points(npz, k: int, order: str) -> np.ndarray:
    """Frame ``k``'s returns in ring order (destaggered rows, top ring first) or in firing order (the staggered
    image column by column, as the sensor fires: per-beam azimuth offsets), without ring ids."""
    img, hit = npz[f"frame{k}_xyz"], npz[f"frame{k}_range_mm"] > 0
    if order == "ring":
        return img[hit]
    shift = npz["pixel_shift_by_row"]
    stag = np.stack([np.roll(img[r], -shift[r], axis=0) for r in range(img.shape[0])])
    shit = np.stack([np.roll(hit[r], -shift[r]) for r in range(img.shape[0])])
    return stag.transpose(1, 0, 2)[shit.T]


def _points_folder(npz, n_frames: int, out: Path, order: str) -> Path:
    """Each frame's points (:func:`_points`) as KITTI .bin files with neither ring ids nor metadata."""
    out.mkdir()
    for k in range(n_frames):
        xyz = _points(npz, k, order)
        pts = np.zeros((len(xyz), 4), np.float32)
        pts[:, :3] = xyz
        pts.tofile(out / f"{k:06d}.bin")
    return out


@pytest.mark.parametrize("order", ["ring", "firing"])
@pytest.mark.parametrize("key", list(RECORDINGS))
def test_measured_from_points_alone(shared_data, tmp_path, key, order):
    pcap, _, npz, n_rings, n_frames = _rec(shared_data, key)
    alt = npz["beam_altitude_deg"]
    folder = _points_folder(npz, n_frames, tmp_path / "clouds", order)
    out = tmp_path / "measured.yaml"
    res = _lidpm("sensors", "--from", str(folder), "--scans", "10", "-o", str(out), "--name", "my-os1")
    assert res.exit_code == 0, res.output
    sensor = get_sensor(out)
    assert sensor.name == "my-os1" and sensor.n_beams == n_rings and sensor.n_azimuth == 1024
    err = np.abs(np.asarray(sensor.elevation_deg) - alt)
    assert (err < 0.1).mean() >= 0.95, np.sort(err)[-5:]
    if order == "firing":
        return  # the pcap and the single frames below are read once, with the ring order
    # the pcap's own points and ring ids (--points: its metadata's tables left aside)
    res = _lidpm("sensors", "--from", str(pcap), "--points", "-o", str(tmp_path / "pcap_points.yaml"))
    assert res.exit_code == 0 and "measured from the points" in " ".join(res.output.split()), res.output
    from_pcap = get_sensor(tmp_path / "pcap_points.yaml")
    assert from_pcap.n_beams == n_rings
    assert (np.abs(np.asarray(from_pcap.elevation_deg) - alt) < 0.1).mean() >= 0.95
    # each frame on its own as well (the OS1-128's bottom rings see the road at one distance only)
    for k in range(n_frames):
        m = measure_sensor([(_points(npz, k, "ring"), None)])
        assert m.sensor.n_beams == n_rings
        assert (np.abs(np.asarray(m.sensor.elevation_deg) - alt) < 0.1).mean() >= 0.95


def test_rings_at_one_distance_take_their_neighbours_heights():
    """Cones ``z = rho tan_e + h`` with h linear in tan_e (an Ouster: 36 mm up, 16 mm out): rings whose points lie
    at one distance only (the road) still get their slope to 0.02 deg, where a height of 0 would miss by 0.3."""
    rng = np.random.default_rng(0)
    tan_e = np.tan(np.radians(np.linspace(10, -20, 16)))
    h = 0.036 - 0.016 * tan_e
    rho, z, row = [], [], []
    for k in range(16):
        r = rng.uniform(3, 40, 400) if k < 12 else np.full(400, 6.0) + rng.normal(0, 0.05, 400)
        rho.append(r)
        z.append(r * tan_e[k] + h[k] + rng.normal(0, 0.002, 400))
        row.append(np.full(400, k))
    fit = fit_rings(np.concatenate(rho), np.concatenate(z), np.concatenate(row), 16)
    assert fit.fitted[:12].all() and not fit.fitted[12:].any()
    err = np.degrees(np.abs(np.arctan(fit.tan_e) - np.arctan(tan_e)))
    assert err.max() < 0.02, err
    assert np.abs(fit.height - h).max() < 0.003


def test_bad_input_one_line_exit_2(shared_data, tmp_path):
    pcap, js, *_ = _rec(shared_data, "os1-32")
    not_ouster = tmp_path / "other.json"
    not_ouster.write_text(json.dumps({"lidar": "hdl64e"}))
    cases = [("--from", str(not_ouster)), ("--from", str(tmp_path / "missing.pcap")),
             ("--from", str(js), "-o", str(tmp_path / "sensor.txt")), ("hdl64e", "--from", str(js)),
             ("-o", str(tmp_path / "x.yaml"))]
    for args in cases:
        res = _lidpm("sensors", *args)
        assert res.exit_code == 2, (args, res.output)
        assert len(res.output.strip().splitlines()) == 1, (args, res.output)
    assert "other.json" in _lidpm("sensors", "--from", str(not_ouster)).output
    assert not (tmp_path / "sensor.txt").exists()
    # the listing and the built-in ones still work
    assert _lidpm("sensors").exit_code == 0 and "hdl64e" in _lidpm("sensors").output
    assert json.loads(_lidpm("sensors", "32beam").output)["name"] == "hdl32e"


def test_builtin_os1_128_is_the_recorded_unit(shared_data):
    """The registry's os1-128 is the shared OS1-128's vendor table (altitudes, azimuths, beam heights)."""
    from lidpm_data.formats.ouster import read_metadata
    from lidpm_data.sensors import SENSORS
    from lidpm_data.sensors.measure import ouster_sensor

    _, js, *_ = _rec(shared_data, "os1-128")
    vendor, builtin = ouster_sensor(read_metadata(js)), SENSORS["os1-128"]
    assert builtin.elevation_deg == vendor.elevation_deg and builtin.azimuth_offset_deg == vendor.azimuth_offset_deg
    np.testing.assert_allclose(builtin.beam_height_m, vendor.beam_height_m, atol=1e-9)
    assert builtin.n_azimuth == vendor.n_azimuth == 1024
    # the recorded scan resimulated as the built-in sensor: nearly every return comes back, each on its own ring
    from lidpm_data.readers import open_dataset
    from lidpm_data.sensors.resample import zbuffer

    scan = open_dataset(js.parent / "OS-1-128_v2.3.0_1024x10_lb_n3.pcap", "ouster").open("00").read(0)
    res = zbuffer(scan.xyz, builtin, surfel_radius=0.0)
    assert len(res.xyz) > 0.99 * len(scan)
    assert np.mean(res.row == scan.ring[res.source_index]) > 0.99
