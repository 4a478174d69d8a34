"""Resample whole inputs with a new beam pattern and write a SemanticKITTI tree (or, for a build store's
stage, a set of the store: :func:`resample_to_store`).

Inputs (:func:`plan_inputs`): one point-cloud file, a folder of point-cloud files (both become sequence ``00``),
a SemanticKITTI tree / sequence folder, or a build store (:mod:`lidpm_data.store`) with a stage: ``raw`` (the
ingested scans, with remission and labels), ``gt`` (the ground-truth crops, labels from the map), ``scene``
(each scan's sequence scene: the scan plus the drive's map around it, :mod:`pipelines.scenes`; no model) or
``run:NAME`` (a run's completions: by default their scenes, the scan, the map and the completed points where
no scan of a window saw anything; or ``--source fused|completion|scan``). Each scan goes through
:func:`lidpm_data.sensors.resample.resample`; the result is written by :func:`resample_to_kitti` as::

    OUT/sequences/SS/velodyne/NNNNNN.bin    float32 x, y, z, intensity (new sensor frame)
    OUT/sequences/SS/labels/NNNNNN.label    when the source has labels (carried from the source points)
    OUT/sequences/SS/calib.txt              always: the source's Tr (identity when it had none), KITTI's P0
    OUT/sequences/SS/poses.txt              when the source has poses: the new sensor's poses in KITTI's camera
                                            convention (Tr @ P @ inv(Tr)), one line per scan index up to the
                                            last written scan, so ``poses[int(stem)]`` is the scan's pose
    OUT/sequences/SS/source/NNNNNN.bin      for scenes: one uint8 per point, 0 observed, 1 map, 2 completed
    OUT/sequences/SS/sources.txt            for file / folder inputs: output scan id <TAB> source file
    OUT/sequences/SS/resample.json          the settings, the sensor spec and the input

Ring ids are not a column of KITTI ``.bin`` files; every point lies exactly on its beam's elevation, so
``sensor.nearest_row(elevation)`` gives it back. Each sequence is written to a temporary folder and renamed
into place: a failing scan leaves nothing behind.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lidpm_data.errors import DataError, naming_path
from lidpm_data.formats import kitti
from lidpm_data.formats.pointio import SUFFIXES, cloud_format, read_cloud
from lidpm_data.readers.folder import cloud_files, file_scan_ids
from lidpm_data.sensors import Sensor
from lidpm_data.sensors.resample import ResampleConfig, resample

from . import __version__

Loaded = tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray | None, np.ndarray | None]
# xyz, intensity, labels, secondary (the z-buffer's ranks: a fused scene's or a scene's completed points go after
# the measured ones), source (a scene's provenance per point: 0 observed, 1 map, 2 completed)
RUN_SOURCES = ("scene", "fused", "completion", "scan")
FUSED_SIDECAR = ".fused.json"  # NAME.ply + NAME.fused.json: a fused scene written next to a file completion
Progress = Callable[[str, int, int], None]  # (sequence, scans done overall, scans total)


@dataclass
class ScanRef:
    scan_id: str  # output file stem (six digits)
    source: Path  # the file the scan comes from (for messages and sources.txt)
    load: Callable[[], Loaded]
    index: int | None = None  # the scan index in a build store input


@dataclass
class SequencePlan:
    sequence: str
    scans: list[ScanRef]
    poses: np.ndarray | None = None  # (S, 4, 4) lidar frame, one per scan
    tr: np.ndarray | None = None  # velodyne -> camera, when the source had calib.txt
    from_files: bool = False  # file / folder input: write sources.txt


@dataclass
class ResampleSummary:
    sequences: dict[str, dict] = field(default_factory=dict)  # seq -> {scans, points, rings (per-ring counts)}
    seconds: float = 0.0
    kept: int = 0  # scans an earlier, interrupted run of the same job had finished (not resimulated again)

    @property
    def n_scans(self) -> int:
        return sum(v["scans"] for v in self.sequences.values())


# ----------------------------------------------------------------------------- inputs
def observed_prefix(n: int, observed: int) -> np.ndarray:
    """The secondary flags of a fused scene of ``n`` points whose first ``observed`` rows are the scan's."""
    return np.arange(n) >= int(observed)


@dataclass(frozen=True)
class CloudLoad:
    """A cloud file; a fused scene (``NAME.fused.json`` beside it) marks its completed points secondary.
    Picklable (like every loader here), so the scans of a plan can be resimulated in worker processes."""

    path: Path

    def __call__(self) -> Loaded:
        c = read_cloud(self.path)
        sidecar = self.path.with_name(self.path.name.split(".")[0] + FUSED_SIDECAR)
        secondary = None
        if sidecar.is_file():
            try:
                secondary = observed_prefix(len(c), json.loads(sidecar.read_text())["observed"])
            except (OSError, ValueError, KeyError, TypeError):
                raise DataError(sidecar, "unreadable fused-scene record (expected JSON with 'observed')") from None
        return c.xyz, c.intensity, c.label, secondary, None


@dataclass(frozen=True)
class DriveLoad:
    """Scan ``index`` of a drive opened by a reader (:mod:`lidpm_data.readers`; picklable, as the drive is)."""

    drive: object
    index: int

    def __call__(self) -> Loaded:
        scan = self.drive.read(self.index)
        return scan.xyz, scan.intensity, scan.labels, None, None


STORE_STAGES = "raw, gt, scene or run:NAME"


def is_store(path, storage_options: dict | None = None) -> bool:
    """A folder or URL whose zarr.json names the lidpm store format."""
    from lidpm_data.store import is_store as _is_store

    return _is_store(path, storage_options)


def fused_scene(store, run: str, seq: str, i: int) -> Loaded:
    """The fused scene of a run's scan: the stored one, or (runs made before fusion) fused now from the raw
    scan and the completion with the run's fusion settings."""
    if (seq, i) in set(store.fused_keys(run)):
        arrays, attrs = store.read_fused(run, seq, i)
        pts = arrays["points"]
        return pts, arrays.get("intensity"), arrays.get("labels"), observed_prefix(len(pts), attrs["observed"]), None
    from lidpm_data.drive.fusion import FusionConfig, fuse

    raw, lab = store.read_raw(seq, i)
    saved = store.run_config(run).get("fusion", {})
    saved = {"snap": False, **saved}  # runs made before snapping existed are fused as they were made
    fz = fuse(raw[:, :3], store.read_run(run, seq, i), FusionConfig(**saved), labels=lab, intensity=raw[:, 3])
    return fz.xyz, fz.intensity, fz.labels, ~fz.observed, None


def run_scene(scenes, run: str, seq: str, i: int, same_origin: bool = False) -> Loaded:
    """The sequence scene of a run's scan: the stored one, or (runs made without scenes) built now from the
    store's map and the run's completion (``same_origin``: for a sensor at the scan's origin)."""
    from .scenes import scene_ranks

    store = scenes.store
    if (seq, i) in set(store.scene_keys(run)):
        sc = scenes.stored_scene(run, seq, i, same_origin)
    else:
        sc = scenes.scene(seq, i, completion=store.read_run(run, seq, i), same_origin=same_origin)
    return sc.xyz, sc.intensity, sc.labels, scene_ranks(sc), sc.source


@functools.lru_cache(maxsize=4)
def _store_readers(path: str, options: str):
    """(store, its scenes, a per-sequence cache of map labels) per process, opened once."""
    from lidpm_data.store import open_store

    from .scenes import StoreScenes

    store = open_store(path, storage_options=json.loads(options) or None)
    return store, StoreScenes(store), {}


@dataclass(frozen=True)
class StoreLoad:
    """Scan ``(seq, i)`` of a store stage: ``raw``, ``gt``, ``scene``, or ``run:NAME`` with its ``source``."""

    path: str
    options: str  # JSON storage options (they travel to worker processes in memory only)
    stage: str
    source: str | None
    seq: str
    i: int
    same_origin: bool = False  # scenes for a sensor at the scan's own origin (hidden map points left out)

    def __call__(self) -> Loaded:
        store, scenes, map_labels = _store_readers(self.path, self.options)
        seq, i, stage, source = self.seq, self.i, self.stage, self.source
        if stage == "raw" or source == "scan":
            pts, lab = store.read_raw(seq, i)
            return pts[:, :3], pts[:, 3], lab, None, None
        if stage == "gt":
            if seq not in map_labels:
                map_labels[seq] = store.read_map(seq)[1]
            _, gidx = store.read_crop_index(seq, i)
            return store.read_gt(seq, i), None, map_labels[seq][gidx].astype(np.uint32), None, None
        if stage == "scene":
            sc = scenes.scene(seq, i, same_origin=self.same_origin)
            return sc.xyz, sc.intensity, sc.labels, None, sc.source
        if source == "scene":
            return run_scene(scenes, stage[4:], seq, i, self.same_origin)
        if source == "fused":
            return fused_scene(store, stage[4:], seq, i)
        return store.read_run(stage[4:], seq, i), None, None, None, None


def _store_plans(path, stage: str | None, sequences: list[str] | None, source: str | None = None,
                 storage_options: dict | None = None) -> list[SequencePlan]:
    from lidpm_data.store import open_store

    store = open_store(path, storage_options=storage_options)
    path = store.path  # a local Path, or the URL without credentials
    is_run = stage is not None and stage.startswith("run:")
    if source is not None and not is_run:
        raise DataError(path, f"--source applies to run stages only (--stage run:NAME), not {stage!r}")
    if is_run and (source or "scene") not in RUN_SOURCES:
        raise DataError(path, f"unknown source {source!r}; valid: {', '.join(RUN_SOURCES)}")
    source = source or "scene"
    if stage is None:
        runs = ", ".join(store.run_names()) or "none"
        raise DataError(path, f"is a build store: pick what to resample with --stage {STORE_STAGES} (runs: {runs})")
    seqs = kitti.select_sequences(store.sequences, sequences, path)
    if stage == "raw":
        keys = store.scan_keys("raw", seqs)
    elif stage == "scene":
        keys = [k for k in store.scan_keys("raw", seqs) if store.map_record(k[0]).get("done")]
    elif stage == "gt":
        keys = store.scan_keys("crop", seqs)
    elif stage.startswith("run:") and stage[4:]:
        keys = [k for k in store.run_keys(stage[4:]) if k[0] in seqs]
    else:
        raise DataError(path, f"unknown stage {stage!r}; valid: {STORE_STAGES}")
    if not keys:
        raise DataError(path, f"no scan of stage {stage!r} is built in sequences {', '.join(seqs) or 'none'}")
    options = json.dumps(storage_options or {}, sort_keys=True)

    def loader(seq: str, i: int) -> StoreLoad:
        return StoreLoad(str(path), options, stage, source if is_run else None, seq, i)

    plans = []
    for seq in sorted({k[0] for k in keys}):
        # scans keep the store's numbering; poses.txt has a line for every index up to the last (so that
        # poses[int(stem)] is the scan's pose, as SemanticKITTI readers assume), in KITTI's camera convention
        # with the store's Tr in calib.txt
        idx = sorted(i for s, i in keys if s == seq)
        where = [(path / "sequences" / seq / f"{i:06d}") if isinstance(path, Path)
                 else f"{path}:{seq}/{i:06d}" for i in idx]
        refs = [ScanRef(f"{i:06d}", w, loader(seq, i), i) for i, w in zip(idx, where, strict=True)]
        plans.append(SequencePlan(seq, refs, store.poses(seq)[: idx[-1] + 1], store.calib_tr(seq)))
    return plans


def plan_inputs(path: str | Path, sequences: list[str] | None = None, stage: str | None = None,
                source: str | None = None, storage_options: dict | None = None, fmt: str = "auto",
                reader_options: dict | None = None) -> list[SequencePlan]:
    """What to resample: a cloud file, a folder of cloud files, any dataset a reader takes (a SemanticKITTI tree,
    nuScenes, KITTI-360, ...: ``sequences`` picks sequences, ``fmt`` the reader, ``reader_options`` its settings)
    or a build store (``stage``: raw, gt or run:NAME; for a run, ``source`` fused (default), completion or scan; a
    local path or a URL)."""
    from lidpm_data.storage import is_url

    if is_url(path):
        if not is_store(path, storage_options):
            raise DataError(path, "is no lidpm store (URL inputs must be build stores)")
        return _store_plans(path, stage, sequences, source, storage_options)
    path = Path(path)
    if not path.exists():
        raise DataError(path, "does not exist (expected a point-cloud file, a folder of them, a SemanticKITTI tree "
                              "or a build store)")
    if path.is_dir() and is_store(path):
        return _store_plans(path, stage, sequences, source, storage_options)
    if stage is not None or source is not None:
        raise DataError(path, "--stage and --source apply to a build store input only")
    from lidpm_data.readers import detect_format, open_dataset, posed_pcd

    if path.is_file() and fmt == "auto" and not reader_options:
        try:
            cloud_format(path)  # a cloud file; any other file a reader may take (a bag, a pcap)
        except DataError as exc:
            try:
                fmt = detect_format(path)
            except DataError:
                raise exc from None
        else:
            return [SequencePlan("00", [ScanRef(file_scan_ids([path])[0], path, CloudLoad(path))], from_files=True)]
    if fmt == "auto":  # a dataset a reader takes (SemanticKITTI, nuScenes, posed .pcd files, ...); clouds: below
        try:
            if path.is_dir() and cloud_files(path):
                fmt = posed_pcd.NAME if posed_pcd.detect(path) else "folder"
            else:
                fmt = detect_format(path)
        except DataError:
            fmt = "folder"
    if fmt != "folder" or reader_options:
        plans = []
        for s, drive in open_dataset(path, fmt, sequences, **(reader_options or {})).drives.items():
            refs = [ScanRef(f"{int(sid):06d}", drive.source(i), DriveLoad(drive, i))
                    for i, sid in enumerate(drive.scan_ids)]
            plans.append(SequencePlan(s, refs, drive.poses(), drive.calib_tr))
        return plans
    files = cloud_files(path)
    if not files:
        raise DataError(path, f"no point-cloud files ({', '.join(SUFFIXES)}) and no SemanticKITTI tree here\n"
                              f"{kitti.EXPECTED_TREE}")
    refs = [ScanRef(i, f, CloudLoad(f)) for i, f in zip(file_scan_ids(files), files, strict=True)]
    return [SequencePlan("00", refs, from_files=True)]


# ----------------------------------------------------------------------------- output
def scan_seed(seed: int, sequence: str, index: int) -> int:
    """The ray-drop seed of one scan: a function of the run's seed, the sequence and the scan index."""
    return int(np.random.SeedSequence([int(seed), int(sequence), int(index)]).generate_state(1)[0])


def _check_out(out: Path, plans: list[SequencePlan], source: Path, overwrite: bool) -> None:
    from lidpm_data.storage import is_url

    if out.exists() and not out.is_dir():
        raise DataError(out, "exists and is not a folder")
    if is_url(source):  # a remote input cannot be overwritten by a local output
        for plan in plans:
            target = out / "sequences" / plan.sequence
            if target.exists() and not overwrite:
                raise DataError(target, "exists; pass --overwrite to replace it")
        return
    src = Path(source).resolve()
    src_root = src if src.is_dir() else src.parent
    for plan in plans:
        target = (out / "sequences" / plan.sequence).resolve()
        for ref in plan.scans[:1]:
            if ref.source.resolve().is_relative_to(target):
                raise DataError(out, "would overwrite the input; write the resampled tree somewhere else")
        if target == src_root or src_root.is_relative_to(target):
            raise DataError(out, "would overwrite the input; write the resampled tree somewhere else")
        if target.exists() and not overwrite:
            raise DataError(target, "exists; pass --overwrite to replace it")


def _resample_scan(sequence: str, i: int, load: Callable[[], Loaded], source, sensor: Sensor,
                   config: ResampleConfig):
    """(result, source labels or None) of scan ``i`` of a sequence; errors name the scan's file. A module-level
    function of picklable arguments: worker processes run it."""
    xyz, inten, lab, secondary, tags = load()
    try:
        res = resample(xyz, sensor, config, intensity=inten, labels=lab, seed=scan_seed(config.seed, sequence, i),
                       secondary=secondary)
    except DataError as exc:
        raise DataError(source, exc.problem) from None
    if tags is not None:
        res.source = np.asarray(tags, np.uint8)[res.source_index]
    return res, lab


def _resample_task(args) -> tuple:
    return _resample_scan(*args)


def _for_origin(load, same_origin: bool):
    """A store loader told whether the new sensor sits at the scan's origin (scenes then leave out the map
    points hidden behind what the scan saw); other loaders as they are."""
    import dataclasses

    return dataclasses.replace(load, same_origin=same_origin) if isinstance(load, StoreLoad) else load


#: ``workers=None`` resimulates in one process per core from this many scans on (a worker starts in ~1-2 s).
AUTO_WORKERS_MIN = 16


def _resampled(plans: list[SequencePlan], sensor: Sensor, config: ResampleConfig, summary: ResampleSummary,
               progress: Progress | None, finished: Callable[[SequencePlan, ScanRef], dict | None] | None = None,
               workers: int | None = 1):
    """Per sequence plan, ``(plan, scans)`` where ``scans`` yields ``(ref, result, source labels or None)``.
    Each sequence is tallied into ``summary`` (points, per-ring counts, labels) once its scans are consumed;
    its scans must all have labels or none; ``progress`` hears of every finished scan. ``finished(plan, ref)``:
    the record of a scan an interrupted run already wrote (``{points, rings, labels, origin}``), yielded as
    ``(ref, None, record)`` instead of being resampled again. ``workers``: processes that resimulate the scans
    (results still come in order; None = one per core from :data:`AUTO_WORKERS_MIN` scans on)."""
    total = sum(len(p.scans) for p in plans)
    done = 0
    offset = config.mount_offset if config.mount_offset is not None else sensor.mount_offset
    here = float(np.linalg.norm(offset)) < 0.05  # the new sensor sits where the scan's sensor was
    if workers is None:
        workers = (os.cpu_count() or 1) if total >= AUTO_WORKERS_MIN else 1
    pool = None
    if workers > 1 and total > 1:
        from .workers import process_pool

        os.environ.setdefault("OMP_NUM_THREADS", "1")
        pool = process_pool(workers)

    def scans(plan: SequencePlan):
        nonlocal done
        rings = np.zeros(sensor.n_beams, np.int64)
        n_points = 0
        labelled: set[bool] = set()
        recs = [finished(plan, ref) if finished is not None else None for ref in plan.scans]
        todo = [(plan.sequence, i, _for_origin(ref.load, here), ref.source, sensor, config)
                for i, (ref, rec) in enumerate(zip(plan.scans, recs, strict=True)) if rec is None]
        results = pool.map(_resample_task, todo, chunksize=1) if pool is not None else map(_resample_task, todo)
        for ref, rec in zip(plan.scans, recs, strict=True):
            if rec is not None:
                res, lab = None, rec
                labelled.add(bool(rec["labels"]))
            else:
                res, lab = next(results)
                labelled.add(lab is not None)
            if len(labelled) > 1:
                raise DataError(ref.source, "some scans of this input have labels and others not")
            yield ref, res, lab
            if res is None:
                rings += np.asarray(rec["rings"], np.int64)
                n_points += int(rec["points"])
            else:
                rings += np.bincount(res.ring, minlength=sensor.n_beams)
                n_points += len(res)
            done += 1
            if progress is not None:
                progress(plan.sequence, done, total)
        summary.sequences[plan.sequence] = {"scans": len(plan.scans), "points": n_points,
                                            "rings": rings.tolist(), "labels": labelled == {True}}

    try:
        for plan in plans:
            yield plan, scans(plan)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


def default_store_name(sensor: Sensor, stage: str, source: str | None = None) -> str:
    """``hdl32e_run-lidpm`` (a run's fused scenes), ``hdl32e_run-lidpm-completion``, ``vlp16_gt``: the
    resampled set's name when none is given."""
    tail = f"-{source}" if source not in (None, "fused") else ""
    return f"{sensor.name}_{stage.replace(':', '-')}{tail}"


def resample_to_store(
    store_path: str | Path,
    plans: list[SequencePlan],
    name: str,
    sensor: Sensor,
    config: ResampleConfig,
    stage: str,
    progress: Progress | None = None,
    overwrite: bool = False,
    storage_options: dict | None = None,
    workers: int | None = 1,
) -> ResampleSummary:
    """Resample the scans of a store stage (``plans`` from :func:`plan_inputs` on that store) into the store's
    set ``resampled/NAME`` (layout in :mod:`lidpm_data.store`): per scan the points in the new sensor frame
    with intensity, the ring ids and the carried labels. Resumable: a rerun into an existing set made with the
    same settings (sensor, resampling config, source stage) keeps its finished scans (records written by this
    process, as :mod:`lidpm_data.store` describes) and resimulates the others; other settings are refused
    unless ``overwrite``. Bad input (a DataError) removes a set this call made; an interruption keeps what
    finished."""
    from lidpm_data.storage import Location
    from lidpm_data.store.lock import writer_lock

    loc = Location(store_path, storage_options)
    with naming_path(str(loc)), writer_lock(loc, "lidpm-data resample"):
        return _resample_to_store(store_path, plans, name, sensor, config, stage, progress, overwrite,
                                  storage_options, workers)


def _resample_to_store(store_path, plans, name, sensor, config, stage, progress, overwrite,
                       storage_options: dict | None = None, workers: int | None = 1) -> ResampleSummary:
    from lidpm_data.store import open_store

    from .resume import config_differences, fields_text

    store = open_store(store_path, mode="a", storage_options=storage_options)
    meta = {"kind": "lidpm.resample", "lidpm_version": __version__, "source_stage": stage,
            "config": config.model_dump(), "sensor": sensor.model_dump(),
            "frame": "points in the new sensor frame: source frame shifted by -origin, axes parallel"}
    finished: dict[tuple[str, int], dict] = {}
    created = overwrite or name not in store.resampled_names()
    if created:
        store.create_resampled(name, meta, overwrite=overwrite)
    else:  # a rerun: the set's finished scans stay when it was made with these settings
        differ = config_differences(store.resampled_config(name), meta, {"lidpm_version"})
        if differ:
            raise DataError(store.path, f"resampled set {name!r} exists with other settings ({fields_text(differ)});"
                                        " pass --overwrite to replace it, or --name another set")
        finished = {k: rec for k, rec in store.resampled_scans(name).items() if "rings" in rec}

    def done(plan: SequencePlan, ref: ScanRef) -> dict | None:
        return finished.get((plan.sequence, ref.index))

    summary = ResampleSummary()
    t0 = time.perf_counter()
    try:
        for plan, scans in _resampled(plans, sensor, config, summary, progress, done, workers=workers):
            for ref, res, lab in scans:
                if ref.index is None:
                    raise DataError(ref.source, "resampling into a store needs a build store as the input")
                if res is None:  # finished by an earlier run of this set
                    summary.kept += 1
                    continue
                store.write_resampled(name, plan.sequence, ref.index, res.as_kitti(), res.ring,
                                      res.label if lab is not None else None, _scan_record(res, lab), res.source,
                                      flush=False)
    except DataError:
        if created:  # bad input fails a rerun the same way: a set made now goes again
            store.remove_resampled(name)
        raise
    finally:  # the finished scans' records (written by this process; after an interruption a rerun keeps them)
        store.flush_records()
    summary.seconds = time.perf_counter() - t0
    return summary


def _job_digest(source: Path, plans: list[SequencePlan], sensor: Sensor, config: ResampleConfig) -> dict:
    """What an interrupted run must have been doing for its finished scans to be kept."""
    return {"lidpm_version": __version__, "input": str(source.resolve()), "config": config.model_dump(),
            "sensor": sensor.model_dump(),
            "scans": {p.sequence: [[r.scan_id, str(r.source)] for r in p.scans] for p in plans}}


def _ray_drop_record(sensor: Sensor, config: ResampleConfig) -> dict:
    """What ray drop the scans got: the uniform probability or the measured model (the sensor's), and the seed."""
    measured = config.ray_drop == "measured"
    return {"kind": "measured" if measured else "uniform",
            "probability": None if measured else float(config.ray_drop),
            "model": sensor.ray_drop.model_dump(mode="json") if measured and sensor.ray_drop is not None else None,
            "seed": config.seed, "scan_seed": "numpy SeedSequence([seed, int(sequence), scan index]) (scan_seed)"}


def _intensity_record(sensor: Sensor, modelled: int) -> dict:
    """Whether the scans' missing intensities were drawn from the sensor's measured intensity model, and how many."""
    return {"modelled": sensor.intensity is not None, "modelled_points": int(modelled),
            "rule": "source intensities kept; points whose source has none (absent or non-finite) drawn from the "
                    "sensor's intensity model by range and incidence, seeded [scan seed, 1]; without a model: 0",
            "model": None if sensor.intensity is None else sensor.intensity.model_dump(mode="json")}


def _scan_record(res, lab) -> dict:
    return {"points": len(res), "rings": np.bincount(res.ring, minlength=res.sensor.n_beams).tolist(),
            "labels": lab is not None, "origin": [float(v) for v in res.origin],
            "intensity_modelled": int(res.intensity_modelled)}


def resample_to_kitti(
    source: str | Path,
    plans: list[SequencePlan],
    out: str | Path,
    sensor: Sensor,
    config: ResampleConfig,
    progress: Progress | None = None,
    overwrite: bool = False,
    workers: int | None = 1,
) -> ResampleSummary:
    """Resample every scan of ``plans`` and write ``out/sequences/SS`` (see the module docstring); ``workers``
    processes resimulate the scans (None = one per core for 16 scans or more).

    Resumable: the scans go into ``out/.resample-tmp/SS`` first, each with a done record written after its
    files, and the sequences are renamed into place at the end. After an interruption (``kill -9``, an OS
    error such as a full disk) a rerun of the same job (same input, scans, sensor and settings) keeps the
    finished scans; another job clears the folder; bad input (a DataError) leaves nothing behind. ``out`` is
    written under its writer lock (:mod:`lidpm_data.store.lock`)."""
    from lidpm_data.store.lock import remove_if_only_lock, writer_lock

    out = Path(out)
    _check_out(out, plans, source if isinstance(source, str) and "://" in source else Path(source), overwrite)
    summary = ResampleSummary()
    t0 = time.perf_counter()
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    ok = bad_input = False
    tmp_root = out / ".resample-tmp"
    try:
        with naming_path(out), writer_lock(out, "lidpm-data resample", tidy=True):
            job = json.loads(json.dumps(_job_digest(Path(source), plans, sensor, config)))  # as read back
            for old in out.glob(".resample-tmp*"):  # another job's leftovers, old .resample-tmpPID
                if old != tmp_root or _read_json(old / "job.json") != job:
                    shutil.rmtree(old, ignore_errors=True)
            tmp_root.mkdir(exist_ok=True)
            kitti.remove_temporaries(tmp_root)  # half-written files of a killed run: never promoted
            if not (tmp_root / "job.json").is_file():
                _write_text(tmp_root / "job.json", json.dumps(job))

            def finished(plan: SequencePlan, ref: ScanRef) -> dict | None:
                return _read_json(tmp_root / plan.sequence / ".done" / f"{ref.scan_id}.json") or None

            try:
                for plan, scans in _resampled(plans, sensor, config, summary, progress, finished, workers):
                    folder = tmp_root / plan.sequence
                    sources = []
                    origin = None
                    modelled = 0
                    for ref, res, lab in scans:
                        if res is None:  # finished by an interrupted run
                            origin = np.asarray(lab["origin"], np.float64)
                            modelled += int(lab.get("intensity_modelled", 0))
                            summary.kept += 1
                        else:
                            origin = res.origin
                            modelled += int(res.intensity_modelled)
                            if lab is not None:
                                kitti.write_label(folder / "labels" / f"{ref.scan_id}.label", res.label)
                            if res.source is not None:  # a scene's provenance: one byte per point
                                kitti.write_bytes(folder / "source" / f"{ref.scan_id}.bin", res.source.tobytes())
                            kitti.write_bin(folder / "velodyne" / f"{ref.scan_id}.bin", res.as_kitti())
                            _write_text(folder / ".done" / f"{ref.scan_id}.json", json.dumps(_scan_record(res, lab)))
                        sources.append(f"{ref.scan_id}\t{ref.source}\n")
                    tr = plan.tr if plan.tr is not None else np.eye(4)
                    kitti.write_calib(folder / "calib.txt", {"P0": kitti.KITTI_P0, "Tr": tr})
                    if plan.poses is not None:
                        shift = np.eye(4)
                        shift[:3, 3] = origin if origin is not None else config.mount_offset or sensor.mount_offset
                        kitti.write_poses(folder / "poses.txt", kitti.camera_poses(plan.poses @ shift, tr))
                    if plan.from_files:
                        (folder / "sources.txt").write_text("".join(sources))
                    meta = {"kind": "lidpm.resample", "lidpm_version": __version__, "input": str(source),
                            "sequence": plan.sequence, "config": config.model_dump(), "sensor": sensor.model_dump(),
                            "new_sensor_origin_in_source_frame": None if origin is None else [float(v) for v in origin],
                            "frame": "points in the new sensor frame: source frame shifted by -origin, axes parallel",
                            "ray_drop": _ray_drop_record(sensor, config),
                            "intensity": _intensity_record(sensor, modelled)}
                    folder.mkdir(parents=True, exist_ok=True)
                    (folder / "resample.json").write_text(json.dumps(meta, indent=2))
                for plan in plans:
                    target = out / "sequences" / plan.sequence
                    shutil.rmtree(tmp_root / plan.sequence / ".done", ignore_errors=True)
                    if target.exists():
                        shutil.rmtree(target)
                    target.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(tmp_root / plan.sequence, target)
                ok = True
            except DataError:
                bad_input = True  # a rerun fails the same way: leave nothing behind
                raise
            finally:
                if ok or bad_input or not any(tmp_root.glob("*/.done/*.json")):
                    shutil.rmtree(tmp_root, ignore_errors=True)  # done, bad input, or nothing to resume from
    finally:
        if not ok and created:
            remove_if_only_lock(out)  # we made it and it holds nothing finished
    summary.seconds = time.perf_counter() - t0
    return summary


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _write_text(path: Path, text: str) -> None:
    """Write atomically (temporary file + rename): a done record is there whole or not at all."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)
