"""Reading a sequence of the store: poses, the arrays of a scan's stages (cut from their rows by the records'
counts) and the map (whole, by chunk, or by row ranges).

:class:`ScanReads` is that part of :class:`~lidpm_data.store.Store`."""

from __future__ import annotations

from collections.abc import Callable

from ..errors import DataError
from ..lazy import LazyModule
from . import layout
from .arrays import direct_layout, take_rows
from .layout import MAX_RINGS, RING_SOURCES, STAGE_LAYOUT

np = LazyModule("numpy")  # imported on first use: info reads JSON only


class ScanReads:
    """Part of :class:`~lidpm_data.store.Store`: the read API of a sequence's poses, scan stages and map."""

    def _init_scan_reads(self) -> None:
        self._poses: dict[str, np.ndarray] = {}
        self._motion_inputs: dict[str, tuple] = {}

    def poses(self, seq: str) -> np.ndarray:
        """(N, 4, 4) float64 lidar poses (read once per Store object; a copy)."""
        seq = self._seq(seq)
        if seq not in self._poses:
            self._poses[seq] = np.asarray(self._array(f"sequences/{seq}/poses")[:], dtype=np.float64)
        return self._poses[seq].copy()

    def stamps(self, seq: str) -> np.ndarray | None:
        """(N,) float64 seconds of each scan's pose time, or None (a drive without stamps, a store built before
        stamps were kept)."""
        seq = self._seq(seq)
        if self.loc.read_json(f"sequences/{seq}/stamps/zarr.json").get("node_type") != "array":
            return None
        return np.asarray(self._array(f"sequences/{seq}/stamps")[:], dtype=np.float64)

    def sweep_motion(self, seq: str, i: int) -> np.ndarray:
        """The sensor's motion over scan ``i``'s sweep (:func:`lidpm_data.drive.deskew.scan_motion`, at the mean
        velocity to its neighbours over the time between them where the store kept the scans' stamps)."""
        from ..drive.deskew import scan_motion

        seq, i = self._check_scan(seq, i)
        if seq not in self._motion_inputs:
            self._motion_inputs[seq] = (self.poses(seq), self.stamps(seq), self.scan_period(seq))
        poses, stamps, sweep = self._motion_inputs[seq]
        return scan_motion(poses, i, stamps, sweep)

    def calib_tr(self, seq: str) -> np.ndarray:
        """(4, 4) float64 velodyne -> camera Tr of ``seq`` (identity when the source had no calib.txt)."""
        return np.asarray(self._root[f"sequences/{self._seq(seq)}/calib_tr"][:], dtype=np.float64)

    def pose(self, seq: str, i: int) -> np.ndarray:
        seq, i = self._check_scan(seq, i)
        if seq not in self._poses:
            self.poses(seq)
        return self._poses[seq][i].copy()

    def read_stage(self, seq: str, i: int, stage: str, counts: dict | None = None) -> dict[str, np.ndarray]:
        """The arrays of one scan stage, ``{part: array}`` (e.g. crop: ``input_index``, ``gt_index``), cut from
        the stage's rows by ``counts`` (default: the record's; a task passes the counts it was given)."""
        if counts is None:
            counts = self._require_done(seq, i, stage).get("counts", {})
        sizes = self._part_sizes(stage, counts)
        out: dict[str, np.ndarray] = {}
        for name, (parts, _dtype, _kind, _cols) in STAGE_LAYOUT[stage].items():
            if not all(p in sizes for p in parts):
                continue
            rel = f"sequences/{seq}/{stage}/{name}"
            total = sum(sizes[p] for p in parts)
            row = self._read_row(rel, i, total)
            start = 0
            for p in parts:
                out[p] = row[start:start + sizes[p]]
                start += sizes[p]
        return out

    @staticmethod
    def _part_sizes(stage: str, counts: dict) -> dict[str, int]:
        if stage == "raw":
            n = int(counts.get("points", 0))
            sizes = {"points": n, "labels": n} if counts.get("labels", True) else {"points": n}
            if counts.get("time"):
                sizes["time"] = n
            return sizes
        if stage == "crop":
            return {"input_index": int(counts.get("input", 0)), "gt_index": int(counts.get("gt", 0))}
        return {k: int(counts[k]) for k in ("scan", "gt", "disc") if k in counts}

    def read_raw(self, seq: str, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        """The scan as ingested: float32 (N, 4) and uint32 labels (or None without labels)."""
        seq, i = self._check_scan(seq, i)
        d = self.read_stage(seq, i, "raw")
        labels = d.get("labels")
        return d["points"].astype(np.float32, copy=False), None if labels is None else labels.astype(np.uint32)

    def read_rings(self, seq: str, i: int, counts: dict | None = None):
        """The scan's recovered rings (:class:`lidpm_data.drive.rings.Rings`) as the build kept them (``counts``: the
        raw record's, default read from it), or None: a store made before rings were kept, or a scan whose rings
        could not be recovered."""
        from ..drive.rings import Beams, Rings

        seq, i = self._check_scan(seq, i)
        if counts is None:
            counts = self._require_done(seq, i, "raw").get("counts", {})
        k = int(counts.get("beams", 0))
        if not k:
            return None
        row = self._read_row(f"sequences/{seq}/raw/ring", i, int(counts["points"])).astype(np.int32)
        cone = self._read_row(f"sequences/{seq}/raw/beams", i, k).astype(np.float64)
        beams = Beams(np.ascontiguousarray(cone[:, 0]), np.ascontiguousarray(cone[:, 1]),
                      int(counts["ring_columns"]), RING_SOURCES[int(counts["ring_source"])])
        conf = {key: counts[name] / factor for name, key, factor in RING_CONFIDENCE if name in counts}
        return Rings(row, beams, bool(counts["ring_recorded"]), conf)

    def read_crop_index(self, seq: str, i: int) -> tuple[np.ndarray, np.ndarray]:
        seq, i = self._check_scan(seq, i)
        d = self.read_stage(seq, i, "crop")
        return d["input_index"].astype(np.int64), d["gt_index"].astype(np.int64)

    def read_input(self, seq: str, i: int) -> np.ndarray:
        """The cropped input scan, float32 (N, 3), lidar frame."""
        idx, _ = self.read_crop_index(seq, i)
        pts, _ = self.read_raw(seq, i)
        return np.ascontiguousarray(pts[idx, :3])

    def read_gt(self, seq: str, i: int) -> np.ndarray:
        """The ground-truth crop, float32 (M, 3), in the lidar frame of scan ``i``."""
        from ..geometry import to_lidar

        _, gidx = self.read_crop_index(seq, i)
        pts = take_rows(self._array(f"sequences/{seq}/map/points"), gidx)
        return to_lidar(pts, self.pose(seq, i))

    def read_samples(self, seq: str, i: int) -> dict[str, np.ndarray]:
        """``{"scan": (18000, 3), "gt": (180000, 3), "disc": (1000, 3)}`` float32, lidar frame."""
        seq, i = self._check_scan(seq, i)
        d = self.read_stage(seq, i, "sample")
        return {k: np.ascontiguousarray(d[k], dtype=np.float32) for k in ("scan", "gt", "disc")}

    def read_map(self, seq: str) -> tuple[np.ndarray, np.ndarray]:
        """The static map of ``seq``: float32 (M, 3) world points and uint16 (M,) raw semantic ids."""
        seq = self._seq(seq)
        if not self.map_record(seq).get("done"):
            raise DataError(self.path, f"sequence {seq}: map not built")
        return (np.asarray(self._array(f"sequences/{seq}/map/points")[:], np.float32),
                np.asarray(self._array(f"sequences/{seq}/map/labels")[:], np.uint16))

    def read_map_intensity(self, seq: str, rows: np.ndarray | None = None) -> np.ndarray | None:
        """The map points' intensities (all, or ``rows``), or None for a map built without them."""
        seq = self._seq(seq)
        rel = f"sequences/{seq}/map/intensity"
        if not self.loc.exists(f"{rel}/zarr.json"):
            return None
        arr = self._array(rel)
        return np.asarray(arr[:] if rows is None else take_rows(arr, np.asarray(rows, np.int64)), np.float32)

    def map_index(self, seq: str):
        from ..geometry import CellIndex

        seq = self._seq(seq)
        return CellIndex(float(self.map_record(seq)["cell"]),
                         np.asarray(self._array(f"sequences/{seq}/map/cell_keys")[:]),
                         np.asarray(self._array(f"sequences/{seq}/map/cell_offsets")[:]))

    def map_chunk(self, seq: str, k: int) -> np.ndarray:
        """Rows ``k * MAP_CHUNK`` to ``(k + 1) * MAP_CHUNK`` of the map's points: one stored chunk, decoded
        straight from its object when it has the layout the build writes (else read through zarr)."""
        import numcodecs

        seq = self._seq(seq)
        rel = f"sequences/{seq}/map/points"
        meta = self.loc.read_json(f"{rel}/zarr.json")
        n, size = int(meta["shape"][0]), layout.MAP_CHUNK
        lo, hi = k * size, min((k + 1) * size, n)
        data = None
        if direct_layout(meta, [size, 3]) and meta.get("data_type") == "float32" and 0 <= lo < hi:
            data = self.loc.read_bytes(f"{rel}/c/{k}/0")
        if data is None:
            return np.asarray(self._array(rel)[lo:hi], np.float32)
        full = np.empty((size, 3), np.float32)  # zarr stores the edge chunk at full size
        numcodecs.Blosc().decode(data, out=full)
        return full[: hi - lo]

    def map_rows(self, seq: str, ranges: list[tuple[int, int]], gap: int = 1 << 15,
                 chunk: Callable[[int], np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Map points and their row numbers for row ranges ``[start, stop)``, reading only the spans they
        cover (ranges closer than ``gap`` rows are read in one go). ``chunk(k)``: a (caching) reader of
        :meth:`map_chunk`, for a process that crops many scans of one map."""
        ranges = sorted((int(s), int(e)) for s, e in ranges if e > s)
        if not ranges:
            return np.zeros((0, 3), np.float32), np.zeros(0, np.int64)
        rows = np.concatenate([np.arange(s, e, dtype=np.int64) for s, e in ranges])
        if chunk is not None:
            size = layout.MAP_CHUNK
            parts = []
            for s, e in ranges:
                for k in range(s // size, (e - 1) // size + 1):
                    block = chunk(k)
                    a, b = max(s, k * size) - k * size, min(e, (k + 1) * size) - k * size
                    parts.append(block[a:b])
            return np.concatenate(parts), rows
        arr = self._array(f"sequences/{seq}/map/points")
        spans: list[list] = [[ranges[0][0], ranges[0][1], [ranges[0]]]]
        for s, e in ranges[1:]:
            if s - spans[-1][1] <= gap:
                spans[-1][1] = max(spans[-1][1], e)
                spans[-1][2].append((s, e))
            else:
                spans.append([s, e, [(s, e)]])
        parts = []
        for lo, hi, members in spans:
            block = np.asarray(arr[lo:hi], np.float32)
            parts.extend(block[s - lo:e - lo] for s, e in members)
        return np.concatenate(parts), rows



#: Record counts of a recovery's confidence (:attr:`lidpm_data.drive.rings.Rings.confidence`): count name, the
#: confidence's key and the factor that makes it an integer.
RING_CONFIDENCE = (("ring_assigned", "assigned", 1000), ("ring_residual_mdeg", "residual_deg", 1000),
                   ("ring_agreement", "order_agreement", 1000))


def kept_rings(xyz, ring=None, lidar=None) -> tuple[dict, dict]:
    """The rows and record counts of a scan's rings as the raw stage keeps them (:meth:`ScanReads.read_rings`):
    ``({"ring": (N,) i16, "beams": (K, 2) f64}, {"beams", "ring_columns", "ring_source", "ring_recorded",
    "ring_assigned", "ring_residual_mdeg"[, "ring_agreement"]})`` (the confidence as integers,
    :data:`RING_CONFIDENCE`), or two empty dicts when the rings cannot be recovered (no ring structure: the scan
    is still a scan) or are too many to keep. ``ring``: the file's ring ids, if it has them; ``lidar``: which
    lidar measured each point, for a file of several."""
    from ..drive.rings import recover_rings

    try:
        rings = recover_rings(np.asarray(xyz)[:, :3], ring, lidar)
    except DataError:
        return {}, {}
    b = rings.beams
    if b.n_beams > MAX_RINGS:
        return {}, {}
    arrays = {"ring": rings.row.astype(np.int16), "beams": np.stack([b.tan_e, b.height], axis=1)}
    counts = {"beams": b.n_beams, "ring_columns": int(b.n_azimuth), "ring_source": RING_SOURCES.index(b.source),
              "ring_recorded": int(bool(rings.as_recorded))}
    for name, key, factor in RING_CONFIDENCE:
        v = rings.confidence.get(key)
        if v is not None and np.isfinite(v):
            counts[name] = int(round(float(v) * factor))
    return arrays, counts
