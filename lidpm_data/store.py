"""The build store: a versioned zarr v3 directory holding maps, per-scan crops and samples, and completion
runs. Open it with :func:`open_store`; ``lidpm-data build`` writes it.

Layout (format ``lidpm-store`` version 1)::

    STORE/                               root attrs: format_name, format_version, created_by, config (the
    |                                    resolved BuildConfig), source_root, sequences
    +-- sequences/SS/                    attrs: sequence, n_scans, scan_ids, source, pose_source
    |   +-- poses        (S, 4, 4) f64   lidar-frame poses, world = lidar frame of the first pose
    |   +-- calib_tr     (4, 4) f64      velodyne -> camera Tr (identity when the source had no calib.txt)
    |   +-- map/                         attrs: stage record (below), cell, n_points, n_scans_used
    |   |   +-- points   (M, 3) f32      world xyz, one original point per 0.1 m voxel, sorted by x/y column
    |   |   +-- labels   (M,) u16        raw semantic id of each map point
    |   |   +-- cell_keys    (C,) i64    packed (cx, cy) of each non-empty column (spatial index)
    |   |   +-- cell_offsets (C+1,) i64  map rows of column k: cell_offsets[k]:cell_offsets[k+1]
    |   +-- scans/NNNNNN/                attrs: index, scan_id, and ``bad`` {stage, path, problem} if bad
    |       +-- raw/     points (N, 4) f32 (x, y, z, remission), labels (N,) u32 (absent without labels)
    |       +-- crop/    input_index (n,) u32 -> rows of raw; gt_index (m,) u32 -> rows of map
    |       +-- sample/  scan (18000, 3) f32, gt (180000, 3) f32, disc (1000, 3) f32 (lidar frame)
    +-- runs/NAME/                       attrs: config (the run's settings)
    |   +-- SS/NNNNNN    (K, 3) f32      one completed cloud per scan; attrs: done, plus the run's own
    |   |                                (``stage: refined`` when it is the refinement network's output)
    |   +-- SS/NNNNNN.diffusion (K', 3)  beside a refined cloud: the diffusion output it refines
    +-- fused/NAME/                      the fused scenes of run NAME (lidpm_data.fusion): the raw scan plus
    |   +-- SS/NNNNNN/   points (N, 3) f32  the completed points it did not observe (observed rows first),
    |                    labels (N,) u32, intensity (N,) f32 (when the raw scan has them); attrs: done,
    |                    observed (rows 0..observed-1 are the scan's), added, near, free
    +-- resampled/NAME/                  attrs: config (sensor spec, resample settings, source stage)
        +-- SS/NNNNNN/   points (N, 4) f32 x, y, z, intensity in the new sensor frame, ring (N,) u8,
                         labels (N,) u32 (when the source has labels); attrs: done, origin

Every stage group (``map``, ``raw``, ``crop``, ``sample``) carries a *stage record* in its attributes:
``{"done": true, "params": <digest of the stage's config fields>, "inputs": {<upstream stage>: <digest>},
"digest": <digest of this stage's arrays>, "counts": {...}}``. A stage counts as done only when the record
is present, its params match the store's config and its inputs match the current upstream digests, so a
recomputed map makes every crop built from the old map stale, and so on.

Why one group per scan rather than flat arrays + offsets: a build is many independent tasks (one per scan)
running in threads, processes or on a cluster, and must survive ``kill -9``. With per-scan groups every task
writes only its own arrays: no coordination, no preallocation, no shared chunk ever written by two tasks.
The stage record is written last; zarr's local store replaces ``zarr.json`` atomically (temporary file +
rename), so a scan is either visibly done or not at all, and a rerun simply overwrites whatever a killed
task left behind. Flat + offsets would need the scan sizes up front or a final single-writer concatenation
(and would lose resumability inside that step). The price, many small files, is modest (18 per scan).

Crops are stored as row indices (u32, bit-shuffled) into the raw scan and into the map: the same points at
a twelfth of the size of coordinates; :meth:`Store.read_input` / :meth:`Store.read_gt` return coordinates.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DataError

FORMAT_NAME = "lidpm-store"
FORMAT_VERSION = 1
SCAN_STAGES = ("raw", "crop", "sample")
MAP_CHUNK = 1 << 18


def digest_arrays(*arrays: np.ndarray | None) -> str:
    """Content digest of arrays (dtype, shape and bytes)."""
    h = hashlib.blake2b(digest_size=10)
    for a in arrays:
        if a is None:
            h.update(b"none")
            continue
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.data)
    return h.hexdigest()


def digest_json(obj: Any) -> str:
    return hashlib.blake2b(json.dumps(obj, sort_keys=True).encode(), digest_size=10).hexdigest()


_SHUFFLE = {"float": "shuffle", "int": "bitshuffle"}  # byte shuffle for floats, bit shuffle for indices


def _codec(kind: str):
    from zarr.codecs import BloscCodec

    return BloscCodec(cname="lz4", clevel=5, shuffle=_SHUFFLE[kind])


def _blosc(kind: str):
    """numcodecs' Blosc with :func:`_codec`'s settings: the same bytes zarr's codec writes."""
    import numcodecs

    shuffle = {"shuffle": numcodecs.Blosc.SHUFFLE, "bitshuffle": numcodecs.Blosc.BITSHUFFLE}[_SHUFFLE[kind]]
    return numcodecs.Blosc(cname="lz4", clevel=5, shuffle=shuffle)


_TEMPLATES: dict[tuple, dict] = {}
_DEFAULT_KEYS = {"name": "default", "configuration": {"separator": "/"}}
_LITTLE_ENDIAN = {"name": "bytes", "configuration": {"endian": "little"}}


def _direct_layout(meta: dict, chunk_shape: list[int]) -> bool:
    """Whether array metadata ``meta`` is the layout this module decodes straight from its chunk files:
    regular chunks of ``chunk_shape``, default ``c/i/j`` keys, little-endian bytes then Blosc."""
    codecs = meta.get("codecs", [])
    return (meta.get("node_type") == "array"
            and meta.get("chunk_grid", {}).get("configuration", {}).get("chunk_shape") == chunk_shape
            and meta.get("chunk_key_encoding") == _DEFAULT_KEYS
            and len(codecs) == 2 and codecs[0] == _LITTLE_ENDIAN and codecs[1].get("name") == "blosc")


def _remove_group(d: Path) -> None:
    """Delete a group folder, its ``zarr.json`` (record) first: a kill midway leaves it absent, never a record
    over partial arrays."""
    (d / "zarr.json").unlink(missing_ok=True)
    if d.exists():
        shutil.rmtree(d)


_EMPTY_GROUP = {"attributes": {}, "zarr_format": 3, "node_type": "group"}


def _discard_group(d: Path) -> None:
    """Best-effort removal of a group a failed write left (deleting needs no free space)."""
    try:
        _remove_group(d)
    except OSError:
        pass


def _array_metadata(kind: str, dtype: np.dtype, shape: tuple, chunks: tuple) -> dict:
    """The ``zarr.json`` zarr itself writes for an array of this kind and dtype (asked once per process from a
    throw-away array), with ``shape`` and ``chunks`` filled in."""
    import copy
    import tempfile

    key = (kind, np.dtype(dtype).str, len(shape))
    if key not in _TEMPLATES:
        import zarr

        with tempfile.TemporaryDirectory() as tmp:
            zarr.create_array(zarr.storage.LocalStore(tmp), shape=(1,) * len(shape), chunks=(1,) * len(shape),
                              dtype=dtype, compressors=[_codec(kind)])
            _TEMPLATES[key] = json.loads((Path(tmp) / "zarr.json").read_text())
    meta = copy.deepcopy(_TEMPLATES[key])
    meta["shape"] = list(shape)
    meta["chunk_grid"]["configuration"]["chunk_shape"] = list(chunks)
    return meta


def _write_bytes(path: Path, data: bytes) -> None:
    """Write a file atomically (temporary file + rename), like zarr's local store."""
    tmp = path.with_name(f".{path.name}.partial")
    try:
        tmp.write_bytes(data)
        tmp.replace(path)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise


RUN_STAGES = ("final", "diffusion", "refined")
"""Clouds of a completion run: what it delivers, the diffusion output, the refined cloud."""


def scan_name(i: int) -> str:
    return f"{int(i):06d}"


class Store:
    """A build store opened read-only (``mode="r"``) or for writing (``mode="a"``)."""

    def __init__(self, path: str | Path, mode: str = "r"):
        import zarr

        self.path = Path(path)
        self.mode = mode
        meta = self.path / "zarr.json"
        if self.path.is_file():
            raise DataError(self.path, "is a file, not a store (a store is a folder holding zarr.json)")
        if not self.path.is_dir():
            raise DataError(self.path, "store does not exist")
        if not meta.is_file():
            raise DataError(self.path, "not a zarr v3 store (no zarr.json)")
        attrs = self._json(meta).get("attributes", {})
        if attrs.get("format_name") != FORMAT_NAME:
            raise DataError(self.path, f"not a {FORMAT_NAME} (format_name={attrs.get('format_name')!r})")
        if attrs.get("format_version") != FORMAT_VERSION:
            raise DataError(self.path, f"store format version {attrs.get('format_version')} is not "
                                       f"{FORMAT_VERSION}; rebuild it with this lidpm")
        self._attrs = attrs
        self._zstore = zarr.storage.LocalStore(self.path, read_only=(mode == "r"))
        self._root = zarr.open_group(self._zstore, mode="r" if mode == "r" else "r+")
        self._poses: dict[str, np.ndarray] = {}
        self._map_records: dict[str, dict | None] = {}

    # ------------------------------------------------------------------ small helpers
    @staticmethod
    def _json(path: Path) -> dict:
        try:
            return json.loads(path.read_text())
        except FileNotFoundError:
            return {}
        except (OSError, ValueError) as exc:
            raise DataError(path, f"unreadable metadata: {exc}") from None

    def _group_attrs(self, rel: str) -> dict:
        return self._json(self.path / rel / "zarr.json").get("attributes", {})

    def _require_writable(self) -> None:
        if self.mode == "r":
            raise DataError(self.path, "store is open read-only; use open_store(path, mode='a')")

    def _check_scan(self, seq: str, i: int) -> tuple[str, int]:
        seq = self._seq(seq)
        n = self.n_scans(seq)
        if not 0 <= int(i) < n:
            raise DataError(self.path, f"sequence {seq} has scans 0..{n - 1}, not {i}")
        return seq, int(i)

    def _seq(self, seq: str | int) -> str:
        from .kitti import normalize_sequence_id

        s = normalize_sequence_id(seq)
        if s not in self.sequences:
            raise DataError(self.path, f"no sequence {s} in the store (has {', '.join(self.sequences) or 'none'})")
        return s

    @staticmethod
    def _scan_rel(seq: str, i: int, stage: str | None = None) -> str:
        rel = f"sequences/{seq}/scans/{scan_name(i)}"
        return rel if stage is None else f"{rel}/{stage}"

    # ------------------------------------------------------------------ read API
    @property
    def config(self) -> dict:
        return dict(self._attrs.get("config", {}))

    @property
    def build_config(self):
        from .build_config import BuildConfig

        return BuildConfig.from_store(self.config)

    @property
    def attrs(self) -> dict:
        return dict(self._attrs)

    @property
    def sequences(self) -> list[str]:
        d = self.path / "sequences"
        if not d.is_dir():
            return []
        return sorted(p.name for p in d.iterdir() if (p / "zarr.json").is_file())

    def sequence_attrs(self, seq: str) -> dict:
        return self._group_attrs(f"sequences/{self._seq(seq)}")

    def n_scans(self, seq: str) -> int:
        return int(self._group_attrs(f"sequences/{self._seq(seq)}").get("n_scans", 0))

    def poses(self, seq: str) -> np.ndarray:
        """(N, 4, 4) float64 lidar poses (read once per Store object; a copy)."""
        seq = self._seq(seq)
        if seq not in self._poses:
            self._poses[seq] = np.asarray(self._root[f"sequences/{seq}/poses"][:], dtype=np.float64)
        return self._poses[seq].copy()

    def calib_tr(self, seq: str) -> np.ndarray:
        """(4, 4) float64 velodyne -> camera Tr of ``seq`` (identity when the source had no calib.txt)."""
        return np.asarray(self._root[f"sequences/{self._seq(seq)}/calib_tr"][:], dtype=np.float64)

    def pose(self, seq: str, i: int) -> np.ndarray:
        seq, i = self._check_scan(seq, i)
        if seq not in self._poses:
            self.poses(seq)
        return self._poses[seq][i].copy()

    def scan_record(self, seq: str, i: int, stage: str) -> dict:
        """The stage record of one scan ({} when absent)."""
        return self._group_attrs(self._scan_rel(seq, i, stage))

    def map_record(self, seq: str) -> dict:
        return self._group_attrs(f"sequences/{seq}/map")

    def bad(self, seq: str, i: int) -> dict | None:
        """``{stage, path, problem}`` when the scan was recorded as bad, else None."""
        return self._group_attrs(self._scan_rel(seq, i)).get("bad")

    def raw_bad(self, seq: str, i: int) -> bool:
        """Bad at ingestion (unreadable scan): such scans are left out of the map."""
        b = self.bad(seq, i)
        return bool(b) and b.get("stage") == "raw"

    def map_scans(self, seq: str) -> list[int]:
        """The scans a map of ``seq`` aggregates: all but those bad at ingestion."""
        return [i for i in range(self.n_scans(seq)) if not self.raw_bad(seq, i)]

    def status(self, seq: str, stage: str) -> dict[int, str]:
        """Per scan of ``seq``: "done", "stale" (outputs from other params/inputs), "missing" or "bad"."""
        from .build_config import BuildConfig

        cfg = BuildConfig.from_store(self.config)
        seq = self._seq(seq)
        n = self.n_scans(seq)
        if stage == "map":
            return {0: self._map_status(seq, cfg)}
        if stage not in SCAN_STAGES:
            raise DataError(None, f"unknown stage {stage!r}; stages: map, {', '.join(SCAN_STAGES)}")
        map_state = self._map_status(seq, cfg) if stage != "raw" else "done"
        map_digest = self.map_record(seq).get("digest")
        out = {}
        for i in range(n):
            out[i] = self._scan_status(seq, i, stage, cfg, map_state, map_digest)
        return out

    def _map_status(self, seq: str, cfg) -> str:
        rec = self.map_record(seq)
        if not rec.get("done"):
            return "missing"
        if rec.get("params") != cfg.stage_digest("map"):
            return "stale"
        raw_digests = []
        for i in range(self.n_scans(seq)):
            if self.raw_bad(seq, i):
                continue
            r = self.scan_record(seq, i, "raw")
            if not r.get("done"):
                return "stale"
            raw_digests.append([i, r.get("digest")])
        return "done" if rec.get("inputs", {}).get("raw") == digest_json(raw_digests) else "stale"

    _UPSTREAM = {"raw": (), "crop": ("raw", "map"), "sample": ("crop",)}

    def scan_status(self, seq: str, i: int, stage: str, map_current: bool = False) -> str:
        """:meth:`status` of one scan. ``map_current``: the caller knows the map is built and current (a
        crop task that has just read it), which saves checking every raw record of the sequence."""
        seq, i = self._check_scan(seq, i)
        cfg = self.build_config
        map_state = "done" if map_current or stage == "raw" else self._map_status(seq, cfg)
        return self._scan_status(seq, i, stage, cfg, map_state, self.map_record(seq).get("digest"))

    def _scan_status(self, seq, i, stage, cfg, map_state, map_digest) -> str:
        if self.bad(seq, i):
            return "bad"
        chain = SCAN_STAGES[: SCAN_STAGES.index(stage) + 1]
        recs = {st: self.scan_record(seq, i, st) for st in chain}
        if not recs[stage].get("done"):
            return "missing"
        for st in chain:
            rec = recs[st]
            if not rec.get("done") or rec.get("params") != cfg.stage_digest(st):
                return "stale"
            want = {up: map_digest if up == "map" else recs[up].get("digest") for up in self._UPSTREAM[st]}
            if rec.get("inputs", {}) != want:
                return "stale"
        if stage != "raw" and map_state != "done":
            return "stale"
        return "done"

    def scan_keys(self, stage: str = "sample", sequences: list[str] | None = None) -> list[tuple[str, int]]:
        """(sequence, scan index) of every scan whose ``stage`` is done and current (bad scans excluded)."""
        seqs = self.sequences if sequences is None else [self._seq(s) for s in sequences]
        out = []
        for s in seqs:
            out.extend((s, i) for i, st in self.status(s, stage).items() if st == "done")
        return out

    def _require_done(self, seq: str, i: int, stage: str) -> None:
        rec = self.scan_record(seq, i, stage)
        if not rec.get("done"):
            bad = self.bad(seq, i)
            why = f"recorded as bad ({bad['problem']})" if bad else f"stage '{stage}' not built"
            raise DataError(self.path, f"scan {seq}/{scan_name(i)}: {why}")

    def _stage_array(self, rel: str, name: str) -> np.ndarray | None:
        """Array ``name`` of the group ``rel`` (None when absent). A single-chunk little-endian Blosc array,
        the layout :meth:`write_stage` (and zarr for such arrays) writes, is decoded straight from its chunk
        file with the same codec; anything else is read through zarr."""
        d = self.path / rel / name
        if not (d / "zarr.json").is_file():
            return None
        meta = self._json(d / "zarr.json")
        shape = tuple(int(n) for n in meta.get("shape", ()))
        if not shape or not _direct_layout(meta, [max(1, shape[0]), *shape[1:]]):
            return np.asarray(self._root[f"{rel}/{name}"][:])
        import numcodecs

        out = np.empty(shape, dtype=np.dtype(meta["data_type"]).newbyteorder("<"))
        chunk = d / "c" / "/".join(["0"] * len(shape))
        if out.size == 0:
            return out
        if not chunk.is_file():  # zarr: a chunk never written reads as the fill value
            out.fill(meta.get("fill_value") or 0)
            return out
        numcodecs.Blosc().decode(chunk.read_bytes(), out=out)
        return out

    def read_raw(self, seq: str, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        """The scan as ingested: float32 (N, 4) and uint32 labels (or None without labels)."""
        seq, i = self._check_scan(seq, i)
        self._require_done(seq, i, "raw")
        rel = self._scan_rel(seq, i, "raw")
        pts = self._stage_array(rel, "points").astype(np.float32, copy=False)
        labels = self._stage_array(rel, "labels")
        return pts, None if labels is None else labels.astype(np.uint32, copy=False)

    def read_crop_index(self, seq: str, i: int) -> tuple[np.ndarray, np.ndarray]:
        seq, i = self._check_scan(seq, i)
        self._require_done(seq, i, "crop")
        rel = self._scan_rel(seq, i, "crop")
        return (self._stage_array(rel, "input_index").astype(np.int64),
                self._stage_array(rel, "gt_index").astype(np.int64))

    def read_input(self, seq: str, i: int) -> np.ndarray:
        """The cropped input scan, float32 (N, 3), lidar frame."""
        idx, _ = self.read_crop_index(seq, i)
        pts, _ = self.read_raw(seq, i)
        return np.ascontiguousarray(pts[idx, :3])

    def read_gt(self, seq: str, i: int) -> np.ndarray:
        """The ground-truth crop, float32 (M, 3), in the lidar frame of scan ``i``."""
        from .geometry import to_lidar

        _, gidx = self.read_crop_index(seq, i)
        pts = take_rows(self._root[f"sequences/{seq}/map/points"], gidx)
        return to_lidar(pts, self.pose(seq, i))

    def read_samples(self, seq: str, i: int) -> dict[str, np.ndarray]:
        """``{"scan": (18000, 3), "gt": (180000, 3), "disc": (1000, 3)}`` float32, lidar frame."""
        seq, i = self._check_scan(seq, i)
        self._require_done(seq, i, "sample")
        rel = self._scan_rel(seq, i, "sample")
        return {k: self._stage_array(rel, k).astype(np.float32, copy=False) for k in ("scan", "gt", "disc")}

    def read_map(self, seq: str) -> tuple[np.ndarray, np.ndarray]:
        """The static map of ``seq``: float32 (M, 3) world points and uint16 (M,) raw semantic ids."""
        seq = self._seq(seq)
        if not self.map_record(seq).get("done"):
            raise DataError(self.path, f"sequence {seq}: map not built")
        g = self._root[f"sequences/{seq}/map"]
        return np.asarray(g["points"][:], np.float32), np.asarray(g["labels"][:], np.uint16)

    def map_index(self, seq: str):
        from .geometry import CellIndex

        g = self._root[f"sequences/{self._seq(seq)}/map"]
        return CellIndex(float(self.map_record(seq)["cell"]), np.asarray(g["cell_keys"][:]),
                         np.asarray(g["cell_offsets"][:]))

    def map_chunk(self, seq: str, k: int) -> np.ndarray:
        """Rows ``k * MAP_CHUNK`` to ``(k + 1) * MAP_CHUNK`` of the map's points: one stored chunk, decoded
        straight from its file when it has the layout the build writes (else read through zarr)."""
        import numcodecs

        seq = self._seq(seq)
        d = self.path / "sequences" / seq / "map" / "points"
        meta = self._json(d / "zarr.json")
        n = int(meta["shape"][0])
        lo, hi = k * MAP_CHUNK, min((k + 1) * MAP_CHUNK, n)
        direct = (_direct_layout(meta, [MAP_CHUNK, 3]) and meta.get("data_type") == "float32"
                  and (d / "c" / str(k) / "0").is_file())
        if not direct or not 0 <= lo < hi:
            return np.asarray(self._root[f"sequences/{seq}/map/points"][lo:hi], np.float32)
        full = np.empty((MAP_CHUNK, 3), np.float32)  # zarr stores the edge chunk at full size
        numcodecs.Blosc().decode((d / "c" / str(k) / "0").read_bytes(), out=full)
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
            parts = []
            for s, e in ranges:
                for k in range(s // MAP_CHUNK, (e - 1) // MAP_CHUNK + 1):
                    block = chunk(k)
                    a, b = max(s, k * MAP_CHUNK) - k * MAP_CHUNK, min(e, (k + 1) * MAP_CHUNK) - k * MAP_CHUNK
                    parts.append(block[a:b])
            return np.concatenate(parts), rows
        arr = self._root[f"sequences/{seq}/map/points"]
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

    # ------------------------------------------------------------------ runs (completions)
    @staticmethod
    def _child_groups(d: Path) -> list[str]:
        return sorted(p.name for p in d.iterdir() if (p / "zarr.json").is_file()) if d.is_dir() else []

    def _done_scans(self, base: Path) -> list[tuple[str, int]]:
        """(sequence, scan) of every ``base/SS/NNNNNN`` node whose attributes say done."""
        return [(sd.name, int(ad.name)) for sd in sorted(p for p in base.iterdir() if p.is_dir())
                for ad in sorted(p for p in sd.iterdir() if p.is_dir() and p.name.isdigit())
                if self._json(ad / "zarr.json").get("attributes", {}).get("done")]

    def run_names(self) -> list[str]:
        return self._child_groups(self.path / "runs")

    def run_config(self, name: str) -> dict:
        if name not in self.run_names():
            raise DataError(self.path, f"no run named {name!r} (runs: {', '.join(self.run_names()) or 'none'})")
        return dict(self._group_attrs(f"runs/{name}").get("config", {}))

    def run_keys(self, name: str) -> list[tuple[str, int]]:
        """(sequence, scan) of every completed scan of run ``name``."""
        self.run_config(name)
        return self._done_scans(self.path / "runs" / name)

    def read_run(self, name: str, seq: str, i: int, stage: str = "final") -> np.ndarray:
        """A completed cloud (K, 3) of run ``name``. ``stage``: ``final`` (what the run delivers: the refined
        cloud when the run was refined, else the diffusion output), ``diffusion`` (the post-processed diffusion
        output, also kept beside a refined cloud) or ``refined`` (an error for a run without refinement)."""
        if stage not in RUN_STAGES:
            raise DataError(self.path, f"run stage {stage!r}: use one of {', '.join(RUN_STAGES)}")
        seq, i = self._check_scan(seq, i)
        rel = f"runs/{name}/{seq}/{scan_name(i)}"
        attrs = self._group_attrs(rel)
        if not attrs.get("done"):
            raise DataError(self.path, f"run {name!r} has no completed scan {seq}/{scan_name(i)}")
        kept = attrs.get("stage", "diffusion")  # runs without refinement hold the diffusion output only
        if stage in ("final", kept):
            return np.asarray(self._root[rel][:], dtype=np.float32)
        if stage == "diffusion":  # kept == "refined": the diffusion output sits beside it
            return np.asarray(self._root[f"{rel}.diffusion"][:], dtype=np.float32)
        raise DataError(self.path, f"run {name!r} has no refined cloud for {seq}/{scan_name(i)} (it was completed "
                                   "without refinement, --refine none); use stage 'diffusion'")

    def run_attrs(self, name: str, seq: str, i: int) -> dict:
        seq, i = self._check_scan(seq, i)
        return {k: v for k, v in self._group_attrs(f"runs/{name}/{seq}/{scan_name(i)}").items() if k != "done"}

    def create_run(self, name: str, config: dict | None = None) -> None:
        """Create run ``name`` (or update its config)."""
        import zarr

        self._require_writable()
        check_run_name(name, self.path)
        g = zarr.open_group(self._zstore, path=f"runs/{name}", mode="a")
        if config is not None:
            g.update_attributes({"config": config})

    def write_run(self, name: str, seq: str, i: int, points: np.ndarray, attrs: dict | None = None,
                  diffusion: np.ndarray | None = None) -> None:
        """Store one completed cloud (K, 3) float32; visible to readers only once fully written. ``diffusion``:
        the diffusion output that ``points`` refines (kept beside it, written first; ``read_run(...,
        stage='diffusion')``), which marks ``points`` as a refined cloud."""
        self._require_writable()
        seq, i = self._check_scan(seq, i)
        clouds = [points] if diffusion is None else [points, diffusion]
        clouds = [np.ascontiguousarray(c, dtype=np.float32) for c in clouds]
        for c in clouds:
            if c.ndim != 2 or c.shape[1] != 3:
                raise DataError(None, f"run points must be (K, 3), got {c.shape}")
        if name not in self.run_names():
            self.create_run(name, {})
        rel = f"runs/{name}/{seq}/{scan_name(i)}"
        extra = {}
        if diffusion is not None:
            self._write_run_array(f"{rel}.diffusion", clouds[1])
            extra = {"stage": "refined"}
        arr = self._write_run_array(rel, clouds[0])
        arr.update_attributes({**(attrs or {}), **extra, "done": True})  # last: the scan becomes visible only now

    def _write_run_array(self, rel: str, pts: np.ndarray):
        arr = self._root.create_array(rel, shape=pts.shape, dtype=np.float32, chunks=(max(1, len(pts)), 3),
                                      compressors=[_codec("float")], overwrite=True)
        arr[...] = pts
        return arr

    def fused_keys(self, name: str) -> list[tuple[str, int]]:
        """(sequence, scan) of every fused scene stored for run ``name`` (none for runs made before fusion)."""
        base = self.path / "fused" / name
        return self._done_scans(base) if base.is_dir() else []

    def read_fused(self, name: str, seq: str, i: int) -> tuple[dict[str, np.ndarray], dict]:
        """``({"points", "labels"?, "intensity"?}, attrs)`` of the fused scene of run ``name``'s scan;
        ``attrs["observed"]`` rows come first and are the raw scan's."""
        seq, i = self._check_scan(seq, i)
        rel = f"fused/{name}/{seq}/{scan_name(i)}"
        attrs = self._group_attrs(rel)
        if not attrs.get("done"):
            raise DataError(self.path, f"run {name!r} has no fused scene {seq}/{scan_name(i)}")
        out = {k: self._stage_array(rel, k) for k in ("points", "labels", "intensity")}
        return {k: v for k, v in out.items() if v is not None}, {k: v for k, v in attrs.items() if k != "done"}

    def write_fused(self, name: str, seq: str, i: int, points: np.ndarray, labels: np.ndarray | None,
                    intensity: np.ndarray | None, attrs: dict) -> None:
        """The fused scene of run ``name``'s scan; visible only once fully written (record last)."""
        import zarr

        self._require_writable()
        seq, i = self._check_scan(seq, i)
        if not (self.path / "fused" / name / seq / "zarr.json").is_file():
            zarr.open_group(self._zstore, path=f"fused/{name}/{seq}", mode="a")
        arrays = {"points": (np.asarray(points, np.float32), "float")}
        if labels is not None:
            arrays["labels"] = (np.asarray(labels, np.uint32), "int")
        if intensity is not None:
            arrays["intensity"] = (np.asarray(intensity, np.float32), "float")
        self._write_group(f"fused/{name}/{seq}/{scan_name(i)}", arrays, attrs)

    # ------------------------------------------------------------------ resampled scans (new sensors)
    def resampled_names(self) -> list[str]:
        return self._child_groups(self.path / "resampled")

    def resampled_config(self, name: str) -> dict:
        if name not in self.resampled_names():
            raise DataError(self.path, f"no resampled set named {name!r} "
                                       f"(sets: {', '.join(self.resampled_names()) or 'none'})")
        return dict(self._group_attrs(f"resampled/{name}").get("config", {}))

    def resampled_keys(self, name: str) -> list[tuple[str, int]]:
        """(sequence, scan) of every finished scan of resampled set ``name``."""
        self.resampled_config(name)
        return self._done_scans(self.path / "resampled" / name)

    def read_resampled(self, name: str, seq: str, i: int) -> dict[str, np.ndarray]:
        """``{"points": (N, 4) f32 x, y, z, intensity (new sensor frame), "ring": (N,) u8, "labels": (N,) u32}``
        (``labels`` only when the source had them)."""
        seq, i = self._check_scan(seq, i)
        rel = f"resampled/{name}/{seq}/{scan_name(i)}"
        if not self._group_attrs(rel).get("done"):
            raise DataError(self.path, f"resampled set {name!r} has no finished scan {seq}/{scan_name(i)}")
        out = {k: self._stage_array(rel, k) for k in ("points", "ring", "labels")}
        return {k: v for k, v in out.items() if v is not None}

    def create_resampled(self, name: str, config: dict, overwrite: bool = False) -> None:
        """Create the (empty) resampled set ``name`` with its settings; an existing one needs ``overwrite``."""
        import zarr

        self._require_writable()
        check_run_name(name, self.path)
        if name in self.resampled_names() or (self.path / "resampled" / name).exists():
            if not overwrite:
                raise DataError(self.path, f"resampled set {name!r} exists; pass --overwrite to replace it")
            _remove_group(self.path / "resampled" / name)
        zarr.create_group(self._zstore, path=f"resampled/{name}", attributes={"config": config})

    def remove_resampled(self, name: str) -> None:
        self._require_writable()
        _remove_group(self.path / "resampled" / name)

    def write_resampled(self, name: str, seq: str, i: int, points: np.ndarray, ring: np.ndarray,
                        labels: np.ndarray | None, attrs: dict | None = None) -> None:
        """One resampled scan of set ``name``; visible only once fully written (record last)."""
        import zarr

        self._require_writable()
        seq, i = self._check_scan(seq, i)
        if not (self.path / "resampled" / name / seq / "zarr.json").is_file():
            zarr.open_group(self._zstore, path=f"resampled/{name}/{seq}", mode="a")
        arrays = {"points": (np.asarray(points, np.float32), "float"), "ring": (np.asarray(ring, np.uint8), "int")}
        if labels is not None:
            arrays["labels"] = (np.asarray(labels, np.uint32), "int")
        self._write_group(f"resampled/{name}/{seq}/{scan_name(i)}", arrays, attrs or {})

    # ------------------------------------------------------------------ writer API (used by the build)
    def write_root_attrs(self, **attrs) -> None:
        self._require_writable()
        self._root.update_attributes(attrs)
        self._attrs.update(attrs)

    def init_sequence(self, seq: str, scan_ids: list[str], poses: np.ndarray, tr: np.ndarray | None,
                      source: str) -> None:
        """Create (or check) a sequence group, its poses and one empty group per scan."""
        import zarr

        self._require_writable()
        self._poses.pop(seq, None)
        rel = f"sequences/{seq}"
        old = self._group_attrs(rel)
        if old:
            if old.get("scan_ids") != list(scan_ids):
                raise DataError(source, f"sequence {seq} in the store has {old.get('n_scans')} scans with other "
                                        f"ids than the source's {len(scan_ids)}; use a new store")
            stored = np.asarray(self._root[f"{rel}/poses"][:])
            if stored.shape != poses.shape or not np.array_equal(stored, poses):
                raise DataError(source, f"sequence {seq}: poses differ from the store's; use a new store")
        g = zarr.open_group(self._zstore, path=rel, mode="a")
        if not old:
            g.create_array("poses", data=np.asarray(poses, np.float64), overwrite=True)
            g.create_array("calib_tr", data=np.eye(4) if tr is None else np.asarray(tr, np.float64),
                           overwrite=True)
            sg = zarr.open_group(self._zstore, path=f"{rel}/scans", mode="a")
            for i, sid in enumerate(scan_ids):
                sg.create_group(scan_name(i), attributes={"index": i, "scan_id": sid}, overwrite=True)
            g.update_attributes({"sequence": seq, "n_scans": len(scan_ids), "scan_ids": list(scan_ids),
                            "source": source, "pose_source": "poses.txt (inv(Tr) @ P @ Tr)" if tr is not None
                            else "poses.txt (no calib.txt)"})
        seqs = sorted(set(self._attrs.get("sequences", [])) | {seq})
        self.write_root_attrs(sequences=seqs)

    def write_array(self, group, name: str, data: np.ndarray, kind: str, chunks: tuple | None = None) -> None:
        """One array in a freshly created group (the map's): nothing to overwrite."""
        data = np.ascontiguousarray(data)
        if chunks is None:
            chunks = (max(1, data.shape[0]),) + data.shape[1:]
        arr = group.create_array(name, shape=data.shape, dtype=data.dtype, chunks=chunks,
                                 compressors=[_codec(kind)], overwrite=False)
        if data.size:
            arr[...] = data

    def write_stage(self, seq: str, i: int, stage: str, arrays: dict[str, tuple[np.ndarray, str]],
                    record: dict) -> None:
        """Write one scan stage in one go: ``arrays`` {name: (data, "float" | "int")}, each a single chunk,
        then the record. The files are exactly those zarr writes (its own metadata; the chunks encoded by the
        same Blosc codec, byte for byte) without zarr's per-node round trips, which cost more than the data
        here. Leftovers of an earlier attempt go first, their record before anything else, so a kill at
        any point leaves the stage missing, never done with partial arrays."""
        self._require_writable()
        self._write_group(self._scan_rel(seq, i, stage), arrays, record)

    def _write_group(self, rel: str, arrays: dict[str, tuple[np.ndarray, str]], record: dict) -> None:
        """The writer of :meth:`write_stage` for any group ``rel`` whose parent group exists."""
        d = self.path / rel
        _remove_group(d)
        try:
            # an empty group first: whatever a kill or a full disk leaves is a valid (not done) zarr group
            d.mkdir(parents=True)
            _write_bytes(d / "zarr.json", json.dumps(_EMPTY_GROUP).encode())
            for name, (data, kind) in arrays.items():
                data = np.ascontiguousarray(data)
                chunks = (max(1, data.shape[0]),) + data.shape[1:]
                (d / name).mkdir()
                meta = _array_metadata(kind, data.dtype, data.shape, chunks)
                chunk = d / name / "c" / "/".join(["0"] * data.ndim)
                if data.size:  # the chunk before the array's metadata: no array ever reads as fill values
                    chunk.parent.mkdir(parents=True)
                    chunk.write_bytes(_blosc(kind).encode(data.astype(data.dtype.newbyteorder("<"), copy=False)))
                _write_bytes(d / name / "zarr.json", json.dumps(meta, indent=2).encode())
            group = {"attributes": {**record, "done": True}, "zarr_format": 3, "node_type": "group"}
            _write_bytes(d / "zarr.json", json.dumps(group, indent=2).encode())
        except OSError:
            _discard_group(d)  # e.g. ENOSPC: leave the stage missing, no partial folder
            raise

    @staticmethod
    def finish_stage(group, record: dict) -> None:
        """Write the stage record (one atomic metadata write); the stage counts as done from this moment."""
        group.update_attributes({**record, "done": True})

    def mark_bad(self, seq: str, i: int, stage: str, path: str | None, problem: str) -> None:
        import zarr

        self._require_writable()
        g = zarr.open_group(self._zstore, path=self._scan_rel(seq, i), mode="a")
        g.update_attributes({"bad": {"stage": stage, "path": path, "problem": problem}})

    def clear_bad(self, seq: str, i: int) -> None:
        import zarr

        g = zarr.open_group(self._zstore, path=self._scan_rel(seq, i), mode="a")
        if "bad" in g.attrs:
            attrs = dict(g.attrs)
            attrs.pop("bad")
            g.attrs.put(attrs)  # one metadata write

    def remove_stage(self, seq: str, stage: str, scans: list[int] | None = None) -> None:
        """Delete a stage's outputs (for ``--force``); the record goes first, so a kill leaves it missing."""
        self._require_writable()
        if stage == "map":
            targets = [self.path / "sequences" / seq / "map"]
        else:
            idx = range(self.n_scans(seq)) if scans is None else scans
            targets = [self.path / self._scan_rel(seq, i, stage) for i in idx]
        for t in targets:
            _remove_group(t)

    def write_map(self, seq: str, points: np.ndarray, labels: np.ndarray, cell_keys: np.ndarray,
                  cell_offsets: np.ndarray, record: dict) -> None:
        import zarr

        self._require_writable()
        g = zarr.create_group(self._zstore, path=f"sequences/{seq}/map", overwrite=True)
        self.write_array(g, "points", points.astype(np.float32), "float", chunks=(MAP_CHUNK, 3))
        self.write_array(g, "labels", labels.astype(np.uint16), "int", chunks=(MAP_CHUNK,))
        self.write_array(g, "cell_keys", cell_keys.astype(np.int64), "int")
        self.write_array(g, "cell_offsets", cell_offsets.astype(np.int64), "int")
        self.finish_stage(g, record)

    def summary(self) -> list[dict]:
        """Per sequence: scan counts per stage state, point counts, map size."""
        rows = []
        for s in self.sequences:
            n = self.n_scans(s)
            row: dict[str, Any] = {"sequence": s, "n_scans": n}
            for st in SCAN_STAGES:
                states = self.status(s, st)
                row[st] = sum(v == "done" for v in states.values())
                row[f"{st}_stale"] = sum(v == "stale" for v in states.values())
            row["bad"] = sum(1 for i in range(n) if self.bad(s, i))
            row["raw_points"] = sum(int(self.scan_record(s, i, "raw").get("counts", {}).get("points", 0))
                                    for i in range(n))
            row["crop_input_points"] = sum(int(self.scan_record(s, i, "crop").get("counts", {}).get("input", 0))
                                           for i in range(n))
            row["crop_gt_points"] = sum(int(self.scan_record(s, i, "crop").get("counts", {}).get("gt", 0))
                                        for i in range(n))
            mrec = self.map_record(s)
            row["map"] = self._map_status(s, self.build_config)
            row["map_points"] = int(mrec.get("counts", {}).get("points", 0)) if mrec.get("done") else 0
            rows.append(row)
        return rows


def check_run_name(name: str, path: str | Path | None = None) -> str:
    """A run name is letters, digits, '-', '_' or '.' (not leading); a :class:`DataError` otherwise."""
    if not name or not all(c.isalnum() or c in "-_." for c in name) or name.startswith("."):
        raise DataError(path, f"run name {name!r}: use letters, digits, '-', '_' or '.'")
    return name


def take_rows(array, rows: np.ndarray, gap: int = MAP_CHUNK) -> np.ndarray:
    """``array[rows]`` for increasing ``rows``, reading only the spans they cover."""
    rows = np.asarray(rows, dtype=np.int64)
    if len(rows) == 0:
        return np.zeros((0,) + tuple(array.shape[1:]), dtype=array.dtype)
    cut = np.flatnonzero(np.diff(rows) > gap) + 1
    parts = []
    for seg in np.split(rows, cut):
        lo, hi = int(seg[0]), int(seg[-1]) + 1
        block = np.asarray(array[lo:hi])
        parts.append(block[seg - lo])
    return np.concatenate(parts)


def create_store(path: str | Path, config: dict, source_root: str | None, created_by: str) -> Store:
    """Create a new empty store at ``path`` (must not exist, or be an empty folder)."""
    import zarr

    from .lock import LOCK_NAME

    path = Path(path)
    if path.exists() and (not path.is_dir() or any(p.name != LOCK_NAME for p in path.iterdir())):
        raise DataError(path, "exists and is not a lidpm store")
    zarr.open_group(zarr.storage.LocalStore(path), mode="a", attributes={  # "a": keep the writer lock
        "format_name": FORMAT_NAME, "format_version": FORMAT_VERSION, "created_by": created_by,
        "config": config, "source_root": source_root, "sequences": [],
    })
    return Store(path, "a")


def open_store(path: str | Path, mode: str = "r") -> Store:
    """Open a build store: ``mode="r"`` read-only, ``mode="a"`` to add runs (or for the build itself).

    Raises :class:`DataError` when the folder is missing, is not a zarr store or has another format version.
    """
    if mode not in ("r", "a"):
        raise ValueError("mode must be 'r' or 'a'")
    return Store(path, mode)
