"""An Ouster recording: a ``.pcap`` capture of the sensor's UDP stream and its metadata ``.json``, as one drive.

Decoded here with numpy and the standard library (:mod:`lidpm_data.formats.pcap`,
:mod:`lidpm_data.formats.ouster`), not with ouster-sdk: the sdk pins versions of click, rosbags, flask and
pytest-asyncio that lidpm's own dependencies exclude. The decoding is checked point for point against the
sdk's (ouster-sdk 1.0.1 ``XYZLut``) on real OS1-32 and OS1-128 recordings (tests/test_reader_ouster.py).

Input: the ``.pcap`` (its metadata: the ``.json`` of the same stem beside it, else the one whose stem the pcap's
name starts with, else the only ``.json`` there; the reader option ``metadata`` names it:
``open_dataset(pcap, "ouster", metadata=FILE)``, ``lidpm-data sensors --from PCAP --metadata FILE``), or a folder
holding one ``.pcap``. Lidar packets are the UDP datagrams to the metadata's lidar port (default 7502); IMU
packets are skipped. Each frame id is one scan (incomplete frames, at the ends of a capture, are kept and noted).

Per scan: xyz in metres in the SENSOR frame (Ouster's beam model, as the sdk's ``XYZLut`` gives it), in firing
order (column by column as measured, each column's rows top to bottom: the file's natural order); ``ring`` = the
row of the beam (0 = top beam = row 0 of the sdk's destaggered image); ``intensity`` = reflectivity; ``time`` =
the column timestamp in seconds since the scan's pose time, which is the middle of the frame's first and last
column timestamps (``Drive.stamps``: those pose times, sensor clock, s). Pixels with range 0 (no return) and
columns marked invalid are dropped.

Poses: a pcap has none (``build --poses kiss-icp`` estimates them); a KITTI-format poses file (one 3 x 4
row-major pose per frame, one line per frame) beside the pcap as ``<stem>_poses_kitti.txt`` /
``<stem>_poses.txt`` or named with the reader option ``poses`` is used, moved to the first pose's frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import DataError
from ..formats import ouster
from ..formats.kitti import read_poses
from ..formats.pcap import datagrams
from ..storage import as_path
from .base import Dataset, Drive, DriveInfo, Scan, relative_to_first

NAME = "ouster"
OPTIONS = ("metadata", "poses")


@dataclass(frozen=True)
class Frame:
    """Where one frame lies in the capture: its frame id, the byte range of its packets' records, its column
    count and its first and last column timestamps (ns)."""

    frame_id: int
    first: int
    end: int
    columns: int
    t0_ns: int
    t1_ns: int

    @property
    def pose_time(self) -> float:
        """The scan's pose time: the middle of its first and last column timestamps (s, sensor clock)."""
        return (self.t0_ns + self.t1_ns) / 2e9


# ----------------------------------------------------------------------------- finding the files
def find_pcap(root):
    """The capture of a root: the ``.pcap`` itself, or the only ``.pcap`` directly in a folder."""
    if root.is_file():
        if not root.name.lower().endswith(".pcap"):
            raise DataError(root, "not a .pcap capture (the ouster reader takes a .pcap or a folder with one)")
        return root
    found = sorted((p for p in root.iterdir() if p.name.lower().endswith(".pcap") and p.is_file()),
                   key=lambda p: p.name)
    if len(found) != 1:
        raise DataError(root, f"{len(found)} .pcap files here: the ouster reader takes one (name the .pcap)")
    return found[0]


def find_metadata(pcap):
    """The metadata json of a capture: same stem, else the longest json stem the pcap's name starts with (a
    recording ``X_part2.pcap`` of ``X.json``), else the only json beside it."""
    jsons = [p for p in pcap.parent.iterdir() if p.name.lower().endswith(".json") and p.is_file()]
    stem = pcap.name[: -len(".pcap")]
    for p in jsons:
        if p.name[: -len(".json")] == stem:
            return p
    prefixed = [p for p in jsons if stem.startswith(p.name[: -len(".json")])]
    if prefixed:
        return max(prefixed, key=lambda p: len(p.name))
    if len(jsons) == 1:
        return jsons[0]
    raise DataError(pcap, f"no metadata json found for it ({len(jsons)} .json beside it, none named "
                          f"{stem}.json): name it with --metadata")


def find_poses(pcap):
    """A KITTI-format poses file beside the capture (``<stem>_poses_kitti.txt`` or ``<stem>_poses.txt``)."""
    stem = pcap.name[: -len(".pcap")]
    for name in (f"{stem}_poses_kitti.txt", f"{stem}_poses.txt"):
        p = pcap.parent / name
        if p.is_file():
            return p
    return None


# ----------------------------------------------------------------------------- indexing and decoding
def index_frames(pcap, meta: ouster.OusterMeta) -> list[Frame]:
    """One pass over the capture: the frames of its lidar packets, in order (a new frame begins where the frame
    id changes; a packet of the frame before that arrives late joins it). A :class:`DataError` when the capture
    is unreadable, truncated or has no lidar packets."""
    frames: list[dict] = []
    other = 0
    with pcap.open("rb") as f:
        for d in datagrams(f, pcap):
            if d.dst_port != meta.lidar_port:
                other += 1
                continue
            cols = ouster.decode_packets(meta, [d.payload], pcap)
            fid = int(cols.frame_id[0])
            ts = cols.timestamp_ns[cols.valid]
            if len(frames) >= 2 and frames[-2]["frame_id"] == fid and frames[-1]["frame_id"] != fid:
                fr = frames[-2]  # a late packet of the frame before (UDP reordering): its range grows over it
            else:
                if not frames or frames[-1]["frame_id"] != fid:
                    frames.append({"frame_id": fid, "first": d.first, "end": d.end, "columns": 0, "t0": None,
                                   "t1": None})
                fr = frames[-1]
            fr["end"], fr["columns"] = d.end, fr["columns"] + int(cols.valid.sum())
            if len(ts):
                fr["t0"] = int(ts.min()) if fr["t0"] is None else min(fr["t0"], int(ts.min()))
                fr["t1"] = int(ts.max()) if fr["t1"] is None else max(fr["t1"], int(ts.max()))
    frames = [fr for fr in frames if fr["columns"]]
    if not frames:
        raise DataError(pcap, f"no lidar packets (UDP to port {meta.lidar_port}, {meta.packet_bytes} bytes) with a "
                              f"valid column in the capture ({other} other datagrams)")
    return [Frame(fr["frame_id"], fr["first"], fr["end"], fr["columns"], fr["t0"], fr["t1"]) for fr in frames]


def frame_columns(pcap, meta: ouster.OusterMeta, frame: Frame) -> ouster.Columns:
    """The valid columns of one frame, in the order they were measured."""
    with pcap.open("rb") as f:
        payloads = [d.payload for d in datagrams(f, pcap, frame.first, frame.end) if d.dst_port == meta.lidar_port]
    cols = ouster.decode_packets(meta, payloads, pcap)
    keep = cols.valid & (cols.frame_id == frame.frame_id)
    return ouster.Columns(cols.frame_id[keep], cols.measurement_id[keep], cols.timestamp_ns[keep], cols.valid[keep],
                          cols.range_mm[keep], cols.reflectivity[keep],
                          None if cols.signal is None else cols.signal[keep])


def scan_of_columns(meta: ouster.OusterMeta, cols: ouster.Columns, pose_time: float,
                    tables: tuple[np.ndarray, np.ndarray] | None = None) -> Scan:
    """The scan of a frame's columns: the returns (range > 0) column by column, rows top to bottom; xyz in
    metres in the sensor frame, ring = row, intensity = reflectivity, time = column time - ``pose_time`` (s)."""
    direction, offset = ouster.xyz_tables(meta) if tables is None else tables
    mid = np.clip(cols.measurement_id, 0, meta.columns_per_frame - 1)
    c, r = np.nonzero(cols.range_mm > 0)  # row-major: column by column, rows in order
    rng = cols.range_mm[c, r].astype(np.float64)[:, None]
    xyz = (rng * direction[mid[c], r] + offset[mid[c], r]) / 1000.0
    t = cols.timestamp_ns[c].astype(np.float64) / 1e9 - pose_time
    return Scan(xyz.astype(np.float32), cols.reflectivity[c, r].astype(np.float32), r.astype(np.int16), t)


def beam_table(meta: ouster.OusterMeta):
    """The :class:`~lidpm_data.sensors.Sensor` of the metadata (:func:`lidpm_data.sensors.measure.ouster_sensor`),
    or None when its altitudes do not strictly decrease, which the Sensor model needs (rows = beams, top first)."""
    from ..sensors.measure import ouster_sensor

    try:
        return ouster_sensor(meta)
    except DataError:
        return None


@dataclass
class OusterDrive(Drive):
    """The frames of one capture; :meth:`read` decodes a frame from its byte range of the pcap."""

    meta: ouster.OusterMeta = None
    frames: tuple[Frame, ...] = ()

    def read(self, i: int) -> Scan:
        frame = self.frames[i]
        return scan_of_columns(self.meta, frame_columns(self.path, self.meta, frame), frame.pose_time)

    def point_bound(self) -> int:
        return max(fr.columns for fr in self.frames) * self.meta.pixels_per_column


def detect(root) -> bool:
    root = as_path(root)
    if root.is_file():
        return root.name.lower().endswith(".pcap")
    return root.is_dir() and sum(1 for p in root.iterdir() if p.name.lower().endswith(".pcap")) == 1


def open_dataset(root, sequences: list[str] | None = None, metadata=None, poses=None) -> Dataset:
    from ..formats.kitti import select_sequences

    root = as_path(root)
    pcap = find_pcap(root)
    meta_path = as_path(metadata) if metadata is not None else find_metadata(pcap)
    if not meta_path.is_file():
        raise DataError(meta_path, "metadata file does not exist")
    meta = ouster.read_metadata(meta_path)
    frames = index_frames(pcap, meta)
    notes = [f"metadata {meta_path.name}: {meta.prod_line} {meta.lidar_mode} {meta.profile}, lidar port "
             f"{meta.lidar_port}"]
    partial = sum(1 for fr in frames if fr.columns < meta.window_columns)
    if partial:
        notes.append(f"{partial} incomplete frames (fewer than {meta.window_columns} columns) kept")
    pose_path = as_path(poses) if poses is not None else find_poses(pcap)
    pose_array, pose_source = None, "none (pcap; --poses kiss-icp)"
    if pose_path is not None:
        if not pose_path.is_file():
            raise DataError(pose_path, "poses file does not exist")
        pose_array = read_poses(pose_path)
        if len(pose_array) != len(frames):
            raise DataError(pose_path, f"{len(pose_array)} poses for the {len(frames)} frames of {pcap.name}")
        pose_array = relative_to_first(pose_array)
        pose_source = f"dataset (KITTI poses file {pose_path.name})"
    table = beam_table(meta)
    if table is None:
        notes.append("beam altitudes not strictly decreasing: no beam table")
    info = DriveInfo(reader=NAME, name=pcap.name[: -len(".pcap")], pose_source=pose_source,
                     time_source="per point", ring_source="file (range-image rows)", label_source="none",
                     sensor=meta.prod_line, notes=tuple(notes))
    found = select_sequences(["00"], sequences, root)
    drives = {s: OusterDrive(sequence=s, scan_ids=[f"{i:06d}" for i in range(len(frames))], info=info, path=pcap,
                             pose_array=pose_array, stamps=np.array([fr.pose_time for fr in frames]),
                             beam_table=table, sources=[pcap] * len(frames), meta=meta, frames=tuple(frames))
              for s in found}
    return Dataset(NAME, root, drives)
