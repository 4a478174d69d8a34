"""The Ouster reader (pcap + metadata json, decoded without ouster-sdk) against the sdk's own decoding of the same
real recordings (``shared/data/ouster/*_decoded.npz``, ouster-sdk 1.0.1 ``XYZLut`` then ``destagger``)."""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest

from lidpm_data.errors import DataError
from lidpm_data.formats.pcap import GLOBAL_HEADER, datagrams
from lidpm_data.readers import detect_format, open_dataset
from lidpm_data.readers import ouster as reader

OS32 = ("OS-1-32-G_v2.1.1_1024x10", "OS-1-32-G_v2.1.1_1024x10", 1)
OS128 = ("OS-1-128_v2.3.0_1024x10_lb_n3", "OS-1-128_v2.3.0_1024x10", 3)


def _files(shared_data: Path, rec) -> tuple[Path, Path, np.lib.npyio.NpzFile]:
    folder = shared_data / "ouster"
    pcap, js = folder / f"{rec[0]}.pcap", folder / f"{rec[1]}.json"
    if not pcap.is_file():
        pytest.skip(f"{pcap} is not present")
    return pcap, js, np.load(folder / f"{rec[0]}_decoded.npz")


def _staggered(image: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """The sdk's destaggered (H, W, ...) image back in measured column order."""
    return np.stack([np.roll(image[r], -int(shift[r]), axis=0) for r in range(len(shift))])


@pytest.mark.parametrize("rec", [OS32, OS128], ids=["os1-32", "os1-128"])
def test_scans_match_the_sdk_decoding(shared_data, rec):
    pcap, js, npz = _files(shared_data, rec)
    drive = open_dataset(pcap, "ouster").open("00")
    assert len(drive) == rec[2] == len([k for k in npz.files if k.endswith("_frame_id")])
    assert drive.info.sensor == json.loads(js.read_text())["prod_line"]
    shift = npz["pixel_shift_by_row"]
    for k in range(len(drive)):
        frame = drive.frames[k]
        assert frame.frame_id == int(npz[f"frame{k}_frame_id"])
        cols = reader.frame_columns(pcap, drive.meta, frame)
        w, h = drive.meta.columns_per_frame, drive.meta.pixels_per_column
        assert np.array_equal(cols.measurement_id, np.arange(w))  # complete frames, measured in column order
        np.testing.assert_array_equal(cols.timestamp_ns, npz[f"frame{k}_column_timestamp_ns"])
        rng = _staggered(npz[f"frame{k}_range_mm"], shift)  # (H, W)
        np.testing.assert_array_equal(cols.range_mm.T, rng)
        scan = drive.read(k)
        # the sdk's points in firing order: column by column, rows top to bottom, returns only
        xyz = _staggered(npz[f"frame{k}_xyz"], shift).transpose(1, 0, 2)  # (W, H, 3)
        c, r = np.nonzero(rng.T > 0)
        assert len(scan) == len(c) > 0.25 * w * h
        assert np.abs(scan.xyz - xyz[c, r]).max() < 1e-3
        np.testing.assert_array_equal(scan.ring, r)  # ring = the destaggered row
        np.testing.assert_array_equal(np.linalg.norm(scan.xyz, axis=1) > 0, True)
        t_expect = npz[f"frame{k}_column_timestamp_ns"][c] / 1e9 - drive.stamps[k]
        np.testing.assert_allclose(scan.time, t_expect, atol=1e-9)
        assert abs(scan.time.min() + scan.time.max()) < 1e-6 and 0.09 < np.ptp(scan.time) < 0.1
    if len(drive) > 1:
        np.testing.assert_allclose(np.diff(drive.stamps), 0.1, atol=1e-3)


def test_beam_table_and_poses(shared_data):
    pcap, js, npz = _files(shared_data, OS128)
    drive = open_dataset(pcap.parent / pcap.name, "auto").open("00")
    assert detect_format(pcap) == "ouster"
    table = drive.beam_table
    np.testing.assert_allclose(table.elevation_deg, npz["beam_altitude_deg"])
    np.testing.assert_allclose(table.azimuth_offset_deg, npz["beam_azimuth_deg"])
    assert table.n_azimuth == 1024 and table.name == "OS-1-128"
    # the cone model's laser heights put every return on its beam's cone to within a millimetre's angle
    scan = drive.read(0)
    rho = np.hypot(scan.xyz[:, 0], scan.xyz[:, 1]).astype(np.float64)
    far = rho > 2.0
    z_model = rho * np.tan(table.elevations_rad()[scan.ring]) + table.beam_heights()[scan.ring]
    assert np.median(np.abs(scan.xyz[far, 2] - z_model[far])) < 1e-3
    # the KITTI poses beside the pcap: one per frame, the first the identity
    assert drive.info.pose_source.startswith("dataset")
    poses = drive.poses()
    assert poses.shape == (3, 4, 4)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    assert 0.1 < np.linalg.norm(poses[1, :3, 3] - poses[0, :3, 3]) < 0.5
    # small and picklable (paths, the metadata and each frame's byte range; no points): read again elsewhere
    import pickle

    blob = pickle.dumps(drive)
    assert len(blob) < 50_000
    np.testing.assert_array_equal(pickle.loads(blob).read(2).xyz, drive.read(2).xyz)
    assert drive.point_bound() >= max(len(drive.read(i)) for i in range(3))


def _write_pcap(path: Path, packets: list[tuple[float, bytes]], order: str = "<", nano: bool = False) -> None:
    """A classic pcap of Ethernet frames (byte order and timestamp unit as asked)."""
    magic = 0xA1B23C4D if nano else 0xA1B2C3D4
    out = [struct.pack(order + "IHHiIII", magic, 2, 4, 0, 0, 65535, 1)]
    for t, frame in packets:
        sec = int(t)
        frac = int(round((t - sec) * (1e9 if nano else 1e6)))
        out.append(struct.pack(order + "IIII", sec, frac, len(frame), len(frame)) + frame)
    path.write_bytes(b"".join(out))


def _ethernet(ip_packet: bytes, vlan: int | None) -> bytes:
    head = b"\x02" * 6 + b"\x04" * 6
    if vlan is not None:
        head += b"\x81\x00" + struct.pack(">H", vlan)
    return head + b"\x08\x00" + ip_packet


def _ip_fragments(payload: bytes, dport: int, ident: int, mtu: int = 1500) -> list[bytes]:
    """A UDP datagram as IPv4 packets of at most ``mtu`` bytes (fragments of 8-byte multiples)."""
    udp = struct.pack(">HHHH", 7502, dport, 8 + len(payload), 0) + payload
    step = (mtu - 20) // 8 * 8
    out = []
    for off in range(0, len(udp), step):
        part = udp[off:off + step]
        more = off + step < len(udp)
        flags = (0x2000 if more else 0) | (off // 8)
        out.append(struct.pack(">BBHHHBBH4s4s", 0x45, 0, 20 + len(part), ident, flags, 64, 17, 0,
                               bytes([10, 5, 5, 1]), bytes([10, 5, 5, 2])) + part)
    return out


def test_fragmented_vlan_big_endian_nanosecond_capture(shared_data, tmp_path):
    """The OS1-32 recording re-captured as an MTU-1500 network would carry it (each lidar packet in 5 IPv4
    fragments, the fragments of neighbouring packets interleaved, one arriving out of order), VLAN tagged,
    big-endian with nanosecond stamps: the same scan."""
    pcap, js, _ = _files(shared_data, OS32)
    with pcap.open("rb") as f:
        grams = list(datagrams(f, pcap))
    assert len(grams) == 64 and all(len(g.payload) > 1500 for g in grams)
    packets = []
    pieces = [_ip_fragments(g.payload, g.dst_port, ident=100 + i) for i, g in enumerate(grams)]
    for i in range(0, len(pieces), 2):  # interleave pairs, last fragment of the first before its third
        pair = pieces[i:i + 2]
        a = pair[0][:2] + pair[0][-1:] + pair[0][2:-1]
        merged = [x for ab in zip(a, pair[1], strict=True) for x in ab] if len(pair) == 2 else a
        packets += [(grams[i].time, _ethernet(p, vlan=7)) for p in merged]
    assert all(len(fr) <= 1500 + 18 for _, fr in packets)
    root = tmp_path / "rec"
    root.mkdir()
    _write_pcap(root / "capture.pcap", packets, order=">", nano=True)
    shutil.copy(js, root / "sensor.json")
    mine = open_dataset(root, "ouster").open("00")  # a folder: its only pcap, its only json
    ref = open_dataset(pcap, "ouster").open("00")
    a, b = mine.read(0), ref.read(0)
    np.testing.assert_array_equal(a.xyz, b.xyz)
    np.testing.assert_array_equal(a.ring, b.ring)
    np.testing.assert_array_equal(a.intensity, b.intensity)


def test_bad_input_is_one_error_naming_the_file(shared_data, tmp_path):
    pcap, js, _ = _files(shared_data, OS128)
    data = pcap.read_bytes()
    cut = tmp_path / "cut.pcap"
    cut.write_bytes(data[: len(data) // 2 + 7])
    shutil.copy(js, tmp_path / "cut.json")
    with pytest.raises(DataError, match="truncated") as err:
        open_dataset(cut, "ouster")
    assert err.value.path == cut
    # only the IMU datagrams (port 7503): no lidar packets
    with pcap.open("rb") as f:
        imu = [d for d in datagrams(f, pcap) if d.dst_port != 7502]
    assert imu
    no_lidar = tmp_path / "imu.pcap"
    no_lidar.write_bytes(data[:GLOBAL_HEADER] + b"".join(data[d.first:d.end] for d in imu))
    shutil.copy(js, tmp_path / "imu.json")
    with pytest.raises(DataError, match="no lidar packets") as err:
        open_dataset(no_lidar, "ouster")
    assert err.value.path == no_lidar
    # metadata that is not Ouster's
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(pcap, other / "rec.pcap")
    (other / "rec.json").write_text(json.dumps({"name": "hdl64e", "elevation_deg": [1, 0]}))
    with pytest.raises(DataError, match="not Ouster sensor metadata") as err:
        open_dataset(other / "rec.pcap", "ouster")
    assert err.value.path == other / "rec.json"
    # the wrong sensor's metadata: packet sizes disagree
    shutil.copy(shared_data / "ouster" / f"{OS32[1]}.json", other / "rec.json")
    with pytest.raises(DataError, match="lidar packets of 8448 bytes"):
        open_dataset(other / "rec.pcap", "ouster")


def test_check_command(shared_data, tmp_path):
    from typer.testing import CliRunner

    from pipelines.cli import app

    pcap, _, _ = _files(shared_data, OS128)
    res = CliRunner().invoke(app, ["check", str(pcap)], env={"COLUMNS": "250"})
    assert res.exit_code == 0, res.output
    out = " ".join(res.output.split())
    for text in ("ouster", "3", "per point", "file (range-image rows)", "OS-1-128", "KITTI poses"):
        assert text in out, text
    # a capture whose metadata lies elsewhere: named with --metadata, else one line saying so
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(pcap, alone / "rec.pcap")
    res = CliRunner().invoke(app, ["check", str(alone / "rec.pcap")], env={"COLUMNS": "250"})
    assert res.exit_code == 2 and "--metadata" in res.output and len(res.output.strip().splitlines()) == 1
    res = CliRunner().invoke(app, ["check", str(alone / "rec.pcap"), "--metadata",
                                   str(shared_data / "ouster" / f"{OS128[1]}.json")], env={"COLUMNS": "250"})
    assert res.exit_code == 0 and "OS-1-128" in res.output, res.output
    cut = tmp_path / "cut.pcap"
    cut.write_bytes(pcap.read_bytes()[:5000])
    shutil.copy(shared_data / "ouster" / f"{OS128[1]}.json", tmp_path / "cut.json")
    res = CliRunner().invoke(app, ["check", str(cut), "--format", "ouster"], env={"COLUMNS": "250"})
    assert res.exit_code == 2
    assert len(res.output.strip().splitlines()) == 1 and "cut.pcap" in res.output and "truncated" in res.output


def test_build_with_kitti_poses(shared_data, tmp_path):
    from _readertools import SMALL, build

    pcap, _, _ = _files(shared_data, OS128)
    st = build(pcap, tmp_path / "st.zarr", fmt="ouster", config=SMALL)
    assert st.n_scans("00") == 3
    drive = open_dataset(pcap, "ouster").open("00")
    np.testing.assert_allclose(st.poses("00"), drive.poses(), atol=1e-6)
    raw, _ = st.read_raw("00", 1)
    assert len(raw) == len(drive.read(1))


def _profile_packet(profile: str, frame_id: int, cols: list[tuple[int, int, bool, list, list, list]]) -> bytes:
    """One lidar packet of a firmware >= 2 profile, field by field as Ouster's packet format documents it:
    32-byte header (packet type 1, frame id), per column timestamp u64, measurement id u16, status u16 and the
    pixels, 32-byte footer. ``cols``: (timestamp ns, measurement id, valid, ranges mm, reflectivity, signal)."""
    out = bytearray(struct.pack("<HH", 1, frame_id) + bytes(28))
    for ts, mid, valid, rng, refl, sig in cols:
        out += struct.pack("<QHH", ts, mid, 1 if valid else 0)
        for r, f, s in zip(rng, refl, sig, strict=True):
            if profile == "RNG19_RFL8_SIG16_NIR16":
                out += struct.pack("<IBBHHH", r, f, 0, s, 7, 0)
            elif profile == "RNG19_RFL8_SIG16_NIR16_DUAL":  # second return: 1.5x as far, reflectivity 3
                out += struct.pack("<I", r | (f << 24)) + struct.pack("<I", (r * 3 // 2) | (3 << 24))
                out += struct.pack("<HHHH", s, s // 2, 7, 0)
            else:  # RNG15_RFL8_NIR8: range in 8 mm units
                out += struct.pack("<HBB", r // 8, f, 7)
    return bytes(out + bytes(32))


@pytest.mark.parametrize("profile", ["RNG19_RFL8_SIG16_NIR16", "RNG19_RFL8_SIG16_NIR16_DUAL", "RNG15_RFL8_NIR8"])
def test_profile_packets(shared_data, tmp_path, profile):
    """The OS1-32 frame re-encoded in another packet profile (one column in 50 marked invalid) reads back as the
    same points (first returns; RNG15 to its 8 mm steps), the invalid columns left out."""
    pcap, js, _ = _files(shared_data, OS32)
    ref_drive = open_dataset(pcap, "ouster").open("00")
    cols = reader.frame_columns(pcap, ref_drive.meta, ref_drive.frames[0])
    rng = cols.range_mm.astype(np.int64)
    if profile == "RNG15_RFL8_NIR8":
        rng = rng // 8 * 8
    refl = np.minimum(cols.reflectivity, 255).astype(np.int64)
    valid = np.arange(len(rng)) % 50 != 7
    packets = []
    for p in range(0, len(rng), 16):
        body = [(int(cols.timestamp_ns[c]), int(cols.measurement_id[c]), bool(valid[c]), rng[c].tolist(),
                 refl[c].tolist(), cols.signal[c].tolist()) for c in range(p, p + 16)]
        payload = _profile_packet(profile, 638, body)
        udp = struct.pack(">HHHH", 7502, 7502, 8 + len(payload), 0) + payload
        ip = struct.pack(">BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), p, 0, 64, 17, 0, bytes(4), bytes(4)) + udp
        packets.append((1.0 + p * 1e-4, _ethernet(ip, vlan=None)))
    root = tmp_path / profile
    root.mkdir()
    _write_pcap(root / "rec.pcap", packets)
    meta = json.loads(js.read_text())
    meta["data_format"]["udp_profile_lidar"] = profile
    (root / "rec.json").write_text(json.dumps(meta))
    drive = open_dataset(root / "rec.pcap", "ouster").open("00")
    got = reader.frame_columns(root / "rec.pcap", drive.meta, drive.frames[0])
    np.testing.assert_array_equal(got.measurement_id, cols.measurement_id[valid])
    np.testing.assert_array_equal(got.range_mm, rng[valid])
    np.testing.assert_array_equal(got.reflectivity, refl[valid])
    if profile != "RNG15_RFL8_NIR8":
        np.testing.assert_array_equal(got.signal, cols.signal[valid])
    scan, ref = drive.read(0), ref_drive.read(0)
    sel = (valid[:, None] & (rng > 0))[cols.range_mm > 0]  # which of the reference's points remain, in order
    assert len(scan) == sel.sum() < len(ref)
    err = np.abs(scan.xyz - ref.xyz[sel]).max()
    assert err == 0 if profile != "RNG15_RFL8_NIR8" else 0 < err < 0.008  # RNG15: ranges in 8 mm steps
    assert drive.info.notes[0].endswith(f"{profile}, lidar port 7502")


def test_a_late_packet_joins_its_frame(shared_data, tmp_path):
    """UDP reordering: the last packet of the first frame captured after the first packet of the next one."""
    pcap, js, _ = _files(shared_data, OS128)
    data = pcap.read_bytes()
    with pcap.open("rb") as f:
        grams = [d for d in datagrams(f, pcap) if d.dst_port == 7502]
    spans = [(d.first, d.end) for d in grams]
    spans[63], spans[64] = spans[64], spans[63]  # packets 0-63 are frame 1795
    late = tmp_path / "late.pcap"
    late.write_bytes(data[:GLOBAL_HEADER] + b"".join(data[a:b] for a, b in spans))
    shutil.copy(js, tmp_path / "late.json")
    mine, ref = open_dataset(late, "ouster").open("00"), open_dataset(pcap, "ouster").open("00")
    assert [f.frame_id for f in mine.frames] == [1795, 1796, 1797] and all(f.columns == 1024 for f in mine.frames)
    for i in range(3):
        a, b = mine.read(i), ref.read(i)
        np.testing.assert_array_equal(a.xyz, b.xyz)  # each frame's own packets are still in their order
        np.testing.assert_array_equal(a.time, b.time)
    np.testing.assert_array_equal(mine.stamps, ref.stamps)
