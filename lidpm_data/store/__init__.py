"""The build store: a versioned zarr v3 store holding maps, per-scan raw scans, crops and samples, and
completion runs, in a local folder or on object storage (any fsspec URL: ``s3://bucket/kitti.zarr``). Open it
with :func:`open_store`; ``lidpm-data build`` writes it.

Layout (format ``lidpm-store`` version 2)::

    STORE/                               root attrs: format_name, format_version, created_by, config (the
    |                                    resolved BuildConfig), source_root, sequences; zarr's consolidated
    |                                    metadata of every group and array (refreshed after each build)
    +-- sequences/SS/                    attrs: sequence, n_scans, scan_ids, source, pose_source
    |   +-- poses        (S, 4, 4) f64   lidar-frame poses, world = lidar frame of the first pose
    |   +-- calib_tr     (4, 4) f64      velodyne -> camera Tr (identity when the source had no calib.txt)
    |   +-- raw/points   (S, R, 4) f32   scan i in row i: x, y, z, remission; R = the most points of any scan
    |   +-- raw/labels   (S, R) u32      (absent without labels); rows past the scan's count are 0
    |   +-- crop/index   (S, C) u32      row i: the input crop (rows of raw), then the ground truth (rows of
    |   |                                the map); C = R + map points; sharded: one object per scan
    |   +-- sample/points (S, n_scan + n_gt + n_disc, 3) f32   row i: FPS scan, ground truth, disc (lidar frame)
    |   +-- map/                         points (M, 3) f32 world, labels (M,) u16, intensity (M,) f32,
    |   |                                cell_keys (C,) i64,
    |   |                                cell_offsets (C+1,) i64 (x/y column index: rows of column k are
    |   |                                cell_offsets[k]:cell_offsets[k+1])
    |   +-- records/{raw,crop,sample,map,bad}/  stage records of every scan (written by the driver): groups
    |   |                                whose attributes hold ``{"scans": {"000123": record}}`` (not in the
    |   |                                consolidated metadata: they are read where needed)
    +-- runs/NAME/             the run's config in its attrs (``config``)
    +-- runs/NAME/SS/          the scan records of the run's sequence SS in its attrs (``{"scans": {"000123":
    |                          {"run": ..., "fused": ..., "scene": ...}}}``: one record per scan, one part per
    |                          output written, see "Runs and resampled sets" below)
    +-- runs/NAME/SS/NNNNNN    (K, 3) f32      completion runs (attrs: done, the run's own, ``stage: refined``
    |                                          when it is the refinement network's output)
    +-- runs/NAME/SS/NNNNNN.diffusion (K', 3)  beside a refined cloud: the diffusion output it refines
    +-- fused/NAME/SS/NNNNNN/  points (N, 3) f32, labels (N,) u32, intensity (N,) f32: the fused scene of run
    |                          NAME (lidpm_data.fusion): the raw scan (rows 0..observed-1) plus the completed
    |                          points it did not observe; attrs: done, observed, added, near, free
    +-- scenes/NAME/SS/NNNNNN/ completed (K, 3) f32, labels (K,) u32, intensity (K,) f32: the completed points
    |                          run NAME adds to the scan's sequence scene (lidpm_data.scene: the raw scan, the
    |                          map around it, then these); attrs: done, observed, map, completed, near, free
    +-- resampled/NAME/            the set's settings in its attrs (``config``)
    +-- resampled/NAME/SS/         the scan records of the set's sequence SS in its attrs (``{"scans": {"000123":
    |                              {"scan": {origin, points, rings, labels}}}}``)
    +-- resampled/NAME/SS/NNNNNN/  points (N, 4) f32, ring (N,) u8, labels (N,) u32, source (N,) u8 (a scene's
    |                              0 observed / 1 map / 2 completed); attrs: done, origin
    +-- .lidpm-writer.lock/        the writer lock (lidpm_data.lock): an empty group naming its holder

Objects per scan: one each in raw/points, raw/labels, crop/index and sample/points (4), whatever the number
of scans; the records of a sequence are one object per stage. Every row is one chunk (crop/index: one
shard), so concurrent workers never write the same object, and the row counts live in the records
(``counts``): ``raw/points[i, :n]`` with ``n = records/raw`` attrs ``["scans"]["%06d" % i]["counts"]["points"]``.
Plain ``zarr.open_group(STORE)`` and ``dask.array.from_zarr(STORE, component="sequences/00/sample/points")``
read it.

A stage record is ``{"done": true, "params": <digest of the stage's config fields>, "inputs": {<upstream
stage>: <digest>}, "digest": <digest of this stage's arrays>, "counts": {...}}``. A stage counts as done only
when its record is present, its params match the store's config and its inputs match the current upstream
digests, so a recomputed map makes every crop built from the old map stale, and so on. Tasks (on any
worker) write only their own rows and return the record; the process driving the build (the only writer
of ``records/``) stores it once the rows are written, so a scan is never visible as done while half
written. The driver writes the records of a sequence's stage every couple of seconds and at the end of a
stage (``LIDPM_RECORD_FLUSH_SECONDS``); after a kill, scans whose records were not yet written are
simply computed again. Each records file is replaced in one atomic write (a rename, or one PUT).

Runs and resampled sets keep their scan records as the build's stages do: one object per set and sequence
(the ``zarr.json`` of ``runs/NAME/SS`` or ``resampled/NAME/SS``), written by the process that writes the
scans (:meth:`Store.write_run`, :meth:`Store.write_fused`, :meth:`Store.write_scene`, :meth:`Store.write_resampled`
add their part of the scan's record once the scan's arrays are whole; ``flush=False`` defers the write to
:meth:`Store.flush_records`, as the completion driver does). Before a scan's output is written again its record
goes first, and is written out first: a scan is never listed while half written. Listing a run
(:meth:`Store.run_keys`, ``info``) reads one object per sequence, not one per scan. Runs and sets written before
these records (the done mark in each scan's own ``zarr.json``) are still read, by listing their scans; a writer
converts a sequence's records the first time it writes there.

Version-1 stores (one group per scan and stage, ~18 files per scan) are not read: :class:`Store` names the
command that converts them in place, ``lidpm-data migrate STORE`` (:func:`migrate_v1`).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable, MutableMapping
from pathlib import Path
from typing import Any

from ..errors import DataError
from ..lazy import LazyModule
from ..names import normalize_sequence_id, scan_name  # noqa: F401  (scan_name: re-exported)
from ..storage import Location

np = LazyModule("numpy")  # imported on first use: info reads JSON only

FORMAT_NAME = "lidpm-store"
FORMAT_VERSION = 2
SCAN_STAGES = ("raw", "crop", "sample")
MAP_CHUNK = 1 << 18
#: Inner chunk (rows) of the sharded crop index: a read fetches only the inner chunks it needs.
CROP_INNER = 1 << 16
#: The stage arrays of a scan stage: {stage: {array: (parts packed into the row, dtype, kind, columns)}}.
STAGE_LAYOUT: dict[str, dict[str, tuple[tuple[str, ...], str, str, int]]] = {
    "raw": {"points": (("points",), "float32", "float", 4), "labels": (("labels",), "uint32", "int", 0)},
    "crop": {"index": (("input_index", "gt_index"), "uint32", "int", 0)},
    "sample": {"points": (("scan", "gt", "disc"), "float32", "float", 3)},
}


def _flush_seconds() -> float:
    try:
        return float(os.environ.get("LIDPM_RECORD_FLUSH_SECONDS", "2"))
    except ValueError:
        return 2.0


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


_EMPTY_GROUP = {"attributes": {}, "zarr_format": 3, "node_type": "group"}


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


RUN_STAGES = ("final", "diffusion", "refined")
#: The per-scan sets of a store (a run, a resampled set): {kind: {record part: folder of its per-scan nodes}};
#: a run's first part, ``run`` (the completion), is what the others are made from.
SET_PARTS = {"runs": {"run": "runs", "fused": "fused", "scene": "scenes"}, "resampled": {"scan": "resampled"}}
"""Clouds of a completion run: what it delivers, the diffusion output, the refined cloud."""


def _chunk_key(i: int, ndim: int) -> str:
    return "c/" + "/".join([str(int(i))] + ["0"] * (ndim - 1))


class Store:
    """A build store opened read-only (``mode="r"``) or for writing (``mode="a"``); ``path`` is a local path,
    a ``file://`` URL or any fsspec URL (``storage_options`` for its filesystem)."""

    def __init__(self, path: str | Path | Location, mode: str = "r", storage_options: dict | None = None,
                 _migrating: bool = False):
        self.loc = Location(path, storage_options)
        self.mode = mode
        #: a local :class:`Path`, or the URL (credentials removed) of a remote store
        self.path: Path | str = self.loc.local if self.loc.is_local else str(self.loc)
        if self.loc.is_local and self.loc.local.is_file():
            raise DataError(self.path, "is a file, not a store (a store is a folder holding zarr.json)")
        root = self.loc.read_json("zarr.json")
        if not root:
            absent = not self.loc.local.is_dir() if self.loc.is_local else self.loc.is_empty_or_absent()
            if absent:
                raise DataError(self.path, "store does not exist")
            raise DataError(self.path, "not a zarr v3 store (no zarr.json)")
        attrs = root.get("attributes", {})
        if attrs.get("format_name") != FORMAT_NAME:
            raise DataError(self.path, f"not a {FORMAT_NAME} (format_name={attrs.get('format_name')!r})")
        version = attrs.get("format_version")
        if version == 1 and not _migrating:
            raise DataError(self.path, "store format version 1 (one folder per scan, ~18 files each); convert it "
                                       f"in place with: lidpm-data migrate {self.path}")
        if version != FORMAT_VERSION and not (_migrating and version == 1):
            raise DataError(self.path, f"store format version {version} is not {FORMAT_VERSION}; rebuild it "
                                       "with this lidpm")
        self._attrs = attrs
        self._consolidated = (root.get("consolidated_metadata") or {}).get("metadata") or {} if mode == "r" else {}
        self._zstore = None
        self._root_group = None
        self._arrays: dict[str, Any] = {}
        self._direct: dict[str, dict] = {}
        self._poses: dict[str, np.ndarray] = {}
        self._seq_attrs: dict[str, dict] = {}
        self._records: dict[tuple[str, str], MutableMapping[str, dict]] = {}
        self._dirty: set[tuple[str, str]] = set()
        self._records_groups: set[str] = set()
        self._flushed_at = time.monotonic()
        self._digests: dict[str, str] | None = None
        self._map_states: dict[str, str] = {}  # per sequence (see _map_status)
        self._top: set[str] | None = None  # a reader's listing of the store's top level
        self._scan_names: dict[str, list[str]] = {}
        self._sets: dict[str, MutableMapping[str, dict]] = {}  # "runs/NAME/SS" -> {scan name: record}
        self._sets_dirty: set[str] = set()
        self._sets_unwritten: set[str] = set()  # absent or in the per-scan (done mark) form on disk
        self._child_names: dict[str, list[str]] = {}  # a reader's run and set names

    # ------------------------------------------------------------------ small helpers
    def _zstore_rw(self):
        """zarr's store over the location (created on first use)."""
        if self._zstore is None:
            self._zstore = self.loc.zarr_store(read_only=(self.mode == "r"))
        return self._zstore

    @property
    def _root(self):
        """The zarr root group (opened on first use, without consolidated metadata: always current)."""
        if self._root_group is None:
            import zarr

            self._root_group = zarr.open_group(self._zstore_rw(), mode="r" if self.mode == "r" else "r+",
                                               use_consolidated=False)
        return self._root_group

    def _array(self, rel: str):
        """A zarr array of the store (its metadata read once per Store object)."""
        if rel not in self._arrays:
            import zarr

            self._arrays[rel] = zarr.open_array(self._zstore_rw(), path=rel, mode="r" if self.mode == "r" else "r+")
        return self._arrays[rel]

    def _group_attrs(self, rel: str) -> dict:
        if rel in self._consolidated:
            return dict(self._consolidated[rel].get("attributes", {}))
        return self.loc.read_json(f"{rel}/zarr.json").get("attributes", {})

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
        s = normalize_sequence_id(seq)
        if s not in self.sequences:
            raise DataError(self.path, f"no sequence {s} in the store (has {', '.join(self.sequences) or 'none'})")
        return s

    # ------------------------------------------------------------------ records
    def _stage_records(self, seq: str, stage: str) -> MutableMapping[str, dict]:
        """{scan name: record} of one stage of one sequence (read once per Store object): plain dicts for a
        reader, :class:`~lidpm_data.records.EncodedRecords` (about 0.2 KB a record) for a writer, which keeps
        them for the whole build."""
        key = (seq, stage)
        if key not in self._records:
            self._load_records([key], {records_key(seq, stage): self.loc.read_bytes(records_key(seq, stage))})
        return self._records[key]

    def _prefetch_records(self, keys: list[tuple[str, str]]) -> None:
        """Read the records objects of ``keys`` ((sequence, stage) pairs) not read yet, in one go (on object
        storage the requests go out together)."""
        keys = [k for k in keys if k not in self._records]
        if keys:
            self._load_records(keys, self.loc.read_many([records_key(*k) for k in keys]))

    def _load_records(self, keys: list[tuple[str, str]], data: dict[str, bytes | None]) -> None:
        for seq, stage in keys:
            rel = records_key(seq, stage)
            raw = data.get(rel)
            try:
                meta = json.loads(raw) if raw else {}
            except ValueError as exc:
                raise DataError(self.loc.where(rel), f"unreadable metadata: {exc}") from None
            scans = dict(meta.get("attributes", {}).get("scans", {}))
            if self.mode == "r":
                self._records[(seq, stage)] = scans
            else:
                from ..records import EncodedRecords

                self._records[(seq, stage)] = EncodedRecords(scans)

    def put_record(self, seq: str, stage: str, i: int, record: dict | None) -> None:
        """Set (``None``: drop) one scan's record of ``stage`` (``map``: ``i`` = 0; ``bad``: the bad mark).
        Written out by :meth:`flush_records` (here: when the last write is a couple of seconds old)."""
        self._require_writable()
        recs = self._stage_records(seq, stage)
        name = scan_name(i)
        if record is None:
            if recs.pop(name, None) is None:
                return
        else:
            recs[name] = {**record, "done": True} if stage != "bad" else dict(record)
        self._dirty.add((seq, stage))
        if stage in ("raw", "map", "bad"):
            self._map_states.pop(seq, None)
        if time.monotonic() - self._flushed_at >= _flush_seconds():
            self.flush_records()

    def flush_records(self) -> None:
        """Write every changed records file (one atomic write each)."""
        for seq, stage in sorted(self._dirty):
            if seq not in self._records_groups:  # the records group itself: checked once per Store object
                if not self.loc.isfile(f"sequences/{seq}/records/zarr.json"):
                    self.loc.write_json(f"sequences/{seq}/records/zarr.json", _EMPTY_GROUP)
                self._records_groups.add(seq)
            # the object's bytes as json.dumps writes them (records in scan order), kept as they are written
            self.loc.write_bytes(records_key(seq, stage), self._records[(seq, stage)].object_bytes())
        self._dirty.clear()
        for rel in sorted(self._sets_dirty):  # the scan records of runs and resampled sets, per sequence
            self.loc.write_bytes(f"{rel}/zarr.json", self._sets[rel].object_bytes())
            self._sets_unwritten.discard(rel)
        self._sets_dirty.clear()
        self._flushed_at = time.monotonic()

    # ------------------------------------------------------------------ read API
    @property
    def config(self) -> dict:
        return dict(self._attrs.get("config", {}))

    @property
    def build_config(self):
        from ..build_config import BuildConfig

        return BuildConfig.from_store(self.config)

    def stage_digests(self) -> dict[str, str]:
        """{stage: digest of its parameters} of the store's config (without pydantic for a config this version
        wrote; cached per Store object)."""
        if self._digests is None:
            from ..stage_digests import stored_digests

            self._digests = stored_digests(self.config)
            if self._digests is None:
                cfg = self.build_config
                self._digests = {st: cfg.stage_digest(st) for st in ("map", *SCAN_STAGES)}
        return self._digests

    @property
    def attrs(self) -> dict:
        return dict(self._attrs)

    @property
    def sequences(self) -> list[str]:
        return sorted(self._attrs.get("sequences", []))

    def sequence_attrs(self, seq: str) -> dict:
        seq = self._seq(seq)
        if seq not in self._seq_attrs:
            self._seq_attrs[seq] = self._group_attrs(f"sequences/{seq}")
        return dict(self._seq_attrs[seq])

    def n_scans(self, seq: str) -> int:
        return int(self.sequence_attrs(seq).get("n_scans", 0))

    def poses(self, seq: str) -> np.ndarray:
        """(N, 4, 4) float64 lidar poses (read once per Store object; a copy)."""
        seq = self._seq(seq)
        if seq not in self._poses:
            self._poses[seq] = np.asarray(self._array(f"sequences/{seq}/poses")[:], dtype=np.float64)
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
        return dict(self._stage_records(seq, stage).get(scan_name(i), {}))

    def map_record(self, seq: str) -> dict:
        return dict(self._stage_records(seq, "map").get(scan_name(0), {}))

    def bad(self, seq: str, i: int) -> dict | None:
        """``{stage, path, problem}`` when the scan was recorded as bad, else None."""
        b = self._stage_records(seq, "bad").get(scan_name(i))
        return dict(b) if b else None

    def raw_bad(self, seq: str, i: int) -> bool:
        """Bad at ingestion (unreadable scan): such scans are left out of the map."""
        b = self.bad(seq, i)
        return bool(b) and b.get("stage") == "raw"

    def map_scans(self, seq: str) -> list[int]:
        """The scans a map of ``seq`` aggregates: all but those bad at ingestion."""
        return [i for i in range(self.n_scans(seq)) if not self.raw_bad(seq, i)]

    def status(self, seq: str, stage: str) -> dict[int, str]:
        """Per scan of ``seq``: "done", "stale" (outputs from other params/inputs), "missing" or "bad"."""
        digests = self.stage_digests()
        seq = self._seq(seq)
        n = self.n_scans(seq)
        if stage == "map":
            return {0: self._map_status(seq)}
        if stage not in SCAN_STAGES:
            raise DataError(None, f"unknown stage {stage!r}; stages: map, {', '.join(SCAN_STAGES)}")
        del digests, n
        return dict(enumerate(self._scan_states(seq, SCAN_STAGES[: SCAN_STAGES.index(stage) + 1])[stage]))

    def _scan_states(self, seq: str, stages: tuple[str, ...] = SCAN_STAGES) -> dict[str, list[str]]:
        """{stage: the state of every scan of ``seq``} for ``stages`` (a prefix of the chain raw, crop,
        sample) in one pass over the records: what :meth:`_state` says scan by scan."""
        digests = self.stage_digests()
        map_done = self._map_status(seq) == "done" if len(stages) > 1 else True
        map_digest = self.map_record(seq).get("digest")
        recs = [self._stage_records(seq, st) for st in stages]
        bad = self._stage_records(seq, "bad")
        out: dict[str, list[str]] = {st: [] for st in stages}
        lists = [out[st] for st in stages]
        empty: dict = {}
        params = [digests[st] for st in stages]

        def inputs_ok(st: str, inputs, upstream) -> bool:  # ``inputs == want`` of _state, without a dict
            if not isinstance(inputs, dict):
                return False
            if st == "raw":
                return not inputs
            if st == "crop":
                return len(inputs) == 2 and inputs.get("raw", empty) == upstream and \
                    inputs.get("map", empty) == map_digest
            return len(inputs) == 1 and inputs.get("crop", empty) == upstream

        for name in self._names(seq):
            if name in bad and bad[name]:
                for lst in lists:
                    lst.append("bad")
                continue
            current, upstream = True, None  # upstream: the digest the next stage's inputs must name
            for k, st in enumerate(stages):
                rec = recs[k].get(name) or empty
                done = bool(rec.get("done"))
                current = current and done and rec.get("params") == params[k] and \
                    inputs_ok(st, rec.get("inputs", empty), upstream)
                upstream = rec.get("digest")
                lists[k].append("missing" if not done else
                                "done" if current and (st == "raw" or map_done) else "stale")
        return out

    def _names(self, seq: str) -> list[str]:
        """The scan names of ``seq`` (``000000``, ...), made once per Store object."""
        if seq not in self._scan_names:
            self._scan_names[seq] = [scan_name(i) for i in range(self.n_scans(seq))]
        return self._scan_names[seq]

    def _map_status(self, seq: str) -> str:
        """The map's state; remembered until a raw, map or bad record of ``seq`` (or the config) changes."""
        if seq not in self._map_states:
            self._map_states[seq] = self._compute_map_status(seq)
        return self._map_states[seq]

    def _compute_map_status(self, seq: str) -> str:
        rec = self.map_record(seq)
        if not rec.get("done"):
            return "missing"
        if rec.get("params") != self.stage_digests()["map"]:
            return "stale"
        raw, bad = self._stage_records(seq, "raw"), self._stage_records(seq, "bad")
        raw_digests = []
        for i, name in enumerate(self._names(seq)):
            if (bad.get(name) or {}).get("stage") == "raw":
                continue
            r = raw.get(name, {})
            if not r.get("done"):
                return "stale"
            raw_digests.append([i, r.get("digest")])
        return "done" if rec.get("inputs", {}).get("raw") == digest_json(raw_digests) else "stale"

    _UPSTREAM = {"raw": (), "crop": ("raw", "map"), "sample": ("crop",)}

    def scan_status(self, seq: str, i: int, stage: str, map_current: bool = False) -> str:
        """:meth:`status` of one scan. ``map_current``: the caller knows the map is built and current, which
        saves checking every raw record of the sequence."""
        seq, i = self._check_scan(seq, i)
        map_state = "done" if map_current or stage == "raw" else self._map_status(seq)
        params = {st: self.stage_digests()[st] for st in SCAN_STAGES}
        chain = SCAN_STAGES[: SCAN_STAGES.index(stage) + 1]
        recs = {st: self._stage_records(seq, st) for st in chain}
        return self._state(scan_name(i), chain, recs, self._stage_records(seq, "bad"), params, map_state,
                           self.map_record(seq).get("digest"))

    def _state(self, name: str, chain: tuple, recs: dict, bad: dict, params: dict, map_state: str,
               map_digest) -> str:
        """The state of scan ``name`` for the last stage of ``chain`` (``recs``: {stage: records})."""
        if bad.get(name):
            return "bad"
        mine = {st: recs[st].get(name) or {} for st in chain}
        if not mine[chain[-1]].get("done"):
            return "missing"
        for st in chain:
            rec = mine[st]
            if not rec.get("done") or rec.get("params") != params[st]:
                return "stale"
            want = {up: map_digest if up == "map" else mine[up].get("digest") for up in self._UPSTREAM[st]}
            if rec.get("inputs", {}) != want:
                return "stale"
        if chain[-1] != "raw" and map_state != "done":
            return "stale"
        return "done"

    def scan_keys(self, stage: str = "sample", sequences: list[str] | None = None) -> list[tuple[str, int]]:
        """(sequence, scan index) of every scan whose ``stage`` is done and current (bad scans excluded)."""
        seqs = self.sequences if sequences is None else [self._seq(s) for s in sequences]
        out = []
        for s in seqs:
            out.extend((s, i) for i, st in self.status(s, stage).items() if st == "done")
        return out

    def _require_done(self, seq: str, i: int, stage: str) -> dict:
        rec = self.scan_record(seq, i, stage)
        if not rec.get("done"):
            bad = self.bad(seq, i)
            why = f"recorded as bad ({bad['problem']})" if bad else f"stage '{stage}' not built"
            raise DataError(self.path, f"scan {seq}/{scan_name(i)}: {why}")
        return rec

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
            return {"points": n, "labels": n} if counts.get("labels", True) else {"points": n}
        if stage == "crop":
            return {"input_index": int(counts.get("input", 0)), "gt_index": int(counts.get("gt", 0))}
        return {k: int(counts[k]) for k in ("scan", "gt", "disc") if k in counts}

    def _row_meta(self, rel: str) -> tuple[dict, bool]:
        """(array metadata, whether each row is one plain chunk this module encodes and decodes itself)."""
        if rel not in self._direct:
            meta = self.loc.read_json(f"{rel}/zarr.json")
            if not meta:
                raise DataError(self.path, f"missing array {rel}")
            shape = [int(n) for n in meta.get("shape", [])]
            chunks = meta.get("chunk_grid", {}).get("configuration", {}).get("chunk_shape")
            self._direct[rel] = meta
            meta["_rows_direct"] = bool(len(shape) >= 2 and chunks == [1, *shape[1:]] and _direct_layout(meta, chunks))
        meta = self._direct[rel]
        return meta, meta["_rows_direct"]

    def _read_row(self, rel: str, i: int, n: int) -> np.ndarray:
        """Rows ``[0, n)`` of scan ``i`` of the stage array ``rel``: decoded straight from the scan's chunk
        when the array has the one-chunk-per-row layout this module writes, else through zarr."""
        meta, direct = self._row_meta(rel)
        if not direct:
            return np.asarray(self._array(rel)[i, :n])
        import numcodecs

        full = np.zeros(meta["shape"][1:], dtype=np.dtype(meta["data_type"]).newbyteorder("<"))
        data = self.loc.read_bytes(f"{rel}/{_chunk_key(i, len(meta['shape']))}")
        if data is not None:  # a row never written reads as zeros (the fill value)
            numcodecs.Blosc().decode(data, out=full)
        return full[:n]

    def read_raw(self, seq: str, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        """The scan as ingested: float32 (N, 4) and uint32 labels (or None without labels)."""
        seq, i = self._check_scan(seq, i)
        d = self.read_stage(seq, i, "raw")
        labels = d.get("labels")
        return d["points"].astype(np.float32, copy=False), None if labels is None else labels.astype(np.uint32)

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
        n = int(meta["shape"][0])
        lo, hi = k * MAP_CHUNK, min((k + 1) * MAP_CHUNK, n)
        data = None
        if _direct_layout(meta, [MAP_CHUNK, 3]) and meta.get("data_type") == "float32" and 0 <= lo < hi:
            data = self.loc.read_bytes(f"{rel}/c/{k}/0")
        if data is None:
            return np.asarray(self._array(rel)[lo:hi], np.float32)
        full = np.empty((MAP_CHUNK, 3), np.float32)  # zarr stores the edge chunk at full size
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
            parts = []
            for s, e in ranges:
                for k in range(s // MAP_CHUNK, (e - 1) // MAP_CHUNK + 1):
                    block = chunk(k)
                    a, b = max(s, k * MAP_CHUNK) - k * MAP_CHUNK, min(e, (k + 1) * MAP_CHUNK) - k * MAP_CHUNK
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

    # ------------------------------------------------------------------ per-scan groups (runs, resampled)
    def _child_groups(self, rel: str) -> list[str]:
        if self.mode == "r":  # a reader lists the store's top level once: no request for an absent runs/
            if rel in self._child_names:
                return self._child_names[rel]
            if self._top is None:
                self._top = set(self.loc.listdir(""))
            if rel.split("/")[0] not in self._top:
                return []
        names = [n for n in self.loc.listdir(rel) if self.loc.isfile(f"{rel}/{n}/zarr.json")]
        if self.mode == "r":
            self._child_names[rel] = names
        return names

    # ------------------------------------------------------------------ scan records of runs and resampled sets
    def _set_records(self, kind: str, name: str, seq: str) -> MutableMapping[str, dict]:
        """{scan name: record} of set ``KIND/NAME``'s sequence ``seq`` (read once per Store object)."""
        rel = f"{kind}/{name}/{seq}"
        if rel not in self._sets:
            self._load_sets(kind, name, [seq], {f"{rel}/zarr.json": self.loc.read_bytes(f"{rel}/zarr.json")})
        return self._sets[rel]

    def set_scans(self, kind: str, name: str) -> dict[tuple[str, int], dict]:
        """{(sequence, scan): record} of every scan with a record in set ``KIND/NAME`` (``runs`` or ``resampled``;
        the objects of all sequences read in one go). A record holds one entry per part written (SET_PARTS)."""
        todo = [s for s in self.sequences if f"{kind}/{name}/{s}" not in self._sets]
        if todo:
            keys = [f"{kind}/{name}/{s}/zarr.json" for s in todo]
            self._load_sets(kind, name, todo, self.loc.read_many(keys))
        return {(s, int(a)): dict(rec) for s in self.sequences
                for a, rec in self._sets[f"{kind}/{name}/{s}"].items()}

    def _load_sets(self, kind: str, name: str, seqs: list[str], data: dict[str, bytes | None]) -> None:
        for seq in seqs:
            rel = f"{kind}/{name}/{seq}"
            raw = data.get(f"{rel}/zarr.json")
            try:
                attrs = json.loads(raw).get("attributes", {}) if raw else {}
            except ValueError as exc:
                raise DataError(self.loc.where(f"{rel}/zarr.json"), f"unreadable metadata: {exc}") from None
            if "scans" in attrs:
                scans = dict(attrs["scans"])
            else:  # absent, or a set written before these records: the done marks of its scans
                scans = self._legacy_set_records(kind, name, seq) if raw else {}
                self._sets_unwritten.add(rel)
            if self.mode == "r":
                self._sets[rel] = scans
            else:
                from ..records import EncodedRecords

                self._sets[rel] = EncodedRecords(scans)

    def _legacy_set_records(self, kind: str, name: str, seq: str) -> dict[str, dict]:
        """The records of a sequence of a set written with a done mark in each scan's own ``zarr.json``."""
        out: dict[str, dict] = {}
        for part, folder in SET_PARTS[kind].items():
            rel = f"{folder}/{name}/{seq}"
            names = [a for a in self.loc.listdir(rel) if a.isdigit()]
            metas = self.loc.read_many([f"{rel}/{a}/zarr.json" for a in names])
            for a in names:
                raw = metas.get(f"{rel}/{a}/zarr.json")
                attrs = json.loads(raw).get("attributes", {}) if raw else {}
                if attrs.get("done"):
                    out.setdefault(a, {})[part] = {k: v for k, v in attrs.items() if k != "done"}
        return out

    def _begin_part(self, kind: str, name: str, seq: str, i: int, part: str) -> None:
        """Before scan ``i``'s ``part`` is written: its record loses that part (a run's ``run`` part: the whole
        record, the others are made from it), and that is written out at once, as is a sequence's records object
        that is absent or still in the per-scan form: a kill while the part is written leaves it unlisted."""
        rel = f"{kind}/{name}/{seq}"
        recs = self._set_records(kind, name, seq)
        key = scan_name(i)
        rec = recs.get(key)
        if rec is not None and part in rec:
            rest = {} if part == next(iter(SET_PARTS[kind])) else {k: v for k, v in rec.items() if k != part}
            if rest:
                recs[key] = rest
            else:
                del recs[key]
            self._sets_dirty.add(rel)
        if rel in self._sets_unwritten:
            self._sets_dirty.add(rel)
        if self._sets_dirty:
            self.flush_records()

    def _end_part(self, kind: str, name: str, seq: str, i: int, part: str, attrs: dict, flush: bool) -> None:
        """Scan ``i``'s ``part`` is whole: add it to the scan's record (written out now, or with ``flush=False``
        by the next :meth:`flush_records`, at the latest a couple of seconds later with the next part)."""
        rel = f"{kind}/{name}/{seq}"
        recs = self._set_records(kind, name, seq)
        key = scan_name(i)
        recs[key] = {**recs.get(key, {}), part: attrs}
        self._sets_dirty.add(rel)
        if flush or time.monotonic() - self._flushed_at >= _flush_seconds():
            self.flush_records()

    def forget_scans(self, kind: str, name: str, keys: list[tuple[str, int]]) -> None:
        """Drop the records of ``keys`` in set ``KIND/NAME`` and write that out (before they are written again:
        ``complete --force``, a scan a killed run left half done)."""
        self._require_writable()
        for seq, i in keys:
            recs = self._set_records(kind, name, seq)
            if scan_name(i) in recs:
                del recs[scan_name(i)]
                self._sets_dirty.add(f"{kind}/{name}/{seq}")
        self.flush_records()

    def _keys_with(self, kind: str, name: str, part: str) -> list[tuple[str, int]]:
        return sorted(k for k, rec in self.set_scans(kind, name).items() if part in rec)

    def _drop_sets(self, kind: str, name: str) -> None:
        """Forget the cached records of a removed set."""
        for rel in [r for r in self._sets if r.startswith(f"{kind}/{name}/")]:
            self._sets.pop(rel)
            self._sets_dirty.discard(rel)
            self._sets_unwritten.discard(rel)

    def _group_array(self, rel: str, name: str) -> np.ndarray | None:
        """Array ``name`` of the per-scan group ``rel`` (None when absent): a single-chunk little-endian Blosc
        array (what :meth:`_write_group` writes) is decoded straight from its chunk, anything else read
        through zarr."""
        meta = self.loc.read_json(f"{rel}/{name}/zarr.json")
        if not meta:
            return None
        shape = tuple(int(n) for n in meta.get("shape", ()))
        if not shape or not _direct_layout(meta, [max(1, shape[0]), *shape[1:]]):
            return np.asarray(self._array(f"{rel}/{name}")[:])
        import numcodecs

        out = np.empty(shape, dtype=np.dtype(meta["data_type"]).newbyteorder("<"))
        if out.size == 0:
            return out
        data = self.loc.read_bytes(f"{rel}/{name}/" + "c/" + "/".join(["0"] * len(shape)))
        if data is None:  # zarr: a chunk never written reads as the fill value
            out.fill(meta.get("fill_value") or 0)
            return out
        numcodecs.Blosc().decode(data, out=out)
        return out

    def _write_group(self, rel: str, arrays: dict[str, tuple[np.ndarray, str]], record: dict) -> None:
        """One per-scan group ``rel`` in one go (its parent group exists): each array a single chunk encoded
        by the same Blosc codec as zarr's, with zarr's own metadata, then the group's attributes (``done``).
        Leftovers of an earlier attempt go first, the group's metadata before anything else; then an empty
        group, each array's chunk before its metadata, the record last: whatever a kill leaves is a valid
        zarr group that is not done, and a failed write (a full disk) removes what it wrote."""
        self._remove_group(rel)
        try:
            self.loc.write_bytes(f"{rel}/zarr.json", json.dumps(_EMPTY_GROUP).encode())
            for name, (data, kind) in arrays.items():
                data = np.ascontiguousarray(data)
                chunks = (max(1, data.shape[0]),) + data.shape[1:]
                meta = _array_metadata(kind, data.dtype, data.shape, chunks)
                if data.size:  # no array ever reads as fill values
                    key = f"{rel}/{name}/c/" + "/".join(["0"] * data.ndim)
                    self.loc.write_bytes(key, _blosc(kind).encode(data.astype(data.dtype.newbyteorder("<"),
                                                                               copy=False)))
                self.loc.write_bytes(f"{rel}/{name}/zarr.json", json.dumps(meta, indent=2).encode())
            group = {"attributes": {**record, "done": True}, "zarr_format": 3, "node_type": "group"}
            self.loc.write_bytes(f"{rel}/zarr.json", json.dumps(group, indent=2).encode())
        except (OSError, DataError):
            try:  # best effort (deleting needs no free space): leave the scan missing, no partial group
                self._remove_group(rel)
            except (OSError, DataError):
                pass
            raise

    def _remove_group(self, rel: str) -> None:
        """Delete a group, its ``zarr.json`` first: a kill midway leaves it absent, never done over partial
        arrays."""
        self.loc.remove(f"{rel}/zarr.json")
        self.loc.remove(rel)

    # ------------------------------------------------------------------ runs (completions)
    def run_names(self) -> list[str]:
        return self._child_groups("runs")

    def run_config(self, name: str) -> dict:
        if name not in self.run_names():
            raise DataError(self.path, f"no run named {name!r} (runs: {', '.join(self.run_names()) or 'none'})")
        return dict(self.loc.read_json(f"runs/{name}/zarr.json").get("attributes", {}).get("config", {}))

    def run_keys(self, name: str) -> list[tuple[str, int]]:
        """(sequence, scan) of every completed scan of run ``name``."""
        self.run_config(name)
        return self._keys_with("runs", name, "run")

    def read_run(self, name: str, seq: str, i: int, stage: str = "final") -> np.ndarray:
        """A completed cloud (K, 3) of run ``name``. ``stage``: ``final`` (what the run delivers: the refined
        cloud when the run was refined, else the diffusion output), ``diffusion`` (the post-processed diffusion
        output, also kept beside a refined cloud) or ``refined`` (an error for a run without refinement)."""
        if stage not in RUN_STAGES:
            raise DataError(self.path, f"run stage {stage!r}: use one of {', '.join(RUN_STAGES)}")
        seq, i = self._check_scan(seq, i)
        rel = f"runs/{name}/{seq}/{scan_name(i)}"
        attrs = self.loc.read_json(f"{rel}/zarr.json").get("attributes", {})
        if not attrs.get("done"):
            raise DataError(self.path, f"run {name!r} has no completed scan {seq}/{scan_name(i)}")
        kept = attrs.get("stage", "diffusion")  # runs without refinement hold the diffusion output only
        if stage in ("final", kept):
            return np.asarray(self._array(rel)[:], dtype=np.float32)
        if stage == "diffusion":  # kept == "refined": the diffusion output sits beside it
            return np.asarray(self._array(f"{rel}.diffusion")[:], dtype=np.float32)
        raise DataError(self.path, f"run {name!r} has no refined cloud for {seq}/{scan_name(i)} (it was completed "
                                   "without refinement, --refine none); use stage 'diffusion'")

    def run_attrs(self, name: str, seq: str, i: int) -> dict:
        seq, i = self._check_scan(seq, i)
        return dict(self._set_records("runs", name, seq).get(scan_name(i), {}).get("run", {}))

    def create_run(self, name: str, config: dict | None = None) -> None:
        """Create run ``name`` (or update its config; its scans stay)."""
        import zarr

        self._require_writable()
        check_run_name(name, self.path)
        self._drop_consolidated()
        g = zarr.open_group(self._zstore_rw(), path=f"runs/{name}", mode="a")
        if config is not None:
            g.update_attributes({"config": config})

    def write_run(self, name: str, seq: str, i: int, points: np.ndarray, attrs: dict | None = None,
                  diffusion: np.ndarray | None = None, flush: bool = True) -> None:
        """Store one completed cloud (K, 3) float32; listed only once fully written (the scan's record, which
        loses its fused scene and scene until they are written again). ``diffusion``: the diffusion output that
        ``points`` refines (kept beside it, written first; ``read_run(..., stage='diffusion')``), which marks
        ``points`` as a refined cloud. ``flush=False``: the record waits for :meth:`flush_records`."""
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
        self._begin_part("runs", name, seq, i, "run")  # the record goes first
        self.loc.remove(f"{rel}/zarr.json")  # then the done mark
        extra = {}
        if diffusion is not None:
            self._write_run_array(f"{rel}.diffusion", clouds[1])
            extra = {"stage": "refined"}
        arr = self._write_run_array(rel, clouds[0])
        arr.update_attributes({**(attrs or {}), **extra, "done": True})
        self._end_part("runs", name, seq, i, "run", {**(attrs or {}), **extra}, flush)  # last: listed only now

    def _write_run_array(self, rel: str, pts: np.ndarray):
        self._arrays.pop(rel, None)
        arr = self._root.create_array(rel, shape=pts.shape, dtype=np.float32, chunks=(max(1, len(pts)), 3),
                                      compressors=[_codec("float")], overwrite=True)
        arr[...] = pts
        return arr

    def fused_keys(self, name: str) -> list[tuple[str, int]]:
        """(sequence, scan) of every fused scene stored for run ``name`` (none for runs made before fusion)."""
        return self._keys_with("runs", name, "fused")

    def read_fused(self, name: str, seq: str, i: int) -> tuple[dict[str, np.ndarray], dict]:
        """``({"points", "labels"?, "intensity"?}, attrs)`` of the fused scene of run ``name``'s scan;
        ``attrs["observed"]`` rows come first and are the raw scan's."""
        return self._read_scan_group("fused", "fused scene", name, seq, i, ("points", "labels", "intensity"))

    def write_fused(self, name: str, seq: str, i: int, points: np.ndarray, labels: np.ndarray | None,
                    intensity: np.ndarray | None, attrs: dict, flush: bool = True) -> None:
        """The fused scene of run ``name``'s scan; listed only once fully written (record last)."""
        self._write_scan_group("fused", name, seq, i, "points", points, labels, intensity, attrs, flush)

    def _read_scan_group(self, kind: str, what: str, name: str, seq: str, i: int, parts: tuple[str, ...]
                         ) -> tuple[dict[str, np.ndarray], dict]:
        """The arrays ``parts`` (those present) of the per-scan group ``KIND/NAME/SS/NNNNNN`` and its attributes."""
        seq, i = self._check_scan(seq, i)
        rel = f"{kind}/{name}/{seq}/{scan_name(i)}"
        attrs = self.loc.read_json(f"{rel}/zarr.json").get("attributes", {})
        if not attrs.get("done"):
            raise DataError(self.path, f"run {name!r} has no {what} {seq}/{scan_name(i)}")
        out = {k: self._group_array(rel, k) for k in parts}
        return {k: v for k, v in out.items() if v is not None}, {k: v for k, v in attrs.items() if k != "done"}

    def _write_scan_group(self, kind: str, name: str, seq: str, i: int, key: str, points: np.ndarray,
                          labels: np.ndarray | None, intensity: np.ndarray | None, attrs: dict,
                          flush: bool = True) -> None:
        """Points (as ``key``), labels and intensity of one scan under ``KIND/NAME/SS/NNNNNN`` (record last)."""
        import zarr

        self._require_writable()
        seq, i = self._check_scan(seq, i)
        part = {"fused": "fused", "scenes": "scene"}[kind]
        self._begin_part("runs", name, seq, i, part)
        if not self.loc.isfile(f"{kind}/{name}/{seq}/zarr.json"):
            self._drop_consolidated()
            zarr.open_group(self._zstore_rw(), path=f"{kind}/{name}/{seq}", mode="a")
        arrays = {key: (np.asarray(points, np.float32).reshape(-1, 3), "float")}
        if labels is not None:
            arrays["labels"] = (np.asarray(labels, np.uint32), "int")
        if intensity is not None:
            arrays["intensity"] = (np.asarray(intensity, np.float32), "float")
        self._write_group(f"{kind}/{name}/{seq}/{scan_name(i)}", arrays, attrs)
        self._end_part("runs", name, seq, i, part, dict(attrs), flush)

    # ------------------------------------------------------------------ sequence scenes of a run
    def scene_keys(self, name: str) -> list[tuple[str, int]]:
        """(sequence, scan) of every scene stored for run ``name``."""
        return self._keys_with("runs", name, "scene")

    def read_scene(self, name: str, seq: str, i: int) -> tuple[dict[str, np.ndarray], dict]:
        """``({"completed": (K, 3), "labels"?, "intensity"?}, attrs)``: the completed points run ``name``'s scan
        adds to its sequence scene (the scan and the map part are the store's own), and the scene's counts and
        settings (``lidpm_data.scene``)."""
        return self._read_scan_group("scenes", "scene", name, seq, i, ("completed", "labels", "intensity"))

    def write_scene(self, name: str, seq: str, i: int, completed: np.ndarray, labels: np.ndarray | None,
                    intensity: np.ndarray | None, attrs: dict, flush: bool = True) -> None:
        """The completed part of run ``name``'s scan's scene; listed only once fully written (record last)."""
        self._write_scan_group("scenes", name, seq, i, "completed", completed, labels, intensity, attrs, flush)

    # ------------------------------------------------------------------ resampled scans (new sensors)
    def resampled_names(self) -> list[str]:
        return self._child_groups("resampled")

    def resampled_config(self, name: str) -> dict:
        if name not in self.resampled_names():
            raise DataError(self.path, f"no resampled set named {name!r} "
                                       f"(sets: {', '.join(self.resampled_names()) or 'none'})")
        return dict(self.loc.read_json(f"resampled/{name}/zarr.json").get("attributes", {}).get("config", {}))

    def resampled_keys(self, name: str) -> list[tuple[str, int]]:
        """(sequence, scan) of every finished scan of resampled set ``name``."""
        self.resampled_config(name)
        return self._keys_with("resampled", name, "scan")

    def resampled_scans(self, name: str) -> dict[tuple[str, int], dict]:
        """{(sequence, scan): the scan's attrs (origin, points; rings and labels since records)} of every
        finished scan of resampled set ``name``."""
        return {k: rec["scan"] for k, rec in self.set_scans("resampled", name).items() if "scan" in rec}

    def read_resampled(self, name: str, seq: str, i: int) -> dict[str, np.ndarray]:
        """``{"points": (N, 4) f32 x, y, z, intensity (new sensor frame), "ring": (N,) u8, "labels": (N,) u32}``
        (``labels`` only when the source had them)."""
        seq, i = self._check_scan(seq, i)
        rel = f"resampled/{name}/{seq}/{scan_name(i)}"
        if not self.loc.read_json(f"{rel}/zarr.json").get("attributes", {}).get("done"):
            raise DataError(self.path, f"resampled set {name!r} has no finished scan {seq}/{scan_name(i)}")
        out = {k: self._group_array(rel, k) for k in ("points", "ring", "labels", "source")}
        return {k: v for k, v in out.items() if v is not None}

    def create_resampled(self, name: str, config: dict, overwrite: bool = False) -> None:
        """Create the (empty) resampled set ``name`` with its settings; an existing one needs ``overwrite``."""
        import zarr

        self._require_writable()
        check_run_name(name, self.path)
        if name in self.resampled_names() or self.loc.exists(f"resampled/{name}"):
            if not overwrite:
                raise DataError(self.path, f"resampled set {name!r} exists; pass --overwrite to replace it")
            self._remove_group(f"resampled/{name}")
            self._drop_sets("resampled", name)
        self._drop_consolidated()
        zarr.create_group(self._zstore_rw(), path=f"resampled/{name}", attributes={"config": config})

    def remove_resampled(self, name: str) -> None:
        self._require_writable()
        self._remove_group(f"resampled/{name}")
        self._drop_sets("resampled", name)

    def write_resampled(self, name: str, seq: str, i: int, points: np.ndarray, ring: np.ndarray,
                        labels: np.ndarray | None, attrs: dict | None = None, source: np.ndarray | None = None,
                        flush: bool = True) -> None:
        """One resampled scan of set ``name``; listed only once fully written (record last). ``source``: where
        each point came from when a scene was resimulated (0 observed, 1 map, 2 completed)."""
        self._require_writable()
        seq, i = self._check_scan(seq, i)
        self._begin_part("resampled", name, seq, i, "scan")  # also writes the sequence's group, its records
        arrays = {"points": (np.asarray(points, np.float32), "float"), "ring": (np.asarray(ring, np.uint8), "int")}
        if labels is not None:
            arrays["labels"] = (np.asarray(labels, np.uint32), "int")
        if source is not None:
            arrays["source"] = (np.asarray(source, np.uint8), "int")
        self._write_group(f"resampled/{name}/{seq}/{scan_name(i)}", arrays, attrs or {})
        self._end_part("resampled", name, seq, i, "scan", dict(attrs or {}), flush)

    # ------------------------------------------------------------------ writer API (used by the build)
    def write_root_attrs(self, **attrs) -> None:
        self._require_writable()
        self._root.update_attributes(attrs)
        self._attrs.update(attrs)
        self._digests = None  # the config may have changed
        self._map_states.clear()

    def _drop_consolidated(self) -> None:
        """Remove zarr's consolidated metadata from the root before adding nodes outside a build (runs,
        resampled sets): plain zarr then lists the tree instead of trusting a stale copy."""
        root = self.loc.read_json("zarr.json")
        if root.get("consolidated_metadata"):
            root.pop("consolidated_metadata")
            self.loc.write_bytes("zarr.json", json.dumps(root, indent=2).encode())
            self._root_group = None

    def write_array(self, group, name: str, data: np.ndarray, kind: str, chunks: tuple | None = None) -> None:
        """One array in a freshly created zarr group: nothing to overwrite."""
        data = np.ascontiguousarray(data)
        if chunks is None:
            chunks = (max(1, data.shape[0]),) + data.shape[1:]
        arr = group.create_array(name, shape=data.shape, dtype=data.dtype, chunks=chunks,
                                 compressors=[_codec(kind)], overwrite=False)
        if data.size:
            arr[...] = data

    @staticmethod
    def finish_stage(group, record: dict) -> None:
        """Write a record into a zarr group's attributes (one metadata write); scan stages keep theirs in
        ``records/`` instead (:meth:`put_record`)."""
        group.update_attributes({**record, "done": True})

    def consolidate(self) -> None:
        """Refresh zarr's consolidated metadata (root ``zarr.json``): plain zarr then opens the whole tree
        with one request. Driver only, after the nodes changed (a build does it at its end)."""
        import warnings

        import zarr

        self._require_writable()
        self.flush_records()
        with warnings.catch_warnings():  # "not part of the v3 spec"
            warnings.simplefilter("ignore")
            zarr.consolidate_metadata(self._zstore_rw())
        root = self.loc.read_json("zarr.json")
        nodes = (root.get("consolidated_metadata") or {}).get("metadata") or {}
        from ..lock import LOCK_NAME

        # the records (~0.5 KB per scan and stage) are read where needed, as are the nodes of runs and resampled
        # sets below the set itself (their scan records, their scans); the lock node changes with its holder
        sets = {"runs", "fused", "scenes", "resampled"}
        drop = [k for k in nodes if "/records/" in k or k.split("/")[0] == LOCK_NAME
                or (k.split("/")[0] in sets and k.count("/") >= 2)]
        if drop:
            for k in drop:
                nodes.pop(k)
            self.loc.write_bytes("zarr.json", json.dumps(root, indent=2).encode())
        self._attrs = root.get("attributes", self._attrs)
        self._digests = None
        self._map_states.clear()

    def init_sequence(self, seq: str, scan_ids: list[str], poses: np.ndarray, tr: np.ndarray | None,
                      source: str, max_points: int = 1, pose_source: dict | None = None) -> None:
        """Create (or check) a sequence group, its poses and the raw arrays, ``max_points`` rows per scan
        (a store whose rows are too short for the source gets new raw arrays: every raw record goes).
        ``pose_source``: how estimated poses were made (None: the source's poses.txt)."""
        import zarr

        self._require_writable()
        self._poses.pop(seq, None)
        self._seq_attrs.pop(seq, None)
        self._scan_names.pop(seq, None)
        self._map_states.pop(seq, None)
        rel = f"sequences/{seq}"
        old = self.loc.read_json(f"{rel}/zarr.json").get("attributes", {})
        if old:
            if old.get("scan_ids") != list(scan_ids):
                raise DataError(source, f"sequence {seq} in the store has {old.get('n_scans')} scans with other "
                                        f"ids than the source's {len(scan_ids)}; use a new store")
            stored = np.asarray(self._array(f"{rel}/poses")[:])
            if stored.shape != poses.shape or not np.array_equal(stored, poses):
                raise DataError(source, f"sequence {seq}: poses differ from the store's; use a new store")
        g = zarr.open_group(self._zstore_rw(), path=rel, mode="a")
        if not old:
            g.create_array("poses", data=np.asarray(poses, np.float64), overwrite=True)
            g.create_array("calib_tr", data=np.eye(4) if tr is None else np.asarray(tr, np.float64),
                           overwrite=True)
            how = pose_source if pose_source is not None else \
                "poses.txt (inv(Tr) @ P @ Tr)" if tr is not None else "poses.txt (no calib.txt)"
            g.update_attributes({"sequence": seq, "n_scans": len(scan_ids), "scan_ids": list(scan_ids),
                                 "source": source, "pose_source": how})
        seqs = sorted(set(self._attrs.get("sequences", [])) | {seq})
        self.write_root_attrs(sequences=seqs)
        n, cap = len(scan_ids), max(1, int(max_points))
        if self._row_capacity(f"{rel}/raw/points") < cap:
            for st in ("raw", "crop", "sample"):  # the rows move: nothing built on them stays
                self._drop_records(seq, st)
            self._create_rows(f"{rel}/raw/points", (n, cap, 4), "float32", "float")
            self._create_rows(f"{rel}/raw/labels", (n, cap), "uint32", "int")

    def _row_capacity(self, rel: str) -> int:
        meta = self.loc.read_json(f"{rel}/zarr.json")
        return int(meta["shape"][1]) if meta.get("shape") else 0

    def _drop_records(self, seq: str, stage: str) -> None:
        recs = self._stage_records(seq, stage)
        self._map_states.pop(seq, None)
        if recs:
            recs.clear()
            self._dirty.add((seq, stage))
            self.flush_records()

    def _create_rows(self, rel: str, shape: tuple, dtype: str, kind: str, sharded: bool = False) -> None:
        """A stage array with one row per scan: one chunk per row, or (``sharded``) one shard per row of
        :data:`CROP_INNER`-row inner chunks, so a row's unused capacity costs nothing."""
        self._arrays.pop(rel, None)
        self._direct.pop(rel, None)
        self.loc.remove(rel)
        if sharded and shape[1] > CROP_INNER:  # a shard holds whole inner chunks
            shape = (shape[0], -(-shape[1] // CROP_INNER) * CROP_INNER) + tuple(shape[2:])
        row = (1,) + tuple(shape[1:])
        kw = {"chunks": (1, min(CROP_INNER, shape[1])) + tuple(shape[2:]), "shards": row} if sharded else \
            {"chunks": row}
        self._root.create_array(rel, shape=shape, dtype=dtype, compressors=[_codec(kind)], fill_value=0,
                                overwrite=True, **kw)

    def prepare_stage(self, seq: str, stage: str) -> None:
        """Make sure the arrays of ``crop`` or ``sample`` hold rows long enough for the current map and
        config (driver only, before the stage's tasks); new arrays drop the stage's records."""
        self._require_writable()
        rel = f"sequences/{seq}/{stage}"
        if stage == "crop":
            n_map = int(self.map_record(seq).get("counts", {}).get("points", 0))
            need = self._row_capacity(f"sequences/{seq}/raw/points") + n_map
            if self._row_capacity(f"{rel}/index") < need:
                self._drop_records(seq, "crop")
                self._create_rows(f"{rel}/index", (self.n_scans(seq), need), "uint32", "int", sharded=True)
        elif stage == "sample":
            c = self.build_config
            shape = (self.n_scans(seq), c.n_scan + c.n_gt + c.n_disc, 3)
            meta = self.loc.read_json(f"{rel}/points/zarr.json")
            if tuple(meta.get("shape", ())) != shape:
                self._drop_records(seq, "sample")
                self._create_rows(f"{rel}/points", shape, "float32", "float")

    def write_stage_rows(self, seq: str, i: int, stage: str, arrays: dict[str, np.ndarray]) -> None:
        """Write scan ``i``'s rows of ``stage`` (``arrays`` by part name, see :data:`STAGE_LAYOUT`), nothing
        else: the caller stores the record afterwards (:meth:`put_record`). A task on any worker may call
        it; rows of other scans are other objects."""
        self._require_writable()
        for name, (parts, dtype, kind, cols) in STAGE_LAYOUT[stage].items():
            if not all(p in arrays for p in parts):
                continue
            data = np.concatenate([np.asarray(arrays[p], dtype=dtype).reshape((-1, cols) if cols else (-1,))
                                   for p in parts])
            rel = f"sequences/{seq}/{stage}/{name}"
            meta, direct = self._row_meta(rel)
            shape = meta["shape"]
            if len(data) > shape[1]:
                raise DataError(self.path, f"scan {seq}/{scan_name(i)}: {len(data)} rows do not fit the "
                                           f"{shape[1]} of {rel} (rebuild with --force {stage})")
            key = f"{rel}/{_chunk_key(i, len(shape))}"
            if direct:  # the whole row, one chunk encoded as zarr's codec does, written in one go
                row = np.zeros(shape[1:], dtype=np.dtype(dtype).newbyteorder("<"))
                row[:len(data)] = data
                self.loc.write_bytes(key, _blosc(kind).encode(row))
            else:  # a sharded row: a fresh shard, no leftover of a longer earlier row
                self.loc.remove(key)
                if len(data):
                    self._array(rel)[i, :len(data)] = data

    def write_stage(self, seq: str, i: int, stage: str, arrays: dict[str, tuple[np.ndarray, str] | np.ndarray],
                    record: dict) -> None:
        """Rows and record of one scan stage in one process (rows first): :meth:`write_stage_rows` then
        :meth:`put_record`. ``arrays``: {part: data} (or {part: (data, kind)})."""
        plain = {k: v[0] if isinstance(v, tuple) else v for k, v in arrays.items()}
        self.write_stage_rows(seq, i, stage, plain)
        self.put_record(seq, stage, i, record)

    def mark_bad(self, seq: str, i: int, stage: str, path: str | None, problem: str) -> None:
        self.put_record(seq, "bad", i, {"stage": stage, "path": path, "problem": problem})

    def clear_bad(self, seq: str, i: int) -> None:
        self.put_record(seq, "bad", i, None)

    def remove_stage(self, seq: str, stage: str, scans: list[int] | None = None) -> None:
        """Forget a stage's outputs (for ``--force``): their records go, the rows are overwritten later."""
        self._require_writable()
        if stage == "map":
            self.put_record(seq, "map", 0, None)
        else:
            for i in (range(self.n_scans(seq)) if scans is None else scans):
                self.put_record(seq, stage, i, None)
        self.flush_records()

    def write_map(self, seq: str, points: np.ndarray, labels: np.ndarray, cell_keys: np.ndarray,
                  cell_offsets: np.ndarray, intensity: np.ndarray | None = None) -> None:
        """The map arrays of ``seq`` (its record is stored afterwards by the driver: :meth:`put_record`)."""
        import zarr

        self._require_writable()
        g = zarr.create_group(self._zstore_rw(), path=f"sequences/{seq}/map", overwrite=True)
        for rel in list(self._arrays):
            if rel.startswith(f"sequences/{seq}/map/"):
                self._arrays.pop(rel)
        self.write_array(g, "points", points.astype(np.float32), "float", chunks=(MAP_CHUNK, 3))
        self.write_array(g, "labels", labels.astype(np.uint16), "int", chunks=(MAP_CHUNK,))
        if intensity is not None:
            self.write_array(g, "intensity", intensity.astype(np.float32), "float", chunks=(MAP_CHUNK,))
        self.write_array(g, "cell_keys", cell_keys.astype(np.int64), "int")
        self.write_array(g, "cell_offsets", cell_offsets.astype(np.int64), "int")

    def summary(self) -> list[dict]:
        """Per sequence: scan counts per stage state, point counts, map size."""
        rows = []
        self._prefetch_records([(s, st) for s in self.sequences for st in (*SCAN_STAGES, "map", "bad")])
        for s in self.sequences:
            n = self.n_scans(s)
            row: dict[str, Any] = {"sequence": s, "n_scans": n}
            for st, states in self._scan_states(s).items():
                row[st] = states.count("done")
                row[f"{st}_stale"] = states.count("stale")
            row["bad"] = len(self._stage_records(s, "bad"))
            raw, crop = self._stage_records(s, "raw").values(), self._stage_records(s, "crop").values()
            row["raw_points"] = sum(int(r.get("counts", {}).get("points", 0)) for r in raw)
            row["crop_input_points"] = sum(int(r.get("counts", {}).get("input", 0)) for r in crop)
            row["crop_gt_points"] = sum(int(r.get("counts", {}).get("gt", 0)) for r in crop)
            mrec = self.map_record(s)
            row["map"] = self._map_status(s)
            row["map_points"] = int(mrec.get("counts", {}).get("points", 0)) if mrec.get("done") else 0
            row["map_dynamic"] = mrec.get("dynamic", "labels") if mrec.get("done") else "-"
            row["map_deskewed"] = bool(mrec.get("deskewed", False)) if mrec.get("done") else None
            how = self.sequence_attrs(s).get("pose_source", "")
            row["poses"] = f"{how.get('method')} {how.get('version', '')}".strip() if isinstance(how, dict) else \
                str(how).split(" (")[0]
            rows.append(row)
        return rows


def records_key(seq: str, stage: str) -> str:
    """The object holding the records of one stage of one sequence: the ``zarr.json`` of the (empty) group
    ``sequences/SS/records/STAGE``, records in its attributes under ``scans`` (so zarr sees a plain group)."""
    return f"sequences/{seq}/records/{stage}/zarr.json"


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


def is_store(path: str | Path | Location, storage_options: dict | None = None) -> bool:
    """Whether ``path`` (local or URL) holds a lidpm store (any format version)."""
    try:
        loc = Location(path, storage_options)
        return loc.read_json("zarr.json").get("attributes", {}).get("format_name") == FORMAT_NAME
    except (DataError, OSError, ValueError):
        return False


def create_store(path: str | Path | Location, config: dict, source_root: str | None, created_by: str,
                 storage_options: dict | None = None) -> Store:
    """Create a new empty store at ``path`` (must not exist, or be an empty folder)."""
    import zarr

    from ..lock import LOCK_NAME

    loc = Location(path, storage_options)
    where = loc.local if loc.is_local else str(loc)
    if loc.is_local and loc.local.exists() and not loc.local.is_dir():
        raise DataError(where, "exists and is not a lidpm store")
    if any(n != LOCK_NAME for n in loc.listdir()):
        raise DataError(where, "exists and is not a lidpm store")
    zarr.open_group(loc.zarr_store(read_only=False), mode="a", attributes={  # "a": keep the writer lock
        "format_name": FORMAT_NAME, "format_version": FORMAT_VERSION, "created_by": created_by,
        "config": config, "source_root": source_root, "sequences": [],
    })
    return Store(loc, "a")


def open_store(path: str | Path | Location, mode: str = "r", storage_options: dict | None = None) -> Store:
    """Open a build store (a local path or an fsspec URL): ``mode="r"`` read-only, ``mode="a"`` to add runs
    (or for the build itself).

    Raises :class:`DataError` when it is missing, is not a zarr store or has another format version.
    """
    if mode not in ("r", "a"):
        raise ValueError("mode must be 'r' or 'a'")
    return Store(path, mode, storage_options)


def migrate_v1(path: str | Path | Location, storage_options: dict | None = None,
               progress: Callable[[str, int, int], None] | None = None) -> int:
    """Convert a version-1 store (one group per scan and stage) to version 2 in place; returns the number of
    scans moved. The version-2 rows and records are written beside the old groups, then the root switches to
    version 2 (one write), then the old groups go: a kill before the switch leaves a version-1 store to
    migrate again, one after it a version-2 store (and ``migrate`` again removes the leftovers)."""
    loc = Location(path, storage_options)
    where = loc.local if loc.is_local else str(loc)
    attrs = loc.read_json("zarr.json").get("attributes", {})
    if attrs.get("format_name") != FORMAT_NAME:
        raise DataError(where, f"not a {FORMAT_NAME} (format_name={attrs.get('format_name')!r})")
    version = attrs.get("format_version")
    if version == FORMAT_VERSION:
        if any(loc.exists(f"sequences/{seq}/scans") for seq in attrs.get("sequences", [])):
            st = Store(loc, "a")
            for seq in st.sequences:
                loc.remove(f"sequences/{seq}/scans")
            st.consolidate()
        return 0
    if version != 1:
        raise DataError(where, f"store format version {version}: only version 1 can be migrated")
    st = Store(loc, "a", _migrating=True)
    moved = 0
    for seq in st.sequences:
        rel = f"sequences/{seq}"
        sa = st.sequence_attrs(seq)
        n = int(sa.get("n_scans", 0))
        old = {stage: [loc.read_json(f"{rel}/scans/{scan_name(i)}/{stage}/zarr.json").get("attributes", {})
                       for i in range(n)] for stage in SCAN_STAGES}
        cap = max([int(r.get("counts", {}).get("points", 0)) for r in old["raw"]] + [1])
        st.init_sequence(seq, sa.get("scan_ids", []), st.poses(seq), np.asarray(st._array(f"{rel}/calib_tr")[:]),
                         sa.get("source", ""), cap)
        map_meta = loc.read_json(f"{rel}/map/zarr.json")
        map_rec = map_meta.get("attributes", {})
        if map_rec.get("done"):
            st.put_record(seq, "map", 0, map_rec)
            st.flush_records()
            loc.write_json(f"{rel}/map/zarr.json", {**map_meta, "attributes": {}})  # the record lives in records/
        for stage in ("crop", "sample"):
            st.prepare_stage(seq, stage)
        for i in range(n):
            bad = loc.read_json(f"{rel}/scans/{scan_name(i)}/zarr.json").get("attributes", {}).get("bad")
            if bad:
                st.put_record(seq, "bad", i, bad)
            for stage in SCAN_STAGES:
                rec = old[stage][i]
                if not rec.get("done"):
                    continue
                g = f"{rel}/scans/{scan_name(i)}/{stage}"
                names = {"raw": ("points", "labels"), "crop": ("input_index", "gt_index"),
                         "sample": ("scan", "gt", "disc")}[stage]
                arrays = {k: st._group_array(g, k) for k in names}
                st.write_stage_rows(seq, i, stage, {k: v for k, v in arrays.items() if v is not None})
                if stage == "raw" and arrays["labels"] is None:
                    rec = {**rec, "counts": {**rec.get("counts", {}), "labels": 0}}
                st.put_record(seq, stage, i, rec)
            moved += 1
            if progress is not None:
                progress(seq, i + 1, n)
        st.flush_records()
    st.write_root_attrs(format_version=FORMAT_VERSION)  # the switch (it drops the stale consolidated metadata)
    for seq in st.sequences:
        loc.remove(f"sequences/{seq}/scans")
    st.consolidate()
    return moved
