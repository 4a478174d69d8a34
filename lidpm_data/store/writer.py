"""The writer API the build uses: root attributes, sequences and their row arrays, stage rows, records of bad
scans, the map, and zarr's consolidated metadata.

:class:`Writer` is that part of :class:`~lidpm_data.store.Store` (a store opened with ``mode="a"``)."""

from __future__ import annotations

import json

from ..errors import DataError
from ..lazy import LazyModule
from ..names import scan_name
from . import layout
from .arrays import blosc, codec
from .layout import CROP_INNER, MAX_RINGS, STAGE_LAYOUT, chunk_key

np = LazyModule("numpy")  # imported on first use: info reads JSON only


class Writer:
    """Part of :class:`~lidpm_data.store.Store`: what the process driving a build (and its tasks, for their own
    rows) writes."""

    def write_root_attrs(self, **attrs) -> None:
        self._require_writable()
        self._root.update_attributes(attrs)
        self._attrs.update(attrs)
        self._config_changed()  # the config may have changed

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
                                 compressors=[codec(kind)], overwrite=False)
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
        from .lock import LOCK_NAME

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
        self._config_changed()

    def init_sequence(self, seq: str, scan_ids: list[str], poses: np.ndarray, tr: np.ndarray | None,
                      source: str, max_points: int = 1, pose_source: dict | str | None = None,
                      drive: dict | None = None, times: bool = False, stamps: np.ndarray | None = None) -> None:
        """Create (or check) a sequence group, its poses and the raw arrays, ``max_points`` rows per scan
        (a store whose rows are too short for the source gets new raw arrays: every raw record goes).
        ``pose_source``: how the poses were made (a dict for estimated ones, the reader's words for a dataset's;
        None: a SemanticKITTI poses.txt); ``drive``: the reader's :class:`~lidpm_data.readers.DriveInfo` record
        (kept in the sequence's attributes); ``times``: the drive has per-point times (a ``raw/time`` array);
        ``stamps``: each scan's time (s), kept as ``stamps`` (deskewing a drive whose scans are not consecutive)."""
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
            if stamps is not None:
                g.create_array("stamps", data=np.asarray(stamps, np.float64), overwrite=True)
            how = pose_source if pose_source is not None else \
                "poses.txt (inv(Tr) @ P @ Tr)" if tr is not None else "poses.txt (no calib.txt)"
            g.update_attributes({"sequence": seq, "n_scans": len(scan_ids), "scan_ids": list(scan_ids),
                                 "source": source, "pose_source": how, **({"drive": drive} if drive else {})})
        seqs = sorted(set(self._attrs.get("sequences", [])) | {seq})
        self.write_root_attrs(sequences=seqs)
        n, cap = len(scan_ids), max(1, int(max_points))
        if self._row_capacity(f"{rel}/raw/points") < cap:
            for st in ("raw", "crop", "sample"):  # the rows move: nothing built on them stays
                self._drop_records(seq, st)
            self._create_rows(f"{rel}/raw/points", (n, cap, 4), "float32", "float")
            self._create_rows(f"{rel}/raw/labels", (n, cap), "uint32", "int")
            self._create_rows(f"{rel}/raw/ring", (n, cap), "int16", "int")
            self._create_rows(f"{rel}/raw/beams", (n, MAX_RINGS, 2), "float64", "float")
        elif self._row_capacity(f"{rel}/raw/ring") < cap:  # a store made before rings were kept
            self._create_rows(f"{rel}/raw/ring", (n, self._row_capacity(f"{rel}/raw/points")), "int16", "int")
            self._create_rows(f"{rel}/raw/beams", (n, MAX_RINGS, 2), "float64", "float")
        if times and self._row_capacity(f"{rel}/raw/time") < self._row_capacity(f"{rel}/raw/points"):
            self._create_rows(f"{rel}/raw/time", (n, self._row_capacity(f"{rel}/raw/points")), "float32", "float")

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
        self._root.create_array(rel, shape=shape, dtype=dtype, compressors=[codec(kind)], fill_value=0,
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
            key = f"{rel}/{chunk_key(i, len(shape))}"
            if direct:  # the whole row, one chunk encoded as zarr's codec does, written in one go
                row = np.zeros(shape[1:], dtype=np.dtype(dtype).newbyteorder("<"))
                row[:len(data)] = data
                self.loc.write_bytes(key, blosc(kind).encode(row))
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
        self.write_array(g, "points", points.astype(np.float32), "float", chunks=(layout.MAP_CHUNK, 3))
        self.write_array(g, "labels", labels.astype(np.uint16), "int", chunks=(layout.MAP_CHUNK,))
        if intensity is not None:
            self.write_array(g, "intensity", intensity.astype(np.float32), "float", chunks=(layout.MAP_CHUNK,))
        self.write_array(g, "cell_keys", cell_keys.astype(np.int64), "int")
        self.write_array(g, "cell_offsets", cell_offsets.astype(np.int64), "int")
