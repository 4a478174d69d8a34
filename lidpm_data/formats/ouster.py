"""Ouster lidar metadata and lidar data packets, decoded with numpy (no ouster-sdk).

The layouts follow Ouster's published sensor documentation ("Lidar Data Packet Format" of the firmware user
manuals) and the sdk's packet format tables:

- ``LEGACY`` (firmware 1.x and the default of 2.x): per column a 16-byte header (timestamp ns u64, measurement
  id u16, frame id u16, encoder count u32), ``pixels_per_column`` pixels of 12 bytes (range mm in the low 20 bits
  of a u32, reflectivity u16, signal u16, near-IR u16, 2 unused) and a u32 status (0xFFFFFFFF: valid).
- the profiles of firmware >= 2.x: a 32-byte packet header (packet type u16, frame id u16, ...), per column a
  12-byte header (timestamp ns u64, measurement id u16, status u16; bit 0 = valid) and the pixels, then a
  32-byte footer. Pixels: ``RNG19_RFL8_SIG16_NIR16`` 12 bytes (range mm low 19 bits of u32, reflectivity u8 at
  byte 4, signal u16 at 6, near-IR u16 at 8); ``RNG15_RFL8_NIR8`` 4 bytes (range low 15 bits of u16 in 8 mm
  units, reflectivity u8, near-IR u8); ``RNG19_RFL8_SIG16_NIR16_DUAL`` 16 bytes (first return: range low 19 bits
  of u32 at 0, reflectivity u8 at 3; second return at 4 and 7; signal u16 at 8; near-IR u16 at 12).

Range -> xyz is Ouster's published beam model (:func:`xyz_tables`): the ray of row ``i`` in the column of
measurement id ``m`` leaves the lidar at the encoder angle ``theta_e = 2 pi (1 - m / W)`` plus the beam's
azimuth offset, at the beam's altitude angle, from a beam origin ``lidar_origin_to_beam_origin_mm`` out from the
lidar axis; the lidar -> sensor transform of the metadata then moves it to the sensor frame. Output is metres
in the SENSOR frame, as the sdk's ``XYZLut`` gives it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from ..errors import DataError

DEFAULT_LIDAR_PORT = 7502
#: profile -> (pixel bytes, range field: (byte offset, bytes, mask, mm per unit), reflectivity (offset, bytes),
#: signal (offset, bytes) or None)
PROFILES: dict[str, tuple[int, tuple[int, int, int, int], tuple[int, int], tuple[int, int] | None]] = {
    "LEGACY": (12, (0, 4, 0x000FFFFF, 1), (4, 2), (6, 2)),
    "RNG19_RFL8_SIG16_NIR16": (12, (0, 4, 0x0007FFFF, 1), (4, 1), (6, 2)),
    "RNG15_RFL8_NIR8": (4, (0, 2, 0x7FFF, 8), (2, 1), None),
    "RNG19_RFL8_SIG16_NIR16_DUAL": (16, (0, 4, 0x0007FFFF, 1), (3, 1), (8, 2)),
}
PACKET_HEADER, PACKET_FOOTER = 32, 32  # profile packets
LEGACY_COLUMN_HEADER, LEGACY_STATUS, COLUMN_HEADER = 16, 4, 12


@dataclass(frozen=True)
class OusterMeta:
    """What decoding and the beam model need from a sensor's metadata json (angles in degrees, lengths in mm
    as the metadata states them; transforms 4 x 4 row-major)."""

    prod_line: str
    altitude_deg: tuple[float, ...]  # per row, top beam first
    azimuth_deg: tuple[float, ...]
    beam_to_lidar: tuple[float, ...]  # 16 values, translation in mm
    lidar_to_sensor: tuple[float, ...]  # 16 values, translation in mm
    columns_per_frame: int
    columns_per_packet: int
    pixels_per_column: int
    column_window: tuple[int, int]
    pixel_shift_by_row: tuple[int, ...]
    profile: str
    lidar_port: int
    lidar_mode: str
    firmware: str = ""

    @property
    def column_bytes(self) -> int:
        pixel = PROFILES[self.profile][0]
        if self.profile == "LEGACY":
            return LEGACY_COLUMN_HEADER + pixel * self.pixels_per_column + LEGACY_STATUS
        return COLUMN_HEADER + pixel * self.pixels_per_column

    @property
    def packet_bytes(self) -> int:
        body = self.column_bytes * self.columns_per_packet
        return body if self.profile == "LEGACY" else PACKET_HEADER + body + PACKET_FOOTER

    @property
    def window_columns(self) -> int:
        """Columns the sensor sends per frame (its azimuth window, inclusive at both ends)."""
        lo, hi = self.column_window
        return (hi - lo) % self.columns_per_frame + 1

    @property
    def frequency_hz(self) -> float | None:
        try:
            return float(self.lidar_mode.split("x")[1])
        except (IndexError, ValueError):
            return None


def _get(d: dict, *paths: str, default=None):
    """The first of the dotted ``paths`` present in ``d`` (metadata of firmware 2.x is flat; the sdk's newer
    format nests the same fields under sensor_info, beam_intrinsics, lidar_data_format, config_params)."""
    for p in paths:
        v = d
        for k in p.split("."):
            v = v.get(k) if isinstance(v, dict) else None
            if v is None:
                break
        if v is not None:
            return v
    return default


def parse_metadata(data: dict, where=None) -> OusterMeta:
    """:class:`OusterMeta` of a parsed metadata json (a :class:`DataError` naming ``where`` when it is not
    Ouster sensor metadata or misses a field decoding needs)."""
    if not isinstance(data, dict):
        raise DataError(where, "not Ouster sensor metadata (the json is not an object)")
    alt = _get(data, "beam_altitude_angles", "beam_intrinsics.beam_altitude_angles")
    azi = _get(data, "beam_azimuth_angles", "beam_intrinsics.beam_azimuth_angles")
    fmt = _get(data, "data_format", "lidar_data_format")
    if alt is None or azi is None or not isinstance(fmt, dict):
        raise DataError(where, "not Ouster sensor metadata (no beam_altitude_angles / beam_azimuth_angles / "
                               "data_format)")
    try:
        h = int(fmt["pixels_per_column"])
        w = int(fmt["columns_per_frame"])
        cpp = int(fmt["columns_per_packet"])
        window = tuple(int(v) for v in fmt.get("column_window", (0, w - 1)))
        shift = tuple(int(v) for v in fmt.get("pixel_shift_by_row", [0] * h))
        alt = tuple(float(v) for v in alt)
        azi = tuple(float(v) for v in azi)
        origin = float(_get(data, "lidar_origin_to_beam_origin_mm",
                            "beam_intrinsics.lidar_origin_to_beam_origin_mm", default=0.0))
        bt = _get(data, "beam_to_lidar_transform", "beam_intrinsics.beam_to_lidar_transform")
        if bt is None:
            bt = np.eye(4)
            bt[0, 3] = origin
        bt = tuple(float(v) for v in np.asarray(bt, np.float64).reshape(16))
        lts = _get(data, "lidar_to_sensor_transform", "lidar_intrinsics.lidar_to_sensor_transform",
                   default=np.eye(4))
        lts = tuple(float(v) for v in np.asarray(lts, np.float64).reshape(16))
        profile = str(_get(fmt, "udp_profile_lidar", default=None) or
                      _get(data, "config_params.udp_profile_lidar", default="LEGACY")).upper()
        profile = profile.removeprefix("PROFILE_")
        port = int(_get(data, "udp_port_lidar", "config_params.udp_port_lidar", default=DEFAULT_LIDAR_PORT) or
                    DEFAULT_LIDAR_PORT)
        mode = str(_get(data, "lidar_mode", "config_params.lidar_mode", default=""))
        prod = str(_get(data, "prod_line", "sensor_info.prod_line", default="ouster"))
        firmware = str(_get(data, "build_rev", "sensor_info.build_rev", default=""))
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(where, f"Ouster metadata with a missing or malformed field: {exc}") from None
    if profile not in PROFILES:
        raise DataError(where, f"udp_profile_lidar {profile} is not supported (supported: {', '.join(PROFILES)})")
    if len(alt) != h or len(azi) != h or len(shift) != h or h < 1 or w < 1 or cpp < 1:
        raise DataError(where, f"Ouster metadata tables do not match pixels_per_column {h}")
    return OusterMeta(prod, alt, azi, bt, lts, w, cpp, h, (window[0], window[1]), shift, profile, port, mode,
                      firmware)


def read_metadata(path) -> OusterMeta:
    """:func:`parse_metadata` of a metadata json file (a local Path or RemotePath)."""
    try:
        data = json.loads(path.read_bytes())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(path, f"not Ouster sensor metadata (not json: {exc})") from None
    return parse_metadata(data, path)


# ----------------------------------------------------------------------------- packets
@dataclass(frozen=True)
class Columns:
    """The columns of a run of lidar packets, in packet order (the order they were measured): per column its
    frame id, measurement id, timestamp (ns) and validity; per pixel (column, row) the range (mm, 0 = no
    return), reflectivity and signal (None where the profile has none)."""

    frame_id: np.ndarray  # (C,) int64
    measurement_id: np.ndarray  # (C,) int64
    timestamp_ns: np.ndarray  # (C,) uint64
    valid: np.ndarray  # (C,) bool
    range_mm: np.ndarray  # (C, H) uint32
    reflectivity: np.ndarray  # (C, H) uint16
    signal: np.ndarray | None  # (C, H) uint16


def _field(block: np.ndarray, offset: int, nbytes: int) -> np.ndarray:
    """Little-endian unsigned integers of ``nbytes`` at ``offset`` of the last axis of a uint8 block."""
    raw = np.ascontiguousarray(block[..., offset:offset + nbytes])
    return raw.view({1: np.uint8, 2: "<u2", 4: "<u4", 8: "<u8"}[nbytes])[..., 0]


def packet_frame_ids(meta: OusterMeta, payload: bytes) -> int:
    """The frame id of one lidar packet (LEGACY: that of its first column)."""
    at = 10 if meta.profile == "LEGACY" else 2
    return int.from_bytes(payload[at:at + 2], "little")


def decode_packets(meta: OusterMeta, payloads: list[bytes], where=None) -> Columns:
    """Decode lidar packets (each exactly :attr:`OusterMeta.packet_bytes` long) into their columns."""
    size, h, cpp = meta.packet_bytes, meta.pixels_per_column, meta.columns_per_packet
    bad = [len(p) for p in payloads if len(p) != size]
    if bad:
        raise DataError(where, f"lidar packets of {bad[0]} bytes where the metadata's {meta.profile} profile "
                               f"({cpp} columns of {h} pixels) makes {size}: wrong metadata for this recording?")
    buf = np.frombuffer(b"".join(payloads), np.uint8).reshape(len(payloads), size)
    pixel, (r_at, r_n, r_mask, r_unit), (f_at, f_n), sig = PROFILES[meta.profile]
    if meta.profile == "LEGACY":
        cols = buf.reshape(len(payloads) * cpp, meta.column_bytes)
        ts, mid, fid = _field(cols, 0, 8), _field(cols, 8, 2), _field(cols, 10, 2)
        valid = _field(cols, meta.column_bytes - LEGACY_STATUS, 4) == 0xFFFFFFFF
        pix_at = LEGACY_COLUMN_HEADER
    else:
        cols = buf[:, PACKET_HEADER:PACKET_HEADER + cpp * meta.column_bytes].reshape(len(payloads) * cpp, -1)
        ts, mid, status = _field(cols, 0, 8), _field(cols, 8, 2), _field(cols, 10, 2)
        fid = np.repeat(_field(buf, 2, 2), cpp)
        valid = (status & 1).astype(bool)
        pix_at = COLUMN_HEADER
    pix = cols[:, pix_at:pix_at + pixel * h].reshape(len(cols), h, pixel)
    rng = (_field(pix, r_at, r_n).astype(np.uint32) & r_mask) * np.uint32(r_unit)
    refl = _field(pix, f_at, f_n).astype(np.uint16)
    signal = None if sig is None else _field(pix, *sig).astype(np.uint16)
    return Columns(fid.astype(np.int64), mid.astype(np.int64), ts.astype(np.uint64), valid, rng, refl, signal)


# ----------------------------------------------------------------------------- beam model
def xyz_tables(meta: OusterMeta) -> tuple[np.ndarray, np.ndarray]:
    """(direction, offset), each (W, H, 3) float64, indexed by measurement id then row: a pixel with range
    ``r`` (mm) is at ``(r * direction + offset) / 1000`` metres in the sensor frame (see the module docstring;
    the beam origin's offset along the ray is taken off the range, as Ouster's model does)."""
    w = meta.columns_per_frame
    theta_e = 2.0 * np.pi * (1.0 - np.arange(w) / w)[:, None]  # (W, 1)
    theta_a = -np.radians(np.asarray(meta.azimuth_deg))[None, :]  # (1, H)
    phi = np.radians(np.asarray(meta.altitude_deg))[None, :]
    bt = np.asarray(meta.beam_to_lidar, np.float64).reshape(4, 4)
    n = float(np.hypot(bt[0, 3], bt[2, 3]))
    az = theta_e + theta_a
    d = np.stack(np.broadcast_arrays(np.cos(az) * np.cos(phi), np.sin(az) * np.cos(phi),
                                     np.broadcast_to(np.sin(phi), az.shape)), axis=-1)
    o = np.stack(np.broadcast_arrays(np.cos(theta_e) * bt[0, 3], np.sin(theta_e) * bt[0, 3],
                                     np.full((1, 1), bt[2, 3])), axis=-1) - d * n
    t = np.asarray(meta.lidar_to_sensor, np.float64).reshape(4, 4)
    return d @ t[:3, :3].T, o @ t[:3, :3].T + t[:3, 3]


def beam_heights_m(meta: OusterMeta) -> np.ndarray:
    """Per row, the height (m, sensor frame) at which the row's ray, continued back to the lidar axis, meets it:
    the beam origin sits ``bt_x`` mm out from the axis, so ray points are at ``z = rho * tan(phi) + height`` with
    ``height = z_lidar_to_sensor + z_beam - bt_x * tan(phi)`` (the cone model of :class:`~lidpm_data.sensors.Sensor`;
    the small tilt of the beam's azimuth offset is neglected: under 0.1 mm)."""
    bt = np.asarray(meta.beam_to_lidar, np.float64).reshape(4, 4)
    t = np.asarray(meta.lidar_to_sensor, np.float64).reshape(4, 4)
    phi = np.radians(np.asarray(meta.altitude_deg))
    # the point at range r: z = (r - n) sin(phi) + bt_z, rho ~ (r - n) cos(phi) + bt_x (lidar frame); the
    # lidar -> sensor rotation of every Ouster keeps z (a turn about it), its translation lifts z
    return (t[2, 3] + bt[2, 3] - bt[0, 3] * np.tan(phi)) / 1000.0
