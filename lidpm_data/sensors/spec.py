"""Lidar beam patterns: a typed sensor spec and the registry of known sensors.

Elevation tables are in degrees, positive up, sorted top to bottom (row 0 = highest beam). Ring ids
written to output files follow the nuScenes convention, ring 0 = lowest beam (see :meth:`Sensor.ring_of_row`).
Sources: ros-drivers/velodyne calibration files, a measured nuScenes sweep (shared/docs/sensors.md) and one Ouster
OS1-128's metadata (shared/data/ouster).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..errors import DataError
from .dropmodel import RayDropModel
from .intensitymodel import IntensityModel

# HDL-64E stand-in: ros-drivers/velodyne 64e_utexas.yaml, vert_correction in degrees, sorted.
_HDL64E = [
    2.021, 1.680, 1.339, 0.999, 0.658, 0.318, -0.022, -0.362,
    -0.702, -1.042, -1.382, -1.722, -2.061, -2.401, -2.741, -3.080,
    -3.420, -3.759, -4.099, -4.439, -4.778, -5.118, -5.458, -5.798,
    -6.138, -6.478, -6.818, -7.158, -7.499, -7.839, -8.180, -8.521,
    -8.950, -9.464, -9.977, -10.490, -11.002, -11.514, -12.025, -12.536,
    -13.047, -13.557, -14.067, -14.577, -15.087, -15.596, -16.106, -16.615,
    -17.125, -17.634, -18.144, -18.558, -19.163, -19.673, -20.183, -20.693,
    -21.204, -21.715, -22.226, -22.738, -23.250, -23.763, -24.276, -24.711,
]
# HDL-32E (32db.yaml), uniform 4/3 deg step, to two decimals as in sensors.md 3.2.
_HDL32E = [
    10.67, 9.33, 8.00, 6.67, 5.33, 4.00, 2.67, 1.33,
    0.00, -1.33, -2.67, -4.00, -5.33, -6.67, -8.00, -9.33,
    -10.67, -12.00, -13.33, -14.67, -16.00, -17.33, -18.67, -20.00,
    -21.33, -22.67, -24.00, -25.33, -26.67, -28.00, -29.33, -30.67,
]
# nuScenes LIDAR_TOP: per-ring median elevation measured on a real sweep, ring 0 (lowest) to 31.
_NUSCENES_BOTTOM_UP = [
    -30.60, -29.31, -28.02, -26.68, -25.33, -24.02, -22.70, -21.37,
    -20.04, -18.70, -17.36, -16.03, -14.69, -13.34, -12.02, -10.69,
    -9.35, -8.01, -6.67, -5.34, -4.01, -2.68, -1.35, -0.02,
    1.31, 2.64, 3.97, 5.30, 6.63, 7.96, 9.28, 10.60,
]
# VLP-16 (VLP16db.yaml).
_VLP16 = [15, 13, 11, 9, 7, 5, 3, 1, -1, -3, -5, -7, -9, -11, -13, -15]
# VLP-32C (VeloView-VLP-32C.yaml), listed bottom to top in the source.
_VLP32C_BOTTOM_UP = [
    -25, -15.639, -11.31, -8.843, -7.254, -6.148, -5.333, -4.667,
    -4, -3.667, -3.333, -3, -2.667, -2.333, -2, -1.667,
    -1.333, -1, -0.667, -0.333, 0, 0.333, 0.667, 1,
    1.333, 1.667, 2.333, 3.333, 4.667, 7, 10.333, 15,
]

# Ouster OS1-128 (firmware 2.3.0, 1024x10): the beam_altitude_angles of one unit's metadata json (prod_pn
# 840-103575-06; ouster-sdk's test data, shared/data/ouster/OS-1-128_v2.3.0_1024x10.json), degrees, top to bottom.
_OS1_128_ALTITUDE = [
    20.95, 20.67, 20.36, 20.03, 19.73, 19.41, 19.11, 18.76, 18.47, 18.14, 17.82, 17.5, 17.19, 16.86, 16.53, 16.2,
    15.89, 15.56, 15.23, 14.9, 14.57, 14.23, 13.9, 13.57, 13.25, 12.91, 12.57, 12.22, 11.9, 11.55, 11.2, 10.87,
    10.54, 10.18, 9.84, 9.51, 9.15, 8.81, 8.47, 8.11, 7.78, 7.43, 7.08, 6.74, 6.39, 6.04, 5.7, 5.34, 4.98, 4.64,
    4.29, 3.93, 3.58, 3.24, 2.88, 2.53, 2.17, 1.82, 1.47, 1.12, 0.78, 0.41, 0.07, -0.28, -0.64, -0.99, -1.35, -1.7,
    -2.07, -2.4, -2.75, -3.11, -3.46, -3.81, -4.15, -4.5, -4.86, -5.22, -5.57, -5.9, -6.27, -6.61, -6.97, -7.3,
    -7.67, -8.01, -8.35, -8.69, -9.05, -9.38, -9.71, -10.07, -10.42, -10.76, -11.09, -11.43, -11.78, -12.12, -12.46,
    -12.78, -13.15, -13.46, -13.8, -14.12, -14.48, -14.79, -15.11, -15.46, -15.79, -16.12, -16.45, -16.76, -17.11,
    -17.44, -17.74, -18.06, -18.39, -18.72, -19.02, -19.32, -19.67, -19.99, -20.27, -20.57, -20.92, -21.22, -21.54,
    -21.82,
]
# ... and its beam_azimuth_angles (degrees; the beams of one column fire this far off the column's azimuth).
_OS1_128_AZIMUTH = [
    4.21, 1.41, -1.4, -4.22, 4.22, 1.41, -1.4, -4.23, 4.21, 1.4, -1.42, -4.2, 4.22, 1.41, -1.4, -4.23, 4.21, 1.41,
    -1.41, -4.21, 4.22, 1.4, -1.41, -4.2, 4.22, 1.42, -1.4, -4.2, 4.22, 1.41, -1.42, -4.21, 4.22, 1.41, -1.4, -4.21,
    4.2, 1.4, -1.4, -4.22, 4.21, 1.41, -1.41, -4.21, 4.22, 1.41, -1.4, -4.21, 4.21, 1.41, -1.4, -4.21, 4.2, 1.41,
    -1.4, -4.21, 4.2, 1.4, -1.41, -4.21, 4.22, 1.4, -1.4, -4.21, 4.22, 1.42, -1.4, -4.2, 4.2, 1.42, -1.4, -4.22,
    4.22, 1.41, -1.4, -4.2, 4.23, 1.41, -1.4, -4.2, 4.21, 1.41, -1.4, -4.21, 4.21, 1.41, -1.4, -4.21, 4.22, 1.41,
    -1.39, -4.21, 4.23, 1.41, -1.39, -4.22, 4.23, 1.4, -1.4, -4.2, 4.21, 1.41, -1.41, -4.2, 4.22, 1.42, -1.39, -4.22,
    4.24, 1.41, -1.41, -4.22, 4.23, 1.41, -1.39, -4.21, 4.23, 1.41, -1.39, -4.2, 4.23, 1.4, -1.39, -4.2, 4.22, 1.42,
    -1.39, -4.2,
]
# Its beam origins: 15.806 mm out from the lidar axis (lidar_origin_to_beam_origin_mm), the lidar 36.18 mm above the
# sensor origin (lidar_to_sensor_transform): beam k's ray meets the sensor axis at 36.18 - 15.806 tan(altitude_k) mm.
_OS1_128_HEIGHT = [(36.18 - 15.806 * float(np.tan(np.radians(a)))) / 1000.0 for a in _OS1_128_ALTITUDE]


class Sensor(BaseModel):
    """A spinning lidar: beam elevations, azimuth resolution and range limits."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    elevation_deg: tuple[float, ...] = Field(description="beam elevations, degrees, top to bottom")
    n_azimuth: int = Field(2048, gt=0, description="columns (firings) per revolution")
    min_range: float = Field(0.9, ge=0, description="metres")
    max_range: float = Field(120.0, gt=0, description="metres")
    mount_height: float = Field(1.73, description="sensor height above the road, metres")
    azimuth_offset_deg: tuple[float, ...] | None = Field(None, description="optional per-beam azimuth offsets")
    beam_height_m: tuple[float, ...] | None = Field(
        None, description="optional per-beam height of the laser's source above the sensor origin (m, top to "
                          "bottom): ray k starts at (0, 0, h_k), so its points seen from the origin climb toward "
                          "the beam's elevation with range (HDL-64E: 0.12-0.21 m)")
    mount_offset: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0),
        description="where resampling places this sensor: x, y, z of its origin in the source sensor's frame, "
        "metres (axes stay parallel to the source's); (0, 0, 0) = the source's own origin",
    )
    description: str = ""
    ray_drop: RayDropModel | None = Field(
        None, description="optional measured ray drop (lidpm_data.sensors.raydrop): per row x range bin the share of "
                          "rays that return nothing although a surface is there, times a factor per incidence bin")
    intensity: IntensityModel | None = Field(
        None, description="optional measured intensity (lidpm_data.sensors.intensitymodel): per range x incidence "
                          "bin the quantiles of the returns' intensity, in the scale of the data it was measured on; "
                          "resampling draws from it for points whose source has no intensity")

    @model_validator(mode="after")
    def _check(self) -> Sensor:
        el = np.asarray(self.elevation_deg)
        if len(el) == 0:
            raise ValueError("elevation_deg is empty")
        if np.any(np.diff(el) >= 0):
            raise ValueError("elevation_deg must be strictly decreasing (top to bottom)")
        if self.max_range <= self.min_range:
            raise ValueError("max_range must exceed min_range")
        if self.azimuth_offset_deg is not None and len(self.azimuth_offset_deg) != len(el):
            raise ValueError("azimuth_offset_deg needs one value per beam")
        if self.beam_height_m is not None and len(self.beam_height_m) != len(el):
            raise ValueError("beam_height_m needs one value per beam")
        if self.ray_drop is not None and self.ray_drop.n_rows != len(el):
            raise ValueError(f"ray_drop has {self.ray_drop.n_rows} rows for {len(el)} beams")
        if self.ray_drop is not None and self.ray_drop.blocked is not None \
                and self.ray_drop.n_azimuth != self.n_azimuth:
            raise ValueError(f"ray_drop's blocked cells are for {self.ray_drop.n_azimuth} columns, the sensor has "
                             f"{self.n_azimuth}")
        return self

    @property
    def n_beams(self) -> int:
        return len(self.elevation_deg)

    @property
    def azimuth_step_deg(self) -> float:
        return 360.0 / self.n_azimuth

    def beam_heights(self) -> np.ndarray:
        """Height of each row's laser source above the origin (m; zeros when the sensor models none)."""
        if self.beam_height_m is None:
            return np.zeros(self.n_beams)
        return np.asarray(self.beam_height_m, dtype=np.float64)

    def elevations_rad(self) -> np.ndarray:
        return np.deg2rad(np.asarray(self.elevation_deg, dtype=np.float64))

    def half_gaps_rad(self) -> tuple[np.ndarray, np.ndarray]:
        """Per row, half the gap to the beam above and to the beam below (radians). The outermost beams
        mirror their inner gap, so a point at most half a gap outside the field of view still has a row."""
        el = self.elevations_rad()
        if len(el) == 1:
            half = np.full(1, np.deg2rad(1.0))
            return half, half
        gap = -np.diff(el) / 2.0  # gap between row i and i+1
        above = np.concatenate([gap[:1], gap])
        below = np.concatenate([gap, gap[-1:]])
        return above, below

    def nearest_row(self, elevation_rad: np.ndarray) -> np.ndarray:
        """Row of the beam nearest to each elevation (radians); -1 where the nearest beam is further than half
        the local beam gap (only possible above the top or below the bottom beam). Computes in the input's
        float precision (float32 input stays float32, for speed)."""
        e = np.asarray(elevation_rad)
        dt = e.dtype if e.dtype in (np.float32, np.float64) else np.float64
        asc = self.elevations_rad()[::-1]  # ascending
        above, below = self.half_gaps_rad()
        mid = ((asc[1:] + asc[:-1]) / 2.0).astype(dt)
        row = (self.n_beams - 1 - np.searchsorted(mid, e.astype(dt, copy=False))).astype(np.int64)
        top, bottom = asc[-1] + above[0], asc[0] - below[-1]
        row[(e > top) | (e < bottom)] = -1
        return row

    def row_of_ring(self, ring: np.ndarray) -> np.ndarray:
        """Row index (0 = highest beam) of a ring id (0 = lowest beam)."""
        return (self.n_beams - 1 - np.asarray(ring)).astype(np.int64)

    def azimuths_rad(self) -> np.ndarray:
        """Column azimuths, radians, starting at +pi and turning clockwise seen from above (as KITTI)."""
        return np.pi - 2.0 * np.pi * (np.arange(self.n_azimuth) + 0.5) / self.n_azimuth

    def ring_of_row(self, row: np.ndarray) -> np.ndarray:
        """Ring id (0 = lowest beam) of a row index (0 = highest beam)."""
        return (self.n_beams - 1 - np.asarray(row)).astype(np.int32)

    def ray_directions(self) -> np.ndarray:
        """Unit directions (n_beams, n_azimuth, 3) in the sensor frame (x forward, y left, z up)."""
        el = self.elevations_rad()[:, None]
        az = self.azimuths_rad()[None, :]
        if self.azimuth_offset_deg is not None:
            az = az + np.deg2rad(np.asarray(self.azimuth_offset_deg))[:, None]
        c = np.cos(el)
        return np.stack(np.broadcast_arrays(c * np.cos(az), c * np.sin(az), np.sin(el)), axis=-1)


def _uniform(top: float, bottom: float, n: int) -> tuple[float, ...]:
    return tuple(float(v) for v in np.linspace(top, bottom, n))


def _builtin() -> dict[str, Sensor]:
    sensors = [
        Sensor(name="hdl64e", elevation_deg=tuple(_HDL64E), n_azimuth=2048, max_range=120.0,
               description="Velodyne HDL-64E (KITTI), 64e_utexas calibration as stand-in"),
        Sensor(name="hdl32e", elevation_deg=tuple(_HDL32E), n_azimuth=1084, max_range=100.0, mount_height=1.84,
               description="Velodyne HDL-32E (nuScenes LIDAR_TOP), 32db.yaml, 1084 firings/rev"),
        Sensor(name="nuscenes-top", elevation_deg=tuple(reversed(_NUSCENES_BOTTOM_UP)), n_azimuth=1084,
               max_range=100.0, mount_height=1.84,
               description="nuScenes LIDAR_TOP (HDL-32E), per-ring medians measured on a real sweep"),
        Sensor(name="vlp16", elevation_deg=tuple(float(v) for v in _VLP16), n_azimuth=1800, max_range=100.0,
               description="Velodyne VLP-16 (VLP16db.yaml), 0.2 deg azimuth"),
        Sensor(name="vlp32c", elevation_deg=tuple(float(v) for v in reversed(_VLP32C_BOTTOM_UP)),
               n_azimuth=1800, max_range=200.0, description="Velodyne VLP-32C (VeloView-VLP-32C.yaml)"),
        Sensor(name="os1-64", elevation_deg=_uniform(16.367, -17.188, 64), n_azimuth=1024, max_range=120.0,
               description="Ouster OS1-64, uniform approximation of one unit's altitude table (no "
                           "OS1-64 metadata at hand)"),
        Sensor(name="os1-128", elevation_deg=tuple(_OS1_128_ALTITUDE), n_azimuth=1024, max_range=120.0,
               azimuth_offset_deg=tuple(_OS1_128_AZIMUTH), beam_height_m=tuple(_OS1_128_HEIGHT),
               description="Ouster OS1-128, one unit's metadata tables (beam altitudes, azimuths, origins)"),
        Sensor(name="kitti64-32", elevation_deg=tuple(_HDL64E[::2]), n_azimuth=2048, max_range=120.0,
               description="KITTI HDL-64E with every second beam kept (the 64 -> 32 row subsampling)"),
        Sensor(name="carla-default", elevation_deg=_uniform(10.0, -30.0, 32), n_azimuth=175, min_range=0.0,
               max_range=10.0, description="CARLA sensor.lidar.ray_cast defaults (32 uniform beams, 10 m)"),
    ]
    return {s.name: s for s in sensors}


SENSORS: dict[str, Sensor] = _builtin()
ALIASES: dict[str, str] = {
    "64beam": "hdl64e", "32beam": "hdl32e", "16beam": "vlp16", "kitti64->32": "kitti64-32", "nuscenes": "nuscenes-top",
}


def sensor_names() -> list[str]:
    return sorted(SENSORS) + sorted(ALIASES)


def get_sensor(name_or_path: str | Path) -> Sensor:
    """A registered sensor by name or alias, or a custom sensor from a ``.yaml``/``.json`` file."""
    key = str(name_or_path)
    if key.lower() in ALIASES:
        key = ALIASES[key.lower()]
    if key.lower() in SENSORS:
        return SENSORS[key.lower()]
    path = Path(key)
    if path.suffix.lower() in {".yaml", ".yml", ".json"}:
        return load_sensor_file(path)
    raise DataError(None, f"unknown sensor {key!r}; valid: {', '.join(sensor_names())} or a .yaml/.json file")


def _first_line(exc: Exception) -> str:
    """One line for a parse or validation error: pydantic's first problem as ``field: message``, else the
    first line of the message (YAML errors run over several lines)."""
    errors = getattr(exc, "errors", None)
    if callable(errors):
        try:
            errs = errors()
            err = errs[0]
            field = ".".join(str(p) for p in err.get("loc", ())) or "sensor"
            more = f" (and {len(errs) - 1} more)" if len(errs) > 1 else ""
            return f"{field}: {err['msg']}{more}"
        except Exception:  # noqa: BLE001 - fall back to the message
            pass
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return " ".join(lines[:1] + [ln for ln in lines[1:2] if ln.startswith("in ")]) or type(exc).__name__


def load_sensor_file(path: Path) -> Sensor:
    """Read a custom sensor: the fields of :class:`Sensor`; ``fov_up``/``fov_down``/``n_beams`` may
    replace ``elevation_deg`` for uniform spacing."""
    if not path.is_file():
        raise DataError(path, "sensor file does not exist")
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(path.read_text())
        else:
            import yaml

            data = yaml.safe_load(path.read_text())
    except Exception as exc:  # noqa: BLE001 - any parse failure is a bad file
        raise DataError(path, f"cannot parse sensor file: {_first_line(exc)}") from None
    if not isinstance(data, dict):
        raise DataError(path, "sensor file must hold a mapping of sensor fields")
    if "elevation_deg" not in data and {"fov_up", "fov_down", "n_beams"} <= set(data):
        data["elevation_deg"] = _uniform(float(data.pop("fov_up")), float(data.pop("fov_down")),
                                         int(data.pop("n_beams")))
    data.setdefault("name", path.stem)
    try:
        return Sensor(**data)
    except Exception as exc:  # pydantic ValidationError
        raise DataError(path, f"invalid sensor spec: {_first_line(exc)}") from None
