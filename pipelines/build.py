"""The ``build`` stage graphs: raw -> map -> crop -> sample, as dask graphs over scans.

- **raw** (per scan): read and check the ``.bin`` / ``.label`` pair, copy it into the store.
- **map** (per sequence): a streaming tree reduction. Leaves read ``map_chunk_scans`` scans, keep
  ``1 < sem < 252`` and range > 3.5 m, move them to the world frame and keep the first point of every 0.1 m
  voxel; pairs of partial maps are merged (the earlier part wins a shared voxel), level by level. The
  result does not depend on the chunking, and memory holds the map plus O(log n) partial maps.
- **crop** (per scan): the input scan (3.5 < d < 50 m, z > -4) and the ground truth (map points within
  50 m of the pose, through the map's x/y column index, then z > -4 in the lidar frame and the 10 m
  viewpoint mask of the input scan), stored as row indices.
- **sample** (per scan): FPS of the input to 18K, uniform sample of the ground truth to 180K, the ground
  disc; every random draw is seeded by (seed, sequence, scan index).

Every task reads its inputs from the store and writes only its own outputs, so the schedulers
(synchronous, threads, processes, a distributed cluster) give identical stores. Work that is already done
(a current stage record, see :mod:`lidpm_data.store`) is skipped, which makes a build resumable after any
interruption and idempotent.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lidpm_data.errors import DataError, naming_path
from lidpm_data.store.build_config import STAGES, BuildConfig

from .runner import Runner

#: ``progress(stage, advance, total)``: ``advance`` units done (0 announces the stage and its total).
Progress = Callable[[str, int, int], None]

STAGE_ALIASES = {"aggregate": "map", "maps": "map", "ingest": "raw", "samples": "sample", "crops": "crop"}


def parse_stage(name: str) -> str:
    s = STAGE_ALIASES.get(name.strip().lower(), name.strip().lower())
    if s not in STAGES:
        raise DataError(None, f"unknown stage {name!r}; stages: {', '.join(STAGES)} (aggregate = map)")
    return s


@dataclass
class StageReport:
    stage: str
    total: int = 0  # units this run looked at (scans; sequences for map)
    already: int = 0  # already done before this run
    computed: int = 0
    bad: int = 0  # found bad in this run
    known_bad: int = 0  # recorded as bad by an earlier run (skipped)
    seconds: float = 0.0
    unit: str = "scans"
    points: int = 0
    fused: bool = False  # crop and sample ran as one task per scan; ``seconds`` is their shared time


@dataclass
class BuildResult:
    store: Path | str
    sequences: list[str]
    reports: list[StageReport] = field(default_factory=list)
    bad: list[dict] = field(default_factory=list)

    @property
    def nothing_to_do(self) -> bool:
        return all(r.computed == 0 and r.bad == 0 for r in self.reports)


# ----------------------------------------------------------------------------- tasks (run on workers)
def _bad(seq: str, i: int, stage: str, exc: DataError) -> dict:
    return {"status": "bad", "seq": seq, "i": i, "stage": stage,
            "path": None if exc.path is None else str(exc.path), "problem": exc.problem}


def task_raw(store, seq: str, i: int, drive) -> dict:
    """Read scan ``i`` of ``drive`` (a :class:`~lidpm_data.readers.Drive`), check it, write its raw rows (points,
    labels, rings, per-point times); the result carries the stage record."""
    from lidpm_data.store import Store, digest_arrays, kept_rings

    try:
        scan = drive.read_nonempty(i)
    except DataError as exc:
        if exc.path is None:
            exc = DataError(drive.source(i), exc.problem)
        return _bad(seq, i, "raw", exc)
    cfg = BuildConfig()
    st = Store(store, "a")
    pts, labels = scan.as_kitti(), scan.labels
    arrays = {"points": pts}
    if labels is not None:
        arrays["labels"] = labels
    times = scan.time is not None and drive.info.time_source == "per point"
    if times:
        arrays["time"] = scan.time.astype(np.float32)
    ring_rows, ring_counts = kept_rings(pts, scan.ring, scan.lidar)  # kept for the scan's range images (scenes, maps)
    st.write_stage_rows(seq, i, "raw", {**arrays, **ring_rows})
    record = {"params": cfg.stage_digest("raw"), "inputs": {}, "digest": digest_arrays(pts, labels),
              "counts": {"points": int(len(pts)), **({} if labels is not None else {"labels": 0}), **ring_counts,
                         **({"time": 1} if times else {})},
              "source": str(drive.source(i))}
    return {"status": "done", "seq": seq, "i": i, "points": int(len(pts)), "record": record}


def _sweep_times(raw: dict, period: float, sweep) -> np.ndarray:
    """A scan's per-point times in sweeps since its pose time (``raw``: its raw arrays): the stored times over the
    sweep's ``period`` where the drive gave them, else from the azimuth
    (:func:`~lidpm_data.drive.deskew.sweep_times`)."""
    from lidpm_data.drive.deskew import sweep_times

    if "time" in raw:
        return raw["time"].astype(np.float64) / period
    return sweep_times(raw["points"][:, :3], sweep)


def task_map_leaf(store, seq: str, scans: list[int], cfg: dict, raw_counts: list[dict], dynamic: str = "labels",
                  deskewed: bool = False, window_counts: dict[int, dict] | None = None):
    """Dedupe the static points of a run of consecutive scans into a partial map. ``dynamic`` (resolved
    ``map_dynamic``): labels keep ``label_min < sem < label_max``; visibility drops the points that scans of the
    window (``window_counts``: their raw record counts) saw through; both; none. ``deskewed``: undo each scan's
    sweep distortion first."""
    from lidpm_data import geometry as G
    from lidpm_data.drive.deskew import deskew
    from lidpm_data.drive.visibility import dynamic_mask
    from lidpm_data.store import Store

    c = BuildConfig(**cfg)
    st = Store(store, "r")
    poses = st.poses(seq)
    sweep = c.sweep()
    by_labels, by_visibility = dynamic in ("labels", "both"), dynamic in ("visibility", "both")
    views = {}
    if by_visibility:
        from .scenes import scan_view

        views = {j: scan_view(st, seq, j, poses, deskewed, sweep, counts)
                 for j, counts in (window_counts or {}).items()}
    parts = []
    for i, counts in zip(scans, raw_counts, strict=True):
        raw = st.read_stage(seq, i, "raw", counts)
        pts, raw_labels = raw["points"], raw.get("labels")
        sem = np.zeros(len(pts), np.uint16) if raw_labels is None else (raw_labels & 0xFFFF).astype(np.uint16)
        keep = G.range_mask(pts, min_range=c.map_min_range)
        if by_labels:
            keep &= (sem > c.static_label_min) & (sem < c.static_label_max)
        xyz = pts[:, :3]
        if deskewed:
            xyz = deskew(xyz, st.sweep_motion(seq, i), _sweep_times(raw, st.scan_period(seq), sweep))
        part = G.dedupe(G.to_world(xyz[keep], poses[i]), sem[keep], c.map_voxel, pts[keep, 3])
        if by_visibility and len(part):
            others = [views[j] for j in range(i - c.visibility_window, i + c.visibility_window + 1)
                      if j != i and j in views]
            dyn, _ = dynamic_mask(part.points, others, c.visibility())
            part = G.MapPart(part.keys[~dyn], part.points[~dyn], part.labels[~dyn], part.intensity[~dyn])
        parts.append(part)
    return G.tree_merge(parts)


def task_map_merge(first, second):
    from lidpm_data.geometry import merge_parts

    return merge_parts(first, second)


def task_map_write(store, seq: str, part, cfg: dict, raw_digest: str, n_scans: int, how: dict | None = None,
                   ) -> dict:
    """Order the final map by x/y column, write it with its spatial index; the result carries the record
    (``how``: the resolved dynamic-point rule and deskewing, recorded with it)."""
    from lidpm_data import geometry as G
    from lidpm_data.store import Store, digest_arrays

    c = BuildConfig(**cfg)
    order, index = G.cell_order(part.points, c.map_index_cell)
    pts, labels = part.points[order], part.labels[order]
    intensity = None if part.intensity is None else part.intensity[order]
    st = Store(store, "a")
    st.write_map(seq, pts, labels, index.keys, index.offsets, intensity)
    record = {"params": c.stage_digest("map"), "inputs": {"raw": raw_digest}, "digest": digest_arrays(pts, labels),
              "counts": {"points": int(len(pts)), "scans": int(n_scans)}, "cell": c.map_index_cell,
              "voxel": c.map_voxel, **(how or {"dynamic": "labels", "deskewed": False})}
    return {"status": "done", "seq": seq, "points": int(len(pts)), "record": record}


def crop_scan(pts: np.ndarray, labels: np.ndarray | None, pose: np.ndarray, c: BuildConfig, map_query,
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The crops of one scan: (input row indices, ground-truth map rows, ground-truth lidar points).

    ``map_query(center, radius) -> (world points, map rows)`` returns a superset of the map points near
    ``center`` (the column index of the map)."""
    from lidpm_data import geometry as G

    xyz = pts[:, :3]
    keep = G.range_mask(xyz, c.input_min_range, c.input_max_range) & G.z_mask(xyz, c.input_min_z)
    if c.input_static_filter:
        if labels is None:
            raise DataError(None, "input_static_filter needs labels")
        sem = labels & 0xFFFF
        keep &= (sem > c.static_label_min) & (sem < c.static_label_max)
    input_idx = np.flatnonzero(keep)
    if len(input_idx) == 0:
        raise DataError(None, "no points left in the input crop")
    scan_in = xyz[input_idx]
    center = pose[:3, 3]
    world, rows = map_query(center, c.gt_max_range)
    near = np.flatnonzero(G.within(world, center, c.gt_max_range))
    local = G.to_lidar(world[near], pose)
    keep = G.z_mask(local, c.gt_min_z)  # z and the viewpoint mask on the same rows: one selection at the end
    keep &= G.viewpoint_mask(scan_in, local, c.viewpoint_voxel)
    kept = np.flatnonzero(keep)
    return input_idx, rows[near[kept]], local[kept]


@functools.lru_cache(maxsize=8)
def _map_index(store, seq: str, map_digest: str):
    """The map's column index, read once per process and map version."""
    from lidpm_data.store import Store

    return Store(store, "r").map_index(seq)


@functools.lru_cache(maxsize=12)
def _map_chunk(store, seq: str, map_digest: str, k: int) -> np.ndarray:
    """One decoded chunk of the map's points (3 MB), kept per process: neighbouring scans of a worker read
    nearly the same chunks. Keyed by the map's digest, so a rebuilt map is never served stale."""
    from lidpm_data.store import Store

    block = Store(store, "r").map_chunk(seq, k)
    block.flags.writeable = False
    return block


def _crop_into(st, seq: str, i: int, c: BuildConfig, raw: dict, map_digest: str,
               ) -> tuple[dict, np.ndarray | None, np.ndarray | None]:
    """Crop scan ``i`` and write its crop rows: (task result with the record, cropped input, ground-truth
    crop). ``raw``: the scan's raw record (digest, counts, source)."""
    from lidpm_data.store import digest_arrays

    source = raw.get("source")
    rows = st.read_stage(seq, i, "raw", raw.get("counts", {}))
    pts, labels = rows["points"], rows.get("labels")
    pose = st.pose(seq, i)
    index = _map_index(st.loc, seq, map_digest)

    def chunk(k: int) -> np.ndarray:
        return _map_chunk(st.loc, seq, map_digest, k)

    try:
        input_idx, gt_rows, gt = crop_scan(pts, labels, pose, c,
                                           lambda ctr, r: st.map_rows(seq, index.ranges_near(ctr, r), chunk=chunk))
        if len(gt_rows) == 0:
            raise DataError(None, "empty ground-truth crop (no map point near the scan)")
    except DataError as exc:
        return _bad(seq, i, "crop", DataError(source, exc.problem)), None, None
    in32, gt32 = input_idx.astype(np.uint32), gt_rows.astype(np.uint32)
    st.write_stage_rows(seq, i, "crop", {"input_index": in32, "gt_index": gt32})
    record = {"params": c.stage_digest("crop"), "inputs": {"raw": raw.get("digest"), "map": map_digest},
              "digest": digest_arrays(in32, gt32), "counts": {"input": int(len(in32)), "gt": int(len(gt32))}}
    res = {"status": "done", "seq": seq, "i": i, "points": int(len(gt32)), "record": record}
    return res, np.ascontiguousarray(pts[input_idx, :3]), gt


def task_crop(store, seq: str, i: int, cfg: dict, raw: dict, map_digest: str) -> dict:
    from lidpm_data.store import Store

    return _crop_into(Store(store, "a"), seq, i, BuildConfig(**cfg), raw, map_digest)[0]


def sample_scan(scan_in: np.ndarray, gt: np.ndarray, seq: str, i: int, c: BuildConfig) -> dict[str, np.ndarray]:
    """The fixed-size clouds of one scan (all draws seeded by (seed, sequence, scan))."""
    from lidpm_data import geometry as G

    return {
        "scan": G.fps_sample(scan_in, c.n_scan, c.fps_method),
        "gt": G.uniform_sample(gt, c.n_gt, G.scan_rng(c.seed, seq, i, 1)),
        "disc": G.ground_disc(c.n_disc, c.disc_radius, c.lidar_height, G.scan_rng(c.seed, seq, i, 2)),
    }


def _sample_into(st, seq: str, i: int, c: BuildConfig, scan_in: np.ndarray, gt: np.ndarray, crop_digest: str,
                 ) -> dict:
    out = sample_scan(scan_in, gt, seq, i, c)
    st.write_stage_rows(seq, i, "sample", out)
    record = {"params": c.stage_digest("sample"), "inputs": {"crop": crop_digest},
              "counts": {k: int(len(v)) for k, v in out.items()}}
    return {"status": "done", "seq": seq, "i": i, "points": int(len(out["gt"])), "record": record}


def task_sample(store, seq: str, i: int, cfg: dict, raw: dict, crop: dict) -> dict:
    """Sample one scan from its stored crops (``raw``, ``crop``: the scan's records)."""
    from lidpm_data.geometry import to_lidar
    from lidpm_data.store import Store, take_rows

    st = Store(store, "a")
    pts = st.read_stage(seq, i, "raw", raw.get("counts", {}))["points"]
    idx = st.read_stage(seq, i, "crop", crop.get("counts", {}))
    scan_in = np.ascontiguousarray(pts[idx["input_index"].astype(np.int64), :3])
    gt = to_lidar(take_rows(st._array(f"sequences/{seq}/map/points"), idx["gt_index"].astype(np.int64)),
                  st.pose(seq, i))
    return _sample_into(st, seq, i, BuildConfig(**cfg), scan_in, gt, crop.get("digest"))


def task_crop_sample(store, seq: str, i: int, cfg: dict, raw: dict, map_digest: str, sample: dict) -> dict:
    """Crop and sample one scan in one task: the sample stage takes the crops from memory instead of reading
    them back. Each stage still gets its own record (the driver stores the crop's first), so an interruption
    between the two leaves a done crop and a missing sample. ``sample``: the scan's current sample record
    (a recomputed crop that comes out identical keeps it). Result: ``{"crop": ..., "sample": ...}``."""
    from lidpm_data.store import Store

    st = Store(store, "a")
    c = BuildConfig(**cfg)
    crop, scan_in, gt = _crop_into(st, seq, i, c, raw, map_digest)
    if crop["status"] != "done":
        return {"crop": crop, "sample": None}
    digest = crop["record"]["digest"]
    if sample.get("done") and sample.get("params") == c.stage_digest("sample") and \
            sample.get("inputs") == {"crop": digest}:  # the same crop came out
        return {"crop": crop, "sample": {"status": "current", "seq": seq, "i": i}}
    return {"crop": crop, "sample": _sample_into(st, seq, i, c, scan_in, gt, digest)}


# ----------------------------------------------------------------------------- graphs
def raw_digest_of(st, seq: str) -> str:
    from lidpm_data.store import digest_json

    return digest_json([[i, st.scan_record(seq, i, "raw").get("digest")] for i in st.map_scans(seq)])


def merge_graph(level: list, seq: str):
    """The delayed merge of a sequence's partial maps ``level``, pairwise in a binary tree (an empty map when
    there are none)."""
    from dask import delayed

    depth = 0
    while len(level) > 1:
        nxt = [delayed(task_map_merge, pure=True)(level[k], level[k + 1],
                                                  dask_key_name=f"map-merge-{seq}-{depth}-{k}")
               for k in range(0, len(level) - 1, 2)]
        if len(level) % 2:
            nxt.append(level[-1])
        level, depth = nxt, depth + 1
    if not level:
        from lidpm_data.geometry import MapPart

        return delayed(MapPart.empty)()
    return level[0]


def map_graph(store, seq: str, scans: list[int], cfg: BuildConfig, raw_digest: str,
              raw_counts: dict[int, dict] | None = None, how: dict | None = None):
    """Delayed map build of one sequence: (final delayed, [(leaf delayed, number of scans)]).
    ``raw_counts``: {scan: raw record counts} (default: read from the store); ``how``: {"dynamic": resolved
    rule, "deskewed": bool} (default: labels, no deskewing)."""
    from dask import delayed

    if raw_counts is None:
        from lidpm_data.store import Store

        st = Store(store, "r")
        raw_counts = {i: st.scan_record(seq, i, "raw").get("counts", {}) for i in scans}
    how = how or {"dynamic": "labels", "deskewed": False}
    size = cfg.map_chunk_scans
    chunks = [scans[k:k + size] for k in range(0, len(scans), size)]
    cd = cfg.model_dump()
    win = cfg.visibility_window if how["dynamic"] in ("visibility", "both") else None

    def window(ch: list[int]) -> dict[int, dict] | None:
        if win is None:
            return None
        return {j: raw_counts[j] for j in scans if ch[0] - win <= j <= ch[-1] + win}

    level = [delayed(task_map_leaf, pure=True)(store, seq, ch, cd, [raw_counts[i] for i in ch], how["dynamic"],
                                               how["deskewed"], window(ch), dask_key_name=f"map-leaf-{seq}-{k}")
             for k, ch in enumerate(chunks)]
    leaves = [(d, len(ch)) for d, ch in zip(level, chunks, strict=True)]
    final = delayed(task_map_write, pure=True)(store, seq, merge_graph(level, seq), cd, raw_digest, len(scans), how,
                                               dask_key_name=f"map-write-{seq}")
    return final, leaves


# ----------------------------------------------------------------------------- the build
def resolve_config(st_config: dict | None, requested: BuildConfig | None, force: list[str]) -> BuildConfig:
    """The config of this build: the requested one, else the store's, else the defaults. A requested
    config that changes a stage's parameters needs ``--force`` of that stage (or an earlier one). A store
    keeps what it was built with (:meth:`BuildConfig.from_store`)."""
    if requested is None:
        return BuildConfig.from_store(st_config) if st_config else BuildConfig()
    if not st_config:
        return requested
    old = BuildConfig.from_store(st_config)
    changed = requested.changed_stages(old)
    if not changed:
        return requested
    first = min(changed, key=STAGES.index)
    if not force or min(STAGES.index(f) for f in force) > STAGES.index(first):
        fields = ", ".join(f for st in STAGES for f in changed.get(st, []))
        raise DataError(None, f"the config changes {fields} (stage '{first}') of a store built with other "
                              f"settings; add --force {first} to recompute it and what depends on it, "
                              "or build into a new store")
    return requested


POSE_SOURCES = ("file", "kiss-icp")


def build(dataset: str | Path, store_path: str | Path, *, sequences: list[str] | None = None,
          scheduler: str = "synchronous", workers: int | None = None, config: BuildConfig | None = None,
          force: list[str] | tuple[str, ...] = (), skip_bad: bool = False,
          progress: Progress | None = None, until: str | None = None,
          storage_options: dict | None = None, poses: str = "file", fmt: str = "auto",
          reader_options: dict | None = None) -> BuildResult:
    """Build (or complete) a store from any drive a reader takes (:mod:`lidpm_data.readers`: a SemanticKITTI
    tree, a folder of clouds, the field's datasets; ``fmt``: the reader, ``auto`` detects it; ``reader_options``:
    its settings, e.g. ``scenes``); ``until`` stops after that stage. ``dataset`` and ``store_path`` are local
    paths or fsspec URLs (``storage_options`` for their filesystems; never written anywhere). ``poses``:
    ``file`` (the dataset's) or ``kiss-icp`` (estimated with KISS-ICP for drives without poses). The store is
    written under its writer lock (:mod:`lidpm_data.store.lock`)."""
    from lidpm_data.readers import open_dataset
    from lidpm_data.storage import Location, as_path, remote_errors
    from lidpm_data.store import is_store
    from lidpm_data.store.lock import LOCK_NAME, remove_if_only_lock, writer_lock

    progress = progress or (lambda stage, adv, total: None)
    force = sorted({parse_stage(f) for f in force}, key=STAGES.index)
    forced = set(STAGES[STAGES.index(force[0]):]) if force else set()
    last = STAGES.index(parse_stage(until)) if until else len(STAGES) - 1
    if poses not in POSE_SOURCES:
        raise DataError(None, f"--poses {poses!r}: use file (the dataset's poses) or kiss-icp (estimate them)")
    dataset = as_path(dataset, storage_options)  # absolute: workers (a tcp:// cluster) run elsewhere
    ds = open_dataset(dataset, fmt, sequences, **(reader_options or {}))
    seqs = ds.sequences
    loc = Location(store_path, storage_options)
    where = loc.local if loc.is_local else str(loc)
    seq_objs = ds.drives
    for so in seq_objs.values():
        if len(so) == 0:
            raise DataError(so.path, "no scans")
        if not so.has_poses and poses != "kiss-icp":
            raise DataError(so.path, f"no poses: this {so.info.reader} drive has {so.info.pose_source}; pass "
                                     "--poses kiss-icp to estimate them from the scans (KISS-ICP lidar odometry)")
        if config is not None:  # map_dynamic: labels on a label-free drive fails now
            config.resolve_dynamic(so.has_labels, so.info.labels_mark_motion)

    if loc.is_local and loc.local.exists() and not loc.local.is_dir():
        raise DataError(where, "is a file, not a store folder")
    if not is_store(loc) and any(n != LOCK_NAME for n in loc.listdir()):
        raise DataError(where, "exists and is not a lidpm store")  # before a lock is put into it
    runner = Runner(scheduler, workers)  # an unknown or unreachable scheduler fails before anything is written
    created = not loc.exists()
    try:
        if loc.is_local:
            loc.local.mkdir(parents=True, exist_ok=True)
        with remote_errors(str(where)), naming_path(where), writer_lock(loc, "lidpm-data build"):
            return _build_locked(dataset, loc, seqs, seq_objs, runner, config, force, forced, last, skip_bad,
                                 progress)
    finally:
        runner.close()
        if created and loc.is_local:
            remove_if_only_lock(loc.local)  # failed before the store existed: leave no empty folder


def _build_locked(dataset, loc, seqs: list[str], seq_objs: dict, runner: Runner, config: BuildConfig | None,
                  force: list[str], forced: set[str], last: int, skip_bad: bool, progress: Progress) -> BuildResult:
    """:func:`build` once its inputs are checked and it holds the store's writer lock."""
    from lidpm_data.storage import display_url
    from lidpm_data.store import Store, create_store, is_store

    from . import __version__

    if is_store(loc):
        st = Store(loc, "a")
        cfg = resolve_config(st.config, config, force)
        if cfg.model_dump() != st.config:
            st.write_root_attrs(config=cfg.model_dump())
    else:
        cfg = config or BuildConfig()
        st = create_store(loc, cfg.model_dump(), display_url(str(dataset.resolve())), f"lidpm {__version__}")
    for s, so in seq_objs.items():
        seq_poses, pose_source = _sequence_poses(st, s, so, progress)
        st.init_sequence(s, so.scan_ids, seq_poses, so.calib_tr, display_url(str(so.path.resolve())),
                         so.point_bound(), pose_source=pose_source,
                         drive={**so.info.record(), "scan_period": so.scan_period()},
                         times=so.info.time_source == "per point", stamps=so.stamps)
    for s in seqs:  # --force: drop the stage and its dependents (records first)
        for stage in reversed(STAGES):
            if stage in forced:
                st.remove_stage(s, stage)
        if "raw" in forced:
            for i in range(st.n_scans(s)):
                st.clear_bad(s, i)
    st.flush_records()

    result = BuildResult(store=loc.local if loc.is_local else str(loc), sequences=seqs)
    try:
        with runner:  # closed here, or by build() after an early error
            _build_stages(runner, st, loc, seqs, seq_objs, cfg, last, progress, result, skip_bad)
    finally:
        st.flush_records()
    st.write_root_attrs(complete=all(v in ("done", "bad") for s in st.sequences  # one status per sequence
                                     for v in st.status(s, "sample").values()))
    st.write_summaries()  # what info reads instead of every record
    st.consolidate()
    return result


def _sequence_poses(st, seq: str, so, progress: Progress) -> tuple[np.ndarray, dict | str | None]:
    """(lidar poses, how they were made) of a drive about to be initialised: the dataset's (None for a
    SemanticKITTI poses.txt, which the store names itself; the reader's words otherwise), or the store's earlier
    KISS-ICP estimate for the same scans, or a new KISS-ICP estimate."""
    if so.has_poses:
        return so.poses(), None if so.info.reader == "semantickitti" else so.info.pose_source
    done = st.sequence_attrs(seq) if seq in st.sequences else {}
    if done.get("scan_ids") == list(so.scan_ids) and isinstance(done.get("pose_source"), dict):
        return st.poses(seq), done["pose_source"]  # estimated by an earlier (interrupted) build
    from lidpm_data.drive.odometry import OdometryConfig, estimate_poses

    n = len(so)
    progress("poses", 0, n)
    period = so.scan_period() or 0.1

    def read(i: int):
        try:
            scan = so.read(i)
        except DataError as exc:
            raise DataError(exc.path or so.source(i), f"{exc.problem} (reading the scans to estimate poses)") \
                from None
        return scan.xyz, None if scan.time is None else scan.time / period

    cfg = OdometryConfig(deskew=_sweeping(so, read(n // 2)[0]))
    est = estimate_poses(n, read, cfg, progress=lambda k, total: progress("poses", 1, total))
    return est.poses, est.record()


#: The drives' time sources (:data:`lidpm_data.readers.base.TIME_SOURCES`) whose scans carry a sweep to undo.
SWEPT_SOURCES = ("per point", "swept")


def _sweeping(so, xyz: np.ndarray) -> bool:
    """Whether a drive's scans carry sweep distortion: its reader gives per-point times (the data says so), or
    the scans are neither declared instantaneous nor motion compensated and look as the sensor recorded them
    (their rings fit their lasers' cones; motion-compensated files such as KITTI odometry's do not)."""
    source = so.info.time_source
    if source != "none":
        return source in SWEPT_SOURCES
    from lidpm_data.drive.rings import recover_rings

    try:
        return recover_rings(xyz).as_recorded
    except DataError:
        return False


def _map_how(st, seq: str, so, cfg: BuildConfig) -> dict:
    """The resolved dynamic-point rule and deskewing of a sequence's map. ``deskew: auto`` follows the drive's
    time source; a drive without one (no times, nothing declared) is judged from its scans and poses
    (:func:`_judge_sweep`)."""
    how = {"dynamic": cfg.resolve_dynamic(so.has_labels, so.info.labels_mark_motion), "deskewed": cfg.deskew == "on"}
    good = st.map_scans(seq)
    if cfg.deskew == "auto" and good:
        how["deskewed"] = _judge_sweep(st, seq, so, cfg, good)
    return how


#: ``deskew: auto`` on a drive without times: scan pairs this many scans apart, at most this many pairs.
SWEEP_PAIR_GAP, SWEEP_PAIRS = 3, 3


def _judge_sweep(st, seq: str, so, cfg: BuildConfig, good: list[int]) -> bool:
    """``deskew: auto`` for one drive: per-point times say swept, a compensated or instantaneous drive is not;
    otherwise the scans must look as recorded (their rings fit their lasers' cones) and a majority of scan pairs
    must agree better deskewed (:func:`~lidpm_data.drive.deskew.pair_says_swept`)."""
    from lidpm_data.drive.deskew import pair_says_swept

    if so.info.time_source != "none":
        return so.info.time_source in SWEPT_SOURCES

    def xyz(i: int) -> np.ndarray:
        return st.read_stage(seq, i, "raw", st.scan_record(seq, i, "raw").get("counts", {}))["points"][:, :3]

    if not _sweeping(so, xyz(good[len(good) // 2])):
        return False
    gap = min(SWEEP_PAIR_GAP, len(good) - 1)
    if gap < 1:
        return True  # one scan: as recorded, nothing to compare it with
    starts = sorted({int(k) for k in np.linspace(0, len(good) - 1 - gap, SWEEP_PAIRS).round()})
    poses = st.poses(seq)
    votes = []
    for k in starts:
        a, b = good[k], good[k + gap]
        verdict = pair_says_swept(xyz(a), xyz(b), poses[a], poses[b], st.sweep_motion(seq, a), st.sweep_motion(seq, b),
                                  cfg.sweep())
        if verdict is not None:
            votes.append(verdict)
    return not votes or sum(votes) * 2 > len(votes)


def _build_stages(runner, st, loc, seqs, seq_objs, cfg, last, progress, result, skip_bad) -> None:
    from dask import delayed

    cd = cfg.model_dump()
    # ---------------------------------------------------------------- raw
    rep = StageReport("raw")
    todo = []
    for s in seqs:
        for i, state in st.status(s, "raw").items():
            rep.total += 1
            if state == "done":
                rep.already += 1
            elif state != "bad":
                todo.append((s, i))
    drive = {s: delayed(so, traverse=False, name=f"drive-{s}") for s, so in seq_objs.items()}  # one node a drive
    items = [delayed(task_raw, pure=True)(loc, s, i, drive[s], dask_key_name=f"raw-{s}-{i}") for s, i in todo]
    rep.known_bad = sum(1 for s in seqs for i in range(st.n_scans(s)) if st.bad(s, i))
    _run_stage(runner, rep, items, progress, result, st, skip_bad)
    result.reports.append(rep)
    st.flush_records()
    if last < 1:
        return

    # ---------------------------------------------------------------- map
    rep = StageReport("map", unit="sequences")
    finals, watch, scan_total = [], [], 0
    for s in seqs:
        rep.total += 1
        if st.status(s, "map")[0] == "done":
            rep.already += 1
            continue
        good = st.map_scans(s)
        counts = {i: st.scan_record(s, i, "raw").get("counts", {}) for i in good}
        final, leaves = map_graph(loc, s, good, cfg, raw_digest_of(st, s), counts, _map_how(st, s, seq_objs[s], cfg))
        finals.append(final)
        watch.extend(leaves)
        scan_total += len(good)
    t0 = time.perf_counter()
    if finals:
        progress("map", 0, scan_total)
        hooks = [(d, lambda n=n: progress("map", n, scan_total)) for d, n in watch]
        outs = runner.run(finals, watch=hooks)
        for o in outs:
            st.put_record(o["seq"], "map", 0, o["record"])
        st.flush_records()
        rep.computed = len(outs)
        rep.points = sum(o["points"] for o in outs)
    rep.seconds = time.perf_counter() - t0
    result.reports.append(rep)

    # ---------------------------------------------------------------- crop, sample
    reps = {stage: StageReport(stage) for stage in ("crop", "sample")[: last - 1]}
    for s in seqs:
        for stage in reps:
            st.prepare_stage(s, stage)
    todo = {stage: [] for stage in reps}
    for stage, rep in reps.items():
        for s in seqs:
            for i, state in st.status(s, stage).items():
                if state == "bad":
                    continue
                rep.total += 1
                if state == "done":
                    rep.already += 1
                else:
                    todo[stage].append((s, i))
    if "sample" in reps:  # a scan missing both stages is cropped and sampled in one task
        fused = sorted(set(todo["crop"]) & set(todo["sample"]))
        sample_only = sorted(set(todo["sample"]) - set(fused))
        crop_only = sorted(set(todo["crop"]) - set(fused))
    else:
        fused, sample_only, crop_only = [], [], todo.get("crop", [])

    def raw_of(s: str, i: int) -> dict:
        r = st.scan_record(s, i, "raw")
        return {k: r.get(k) for k in ("digest", "counts", "source")}

    def map_of(s: str) -> str:
        return st.map_record(s).get("digest")

    items = [delayed(task_crop_sample, pure=True)(loc, s, i, cd, raw_of(s, i), map_of(s),
                                                  st.scan_record(s, i, "sample"),
                                                  dask_key_name=f"crop-sample-{s}-{i}")
             for s, i in fused]
    kinds = ["both"] * len(fused) + ["crop"] * len(crop_only) + ["sample"] * len(sample_only)
    items += [delayed(task_crop, pure=True)(loc, s, i, cd, raw_of(s, i), map_of(s), dask_key_name=f"crop-{s}-{i}")
              for s, i in crop_only]
    items += [delayed(task_sample, pure=True)(loc, s, i, cd, raw_of(s, i), st.scan_record(s, i, "crop"),
                                              dask_key_name=f"sample-{s}-{i}")
              for s, i in sample_only]
    for rep in reps.values():
        rep.fused = bool(fused)
    if reps:
        _run_stages(runner, reps, items, kinds, progress, result, st, skip_bad)
        result.reports.extend(reps.values())


def _run_stage(runner: Runner, rep: StageReport, items: list, progress: Progress, result: BuildResult,
               st, skip_bad: bool) -> None:
    _run_stages(runner, {rep.stage: rep}, items, [rep.stage] * len(items), progress, result, st, skip_bad)


def _run_stages(runner: Runner, reps: dict[str, StageReport], items: list, kinds: list[str], progress: Progress,
                result: BuildResult, st, skip_bad: bool) -> None:
    """Run the tasks of one or more per-scan stages; ``kinds[k]`` is the stage of ``items[k]``, or ``both``
    for a fused crop + sample task. Bad scans raise (or are recorded with ``skip_bad``) after all ran."""
    t0 = time.perf_counter()
    totals = {stage: sum(k in (stage, "both") for k in kinds) for stage in reps}
    for stage in reps:
        progress(stage, 0, totals[stage])
    bad: list[dict] = []

    def count(stage: str, out: dict | None) -> None:
        if out is None:
            return
        if out["status"] == "bad":
            bad.append(dict(out))  # the runner empties the result after this
        elif out["status"] == "current":
            reps[stage].already += 1
        else:
            st.put_record(out["seq"], stage, out["i"], out["record"])  # the rows are written: now it is done
            reps[stage].computed += 1
            reps[stage].points += int(out.get("points", 0))
        progress(stage, 1, totals[stage])

    def on_item(k: int, out: dict) -> None:
        if kinds[k] == "both":
            count("crop", out["crop"])
            count("sample", out["sample"])
            if out["sample"] is None:  # the crop was bad: the sample bar still moves on
                progress("sample", 1, totals["sample"])
        else:
            count(kinds[k], out)

    runner.run(items, on_item=on_item, gil_bound="sample" in reps, keep=False)  # the records are stored as they come
    for rep in reps.values():
        rep.seconds = time.perf_counter() - t0
    bad.sort(key=lambda b: (b["seq"], b["i"]))
    if bad and not skip_bad:
        first = bad[0]
        more = f" ({len(bad) - 1} more bad scan(s); --skip-bad records them and goes on)" if len(bad) > 1 else \
            " (--skip-bad records it as bad and goes on)"
        raise DataError(first["path"], first["problem"] + more)
    for b in bad:
        st.mark_bad(b["seq"], b["i"], b["stage"], b["path"], b["problem"])
        reps[b["stage"]].bad += 1
    result.bad.extend(bad)


# ----------------------------------------------------------------------------- the embedded default dataset
#: The synthetic world ``lidpm-data build STORE`` uses when no DATASET is given (small, so a demo is quick).
DEMO_SYNTH = {"sequences": ["00"], "n_scans": 30, "seed": 0, "n_azimuth": 1024}


def cache_dir() -> Path:
    """``$LIDPM_CACHE`` or ``~/.cache/lidpm`` (:func:`lidpm_data.storage.cache_root`)."""
    from lidpm_data.storage import cache_root

    return cache_root()


def synthetic_dataset(settings: dict | None = None, progress: Callable[[str, int, int], None] | None = None,
                      ) -> Path:
    """The embedded synthetic world, generated once into the cache (``synth-v1-<digest>``) and reused."""
    import os
    import shutil

    from lidpm_data.store import digest_json
    from lidpm_data.synth import SynthConfig, generate_world

    cfg = SynthConfig(**(settings or DEMO_SYNTH))
    target = cache_dir() / f"synth-v1-{digest_json(cfg.model_dump())}"
    if (target / "sequences").is_dir() and (target / "synth-config.json").is_file():
        return target
    tmp = target.with_name(f".{target.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    generate_world(tmp, cfg, progress=progress)
    (tmp / "synth-config.json").write_text(cfg.model_dump_json(indent=2))
    try:
        os.replace(tmp, target)
    except OSError:  # another process finished first: use its copy
        shutil.rmtree(tmp, ignore_errors=True)
    return target
