"""ROS 1 bags, ROS 2 bags and MCAP files as one drive: the ``sensor_msgs/msg/PointCloud2`` messages of one topic.

Read through ``rosbags`` (pure Python; the optional extra ``pip install "lidpm[rosbag]"``): a ROS 1 ``.bag`` file, a
ROS 2 bag folder (``metadata.yaml`` beside ``.db3`` or ``.mcap`` storage files), or a plain ``.mcap`` (or ``.db3``)
file. Sequence ``00``; ``DriveInfo.name`` = the bag's name; scan ids 000000, 000001, ... in log-time order.

The topic: ``--topic``, or the bag's only PointCloud2 topic (several: refused, listing them). Each message is
decoded here from its own description, not a fixed layout: ``fields`` (name, byte offset, datatype 1-8 = int8
uint8 int16 uint16 int32 uint32 float32 float64, count), ``is_bigendian``, ``point_step`` (bytes per point, any
padding between and after fields), ``row_step`` (bytes per row: padding after each row of an organised cloud) and
``height`` x ``width`` points. Fields used: x, y, z (metres, the message's frame: the lidar's), and where present
intensity, ring / channel (the laser id) and t / time / timestamp (per-point time in any common unit, read by
:func:`~lidpm_data.formats.pointio.cloud_from_fields`: seconds since the middle of the scan's time span). Points
with a non-finite x, y or z (an organised cloud's empty pixels) are dropped.

``Drive.stamps``: the header stamps (s; drivers stamp the sweep's start or end, so they set the scan period, not
the time the points' times count from). No poses: bags carry none a reader can trust without the robot's frame
tree (``/tf`` is not read): ``build --poses kiss-icp`` estimates them.

The drive is small and picklable: the bag's path, the topic and per scan the message's log time (ns) and its
rank among the topic's messages logged at that time; :meth:`RosbagDrive.read` re-opens the bag. rosbags reads local
files only: a bag on object storage is fetched once per machine into the cache
(:func:`lidpm_data.storage.local_copy`) and read there.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import DataError
from ..formats.pointio import RING_NAMES, TIME_NAMES, cloud_from_fields
from ..storage import as_path, local_copy
from .base import Dataset, Drive, DriveInfo, Scan

NAME = "rosbag"
OPTIONS = ("topic",)
EXTRA = "rosbag"
PC2_TYPES = ("sensor_msgs/msg/PointCloud2", "sensor_msgs/PointCloud2")
#: PointField datatypes -> numpy scalar types (sensor_msgs/PointField constants)
DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
BAG_SUFFIXES = (".bag", ".mcap", ".db3")


def any_reader():
    """rosbags' ``AnyReader`` (a :class:`DataError` naming the extra when the package is missing)."""
    try:
        from rosbags.highlevel import AnyReader
    except ImportError:
        raise DataError(None, 'reading ROS bags and MCAP files needs the rosbags package: pip install '
                              '"lidpm[rosbag]"') from None
    return AnyReader


def detect(root) -> bool:
    """A ``.bag`` / ``.mcap`` / ``.db3`` file, or a ROS 2 bag folder (``metadata.yaml`` and storage files)."""
    root = as_path(root)
    try:
        if root.is_file():
            return root.name.lower().endswith(BAG_SUFFIXES)
        return root.is_dir() and (root / "metadata.yaml").is_file() and \
            any(p.name.endswith((".db3", ".mcap")) for p in root.iterdir())
    except OSError:
        return False


def decode_pointcloud2(where, msg) -> dict[str, np.ndarray]:
    """The named per-point columns of a PointCloud2 message (numpy; ``count`` > 1 fields as (N, count)), row-major
    over height x width; a message whose sizes disagree with its data is a :class:`DataError` naming ``where``."""
    height, width, step, row_step = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if int(f.datatype) not in DATATYPES:
            raise DataError(where, f"PointField {f.name!r} has datatype {f.datatype} (expected 1-8)")
        count = max(int(f.count), 1)
        if f.name in names or not f.name:
            continue  # a repeated or unnamed field: keep the first
        names.append(f.name)
        scalar = order + DATATYPES[int(f.datatype)]
        formats.append((scalar, (count,)) if count > 1 else scalar)
        offsets.append(int(f.offset))
    try:
        dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    except (ValueError, TypeError) as exc:
        raise DataError(where, f"PointCloud2 fields do not fit point_step {step} ({exc})") from None
    data = np.frombuffer(memoryview(msg.data), np.uint8) if not isinstance(msg.data, np.ndarray) else \
        msg.data.view(np.uint8).reshape(-1)
    n = height * width
    if n == 0:
        return {k: np.zeros(0, dtype[k].base) for k in names}
    if row_step < width * step or len(data) < row_step * (height - 1) + width * step:
        raise DataError(where, f"PointCloud2 data of {len(data)} bytes for {height} x {width} points of {step} bytes "
                               f"(row_step {row_step}): truncated")
    if row_step == width * step:
        rec = data[: n * step].view(dtype)
    else:  # padding after each row: cut it off row by row
        rows = np.lib.stride_tricks.as_strided(data, (height, width * step), (row_step, 1))
        rec = np.ascontiguousarray(rows).reshape(-1).view(dtype)
    return {k: rec[k].astype(rec[k].dtype.newbyteorder("="), copy=False) for k in names}


def scan_of_message(where, msg) -> Scan:
    """A :class:`Scan` of one PointCloud2 message (non-finite points dropped)."""
    cols = decode_pointcloud2(where, msg)
    for c in "xyz":
        if c not in cols or cols[c].ndim != 1:
            raise DataError(where, f"PointCloud2 without a scalar {c} field (fields: {', '.join(cols) or 'none'})")
    ok = np.isfinite(cols["x"]) & np.isfinite(cols["y"]) & np.isfinite(cols["z"])
    if not ok.all():
        cols = {k: v[ok] for k, v in cols.items()}
    cloud = cloud_from_fields(where, cols)
    return Scan(cloud.xyz, cloud.intensity, cloud.ring, cloud.time, cloud.label)


def _stamp(msg) -> float:
    st = msg.header.stamp
    return float(st.sec) + float(getattr(st, "nanosec", getattr(st, "nsec", 0))) * 1e-9


def _open_reader(path):
    AnyReader = any_reader()
    from rosbags.highlevel import AnyReaderError

    try:
        reader = AnyReader([path])
        reader.open()
    except (AnyReaderError, OSError, ValueError, KeyError, RuntimeError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        raise DataError(path, f"not a readable bag ({first})") from None
    return reader


def _bag_error(path, exc: Exception) -> DataError:
    first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
    return DataError(path, f"unreadable message data ({first})")


def _messages(path, reader, conns, **window):
    """``reader.messages`` with any storage error (a damaged chunk, a corrupt sqlite page) as a :class:`DataError`
    naming the bag."""
    it = reader.messages(connections=conns, **window)
    while True:
        try:
            item = next(it)
        except StopIteration:
            return
        except Exception as exc:  # noqa: BLE001 - rosbags' readers and their storage libraries raise their own
            raise _bag_error(path, exc) from None
        yield item


@dataclass
class RosbagDrive(Drive):
    """The PointCloud2 messages of one topic. Per scan: the log time (ns) and the rank among messages of the
    topic logged at that time."""

    topic: str = ""
    log_times: list[int] = field(default_factory=list)
    ranks: list[int] = field(default_factory=list)
    max_points: int = 1

    def read(self, i: int) -> Scan:
        reader = _open_reader(local_copy(self.path))
        try:
            conns = [c for c in reader.connections if c.topic == self.topic]
            t = self.log_times[i]
            hits = [(c, raw) for c, ts, raw in _messages(self.path, reader, conns, start=t, stop=t + 1)]
            if len(hits) <= self.ranks[i]:
                raise DataError(self.path, f"message {i} of {self.topic} (log time {t} ns) is gone")
            c, raw = hits[self.ranks[i]]
            try:
                msg = reader.deserialize(raw, c.msgtype)
            except Exception as exc:  # noqa: BLE001 - rosbags' serde errors: a damaged message
                raise _bag_error(self.path, exc) from None
        finally:
            reader.close()
        return scan_of_message(f"{self.path} ({self.topic} message {i})", msg)

    def point_bound(self) -> int:
        return self.max_points


def pointcloud_topics(reader) -> list[str]:
    return sorted({c.topic for c in reader.connections if c.msgtype in PC2_TYPES})


def open_dataset(root, sequences: list[str] | None = None, topic: str | None = None) -> Dataset:
    from ..formats import kitti

    root = as_path(root)
    found = kitti.select_sequences(["00"], sequences, root)
    reader = _open_reader(local_copy(root))
    try:
        topics = pointcloud_topics(reader)
        if topic is None:
            if not topics:
                others = sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections})
                raise DataError(root, "no sensor_msgs/msg/PointCloud2 topic (topics: "
                                      f"{', '.join(others) or 'none'})")
            if len(topics) > 1:
                raise DataError(root, f"{len(topics)} PointCloud2 topics ({', '.join(topics)}): name one with --topic")
            topic = topics[0]
        elif topic not in topics:
            raise DataError(root, f"no PointCloud2 topic {topic} (PointCloud2 topics: {', '.join(topics) or 'none'})")
        conns = [c for c in reader.connections if c.topic == topic]
        log_times, ranks, stamps, max_points, ring, time = [], [], [], 1, False, False
        for k, (c, t, raw) in enumerate(_messages(root, reader, conns)):
            try:
                msg = reader.deserialize(raw, c.msgtype)
            except Exception as exc:  # noqa: BLE001
                raise _bag_error(root, exc) from None
            ranks.append(ranks[-1] + 1 if log_times and log_times[-1] == t else 0)
            log_times.append(int(t))
            stamps.append(_stamp(msg))
            max_points = max(max_points, int(msg.height) * int(msg.width))
            if k == 0:
                names = {f.name for f in msg.fields}
                ring = bool(names & set(RING_NAMES))
                time = bool(names & set(TIME_NAMES))
    finally:
        reader.close()
    if not log_times:
        raise DataError(root, f"topic {topic} has no messages")
    info = DriveInfo(reader=NAME, name=root.name, pose_source="none (bags carry no poses; --poses kiss-icp)",
                     time_source="per point" if time else "none",
                     ring_source="file (ring field)" if ring else "recovered", label_source="none",
                     notes=(f"topic {topic}",))
    drive = RosbagDrive(sequence="00", scan_ids=[f"{i:06d}" for i in range(len(log_times))], info=info, path=root,
                        stamps=np.asarray(stamps, np.float64), topic=topic, log_times=log_times, ranks=ranks,
                        max_points=max_points)
    return Dataset(NAME, root, {s: drive for s in found})
