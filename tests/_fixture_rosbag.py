"""A synthetic SemanticKITTI drive written as ``sensor_msgs/msg/PointCloud2`` messages in ROS 1 bags, ROS 2 bags
(sqlite3 or MCAP storage) and plain ``.mcap`` files, with rosbags' own writers and typestores.

PointCloud2 as sensor_msgs documents it: ``fields`` (name, byte offset, datatype 1-8 = INT8 UINT8 INT16 UINT16
INT32 UINT32 FLOAT32 FLOAT64, count), ``point_step`` bytes per point, ``row_step`` bytes per row, ``height`` rows
of ``width`` points (height 1: unorganised), ``is_bigendian``, ``is_dense`` (False: invalid points are NaN) and
``data``. Two driver-like layouts:

- ``velodyne``: x y z intensity float32 at 0 4 8 12, ring uint16 at 16, time float32 s since the sweep began at
  18 (point_step 22), unorganised (height 1);
- ``ouster``: x y z float32 at 0 4 8 (4 padding bytes), intensity float32 at 16, t uint32 ns since the frame
  began at 20, reflectivity uint16 at 24, ring uint16 at 26 (point_step 32); organised as the range image
  (height = beams, width = columns) with NaN where no return, and 8 padding bytes at the end of every row.

Each point's column (its time within the sweep: ``(col + 0.5) / W`` of ``period``) and row (its ring) come from the
synthetic scanner's exact ray directions.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lidpm_data.formats import kitti

PC2 = "sensor_msgs/msg/PointCloud2"
START_NS = 1_700_000_000_000_000_000
PERIOD_NS = 100_000_000
DATATYPE = {np.dtype("int8"): 1, np.dtype("uint8"): 2, np.dtype("int16"): 3, np.dtype("uint16"): 4,
            np.dtype("int32"): 5, np.dtype("uint32"): 6, np.dtype("float32"): 7, np.dtype("float64"): 8}
LAYOUTS = {
    "velodyne": ([("x", 0, "f4"), ("y", 4, "f4"), ("z", 8, "f4"), ("intensity", 12, "f4"), ("ring", 16, "u2"),
                  ("time", 18, "f4")], 22),
    "ouster": ([("x", 0, "f4"), ("y", 4, "f4"), ("z", 8, "f4"), ("intensity", 16, "f4"), ("t", 20, "u4"),
                ("reflectivity", 24, "u2"), ("ring", 26, "u2")], 32),
}


def scan_pixels(xyz: np.ndarray, elevations_deg: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(row 0 = the highest beam, column) of each synthetic point from its direction (the scanner's azimuth
    convention: column c at pi - 2 pi (c + 0.5) / W)."""
    p = xyz.astype(np.float64)
    el = np.arcsin(p[:, 2] / np.linalg.norm(p, axis=1))
    row = np.argmin(np.abs(el[:, None] - np.radians(elevations_deg)[None]), axis=1)
    col = np.round((np.pi - np.arctan2(p[:, 1], p[:, 0])) / (2 * np.pi) * width - 0.5).astype(np.int64) % width
    return row, col


def world_scans(kitti_root: Path) -> tuple[list[dict], int, int]:
    """Per scan the fields a driver would publish (x, y, z, intensity, ring 0 = lowest beam, row, col, t_s since
    the sweep began), and the sensor's (beams, columns)."""
    seq = kitti.open_sequence(kitti_root, "00")
    meta = json.loads((Path(kitti_root) / "sequences" / "00" / "synth" / "config.json").read_text())
    el = np.asarray(meta["sensor"]["elevation_deg"], np.float64)
    width = int(meta["config"]["n_azimuth"] or meta["sensor"]["n_azimuth"])
    out = []
    for i in range(len(seq)):
        pts = seq.read_scan(i)
        row, col = scan_pixels(pts[:, :3], el, width)
        out.append({"xyz": pts[:, :3], "intensity": pts[:, 3], "row": row, "col": col,
                    "ring": len(el) - 1 - row, "t_s": (col + 0.5) / width * PERIOD_NS * 1e-9})
    return out, len(el), width


def encode(scan: dict, layout: str, beams: int, width: int, bigendian: bool = False) -> dict:
    """The PointCloud2 fields of one scan: (fields, point_step, row_step, height, width, data bytes)."""
    spec, step = LAYOUTS[layout]
    order = ">" if bigendian else "<"
    dtype = np.dtype({"names": [n for n, _, _ in spec], "formats": [order + f for _, _, f in spec],
                      "offsets": [o for _, o, _ in spec], "itemsize": step})
    values = {"x": scan["xyz"][:, 0], "y": scan["xyz"][:, 1], "z": scan["xyz"][:, 2], "intensity": scan["intensity"],
              "ring": scan["ring"], "time": scan["t_s"], "t": np.round(scan["t_s"] * 1e9),
              "reflectivity": np.round(scan["intensity"] * 255)}
    if layout == "velodyne":
        rec = np.zeros(len(scan["xyz"]), dtype)
        for n, _, _ in spec:
            rec[n] = values[n]
        height, w, row_step, data = 1, len(rec), step * len(rec), rec.tobytes()
    else:  # organised: every pixel, NaN where no return, padding after each row
        rec = np.zeros((beams, width), dtype)
        for n in ("x", "y", "z"):
            rec[n] = np.nan
        pixel_t = np.round((np.arange(width) + 0.5) / width * PERIOD_NS)
        rec["t"] = pixel_t[None, :]
        rec["ring"] = (beams - 1 - np.arange(beams))[:, None]
        for n, _, _ in spec:
            rec[n][scan["row"], scan["col"]] = values[n]
        pad = 8
        row_step = width * step + pad
        buf = np.zeros((beams, row_step), np.uint8)
        buf[:, : width * step] = rec.view(np.uint8).reshape(beams, width * step)
        height, w, data = beams, width, buf.tobytes()
    fields = [(n, o, DATATYPE[np.dtype(f)], 1) for n, o, f in spec]
    return {"fields": fields, "point_step": step, "row_step": row_step, "height": height, "width": w,
            "data": np.frombuffer(data, np.uint8), "is_bigendian": bigendian}


def message(typestore, enc: dict, stamp_ns: int, frame_id: str = "lidar"):
    """A PointCloud2 message object of ``typestore``."""
    types = typestore.types
    Header, Time = types["std_msgs/msg/Header"], types["builtin_interfaces/msg/Time"]
    PointField, PointCloud2 = types["sensor_msgs/msg/PointField"], types[PC2]
    fields = [PointField(name=n, offset=o, datatype=d, count=c) for n, o, d, c in enc["fields"]]
    stamp = Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
    ros1 = "seq" in Header.__dataclass_fields__  # ROS 1's Header has a sequence number
    header = Header(seq=0, stamp=stamp, frame_id=frame_id) if ros1 else Header(stamp=stamp, frame_id=frame_id)
    return PointCloud2(header=header, height=enc["height"], width=enc["width"], fields=fields,
                       is_bigendian=enc["is_bigendian"], point_step=enc["point_step"], row_step=enc["row_step"],
                       data=enc["data"], is_dense=False)


def write_bag(kitti_root: Path, out: Path, kind: str = "ros1", layout: str = "velodyne", topic: str = "/points",
              bigendian: bool = False, extra_topics: tuple[str, ...] = (), n_scans: int | None = None,
              clouds: bool = True) -> Path:
    """Write the drive as a bag: ``kind`` ``ros1`` (``out`` is the .bag file), ``ros2`` (a bag folder, sqlite3),
    ``ros2-mcap`` (a bag folder, MCAP storage) or ``mcap`` (the plain .mcap file taken out of such a folder).
    ``extra_topics``: more PointCloud2 topics with the same clouds; ``clouds`` False: a String topic only.
    Header stamps: START_NS + i * PERIOD_NS (the sweep's start); log times 30 ms later."""
    from rosbags.typesys import Stores, get_typestore

    scans, beams, width = world_scans(kitti_root)
    scans = scans[:n_scans] if n_scans else scans
    out = Path(out)
    if kind == "ros1":
        from rosbags.rosbag1 import Writer

        ts = get_typestore(Stores.ROS1_NOETIC)
        with Writer(out) as w:
            _write_all(w, ts, scans, layout, beams, width, bigendian, (topic, *extra_topics), clouds,
                       lambda m, t: ts.serialize_ros1(m, t))
        return out
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = get_typestore(Stores.ROS2_HUMBLE)
    folder = out.with_suffix("") if kind == "mcap" else out
    plugin = StoragePlugin.SQLITE3 if kind == "ros2" else StoragePlugin.MCAP
    with Writer(folder, version=9, storage_plugin=plugin) as w:
        _write_all(w, ts, scans, layout, beams, width, bigendian, (topic, *extra_topics), clouds,
                   lambda m, t: ts.serialize_cdr(m, t))
    if kind == "mcap":
        inner = next(folder.glob("*.mcap"))
        inner.rename(out)
        for p in folder.iterdir():
            p.unlink()
        folder.rmdir()
    return out


def _write_all(writer, ts, scans, layout, beams, width, bigendian, topics, clouds, serialize) -> None:
    if not clouds:
        conn = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
        String = ts.types["std_msgs/msg/String"]
        for i in range(3):
            writer.write(conn, START_NS + i * PERIOD_NS, serialize(String(data=f"hello {i}"), "std_msgs/msg/String"))
        return
    conns = [writer.add_connection(t, PC2, typestore=ts) for t in topics]
    for i, scan in enumerate(scans):
        stamp = START_NS + i * PERIOD_NS
        raw = serialize(message(ts, encode(scan, layout, beams, width, bigendian), stamp), PC2)
        for conn in conns:
            writer.write(conn, stamp + 30_000_000, raw)
