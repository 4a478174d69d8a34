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
    |   +-- raw/ring     (S, R) i16      each point's ring row (-1: none), raw/beams (S, 256, 2) f64 each
    |   |                                ring's cone (tan of its slope, laser height): the scan's recovered
    |   |                                rings (lidpm_data.drive.rings), kept for its range images; the record's
    |   |                                counts say how many (``beams``; absent in stores built before)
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
    |                          NAME (lidpm_data.drive.fusion): the raw scan (rows 0..observed-1) plus the completed
    |                          points it did not observe; attrs: done, observed, added, near, free
    +-- scenes/NAME/SS/NNNNNN/ completed (K, 3) f32, labels (K,) u32, intensity (K,) f32: the completed points
    |                          run NAME adds to the scan's sequence scene (lidpm_data.drive.scene: the raw scan, the
    |                          map around it, then these); attrs: done, observed, map, completed, near, free
    +-- resampled/NAME/            the set's settings in its attrs (``config``)
    +-- resampled/NAME/SS/         the scan records of the set's sequence SS in its attrs (``{"scans": {"000123":
    |                              {"scan": {origin, points, rings, labels}}}}``)
    +-- resampled/NAME/SS/NNNNNN/  points (N, 4) f32, ring (N,) u8, labels (N,) u32, source (N,) u8 (a scene's
    |                              0 observed / 1 map / 2 completed); attrs: done, origin
    +-- .lidpm-writer.lock/        the writer lock (lidpm_data.store.lock): an empty group naming its holder

Objects per scan: one each in raw/points, raw/labels, raw/ring, raw/beams, crop/index and sample/points (6),
whatever the number of scans; the records of a sequence are one object per stage. Every row is one chunk
(crop/index: one shard), so concurrent workers never write the same object, and the row counts live in the records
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

The package's modules: :mod:`.layout` (format name and version, stage arrays, object paths), :mod:`.arrays`
(the chunk codec, zarr metadata, rows and per-scan groups read and written as chunk objects),
:mod:`.stage_records` (stage records, digests, staleness), :mod:`.scans` (reading poses, scan stages, maps),
:mod:`.sets` (scan records of runs and resampled sets), :mod:`.runs` (runs, fused scenes, scenes, resampled
sets), :mod:`.writer` (the build's writer API), :mod:`.migrate` (version 1 to 2) and :mod:`.core` (the
:class:`Store` made of those parts; opening and creating a store).
"""

from __future__ import annotations

from ..names import scan_name
from .arrays import take_rows
from .core import Store, create_store, is_store, open_store
from .layout import (
    CROP_INNER,
    FORMAT_NAME,
    FORMAT_VERSION,
    MAP_CHUNK,
    RUN_STAGES,
    SCAN_STAGES,
    SET_PARTS,
    STAGE_LAYOUT,
    check_run_name,
    records_key,
)
from .migrate import migrate_v1
from .scans import kept_rings
from .stage_records import digest_arrays, digest_json

__all__ = [
    "CROP_INNER", "FORMAT_NAME", "FORMAT_VERSION", "MAP_CHUNK", "RUN_STAGES", "SCAN_STAGES", "SET_PARTS",
    "STAGE_LAYOUT", "Store", "check_run_name", "create_store", "digest_arrays", "digest_json", "is_store",
    "migrate_v1", "open_store", "kept_rings", "records_key", "scan_name", "take_rows",
]
