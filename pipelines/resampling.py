"""Resample whole inputs with a new beam pattern and write a SemanticKITTI tree (or, for a build store's
stage, a set of the store: :func:`resample_to_store`).

Inputs (:func:`plan_inputs`): one point-cloud file, a folder of point-cloud files (both become sequence ``00``),
a SemanticKITTI tree / sequence folder, or a build store (:mod:`lidpm_data.store`) with a stage: ``raw`` (the
ingested scans, with remission and labels), ``gt`` (the ground-truth crops, labels from the map) or
``run:NAME`` (the completions of a run). Each scan goes through :func:`lidpm_data.resample.resample`; the
result is written by :func:`resample_to_kitti` as::

    OUT/sequences/SS/velodyne/NNNNNN.bin    float32 x, y, z, intensity (new sensor frame)
    OUT/sequences/SS/labels/NNNNNN.label    when the source has labels (carried from the source points)
    OUT/sequences/SS/poses.txt, calib.txt   when the source has poses: the new sensor's poses (a store's
                                            lidar-frame poses are written as they are, without calib.txt)
    OUT/sequences/SS/sources.txt            for file / folder inputs: output scan id <TAB> source file
    OUT/sequences/SS/resample.json          the settings, the sensor spec and the input

Ring ids are not a column of KITTI ``.bin`` files; every point lies exactly on its beam's elevation, so
``sensor.nearest_row(elevation)`` gives it back. Each sequence is written to a temporary folder and renamed
into place: a failing scan leaves nothing behind.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lidpm_data import kitti
from lidpm_data.errors import DataError
from lidpm_data.pointio import SUFFIXES, cloud_format, read_cloud
from lidpm_data.resample import ResampleConfig, resample
from lidpm_data.sensors import Sensor

from . import __version__

Loaded = tuple[np.ndarray, np.ndarray | None, np.ndarray | None]  # xyz, intensity, labels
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

    @property
    def n_scans(self) -> int:
        return sum(v["scans"] for v in self.sequences.values())


# ----------------------------------------------------------------------------- inputs
def _cloud_loader(path: Path) -> Callable[[], Loaded]:
    def load() -> Loaded:
        c = read_cloud(path)
        return c.xyz, c.intensity, c.label

    return load


def _kitti_loader(seq: kitti.Sequence, i: int) -> Callable[[], Loaded]:
    def load() -> Loaded:
        pts, lab = seq.read(i)
        return pts[:, :3], pts[:, 3], lab

    return load


def _is_cloud_file(p: Path) -> bool:
    name = p.name.lower()
    return p.is_file() and not name.startswith(".") and any(name.endswith(s) for s in SUFFIXES)


def natural_key(p: Path) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def _file_ids(files: list[Path]) -> list[str]:
    """Six-digit scan ids: the files' own numbers when every stem is a distinct number, else 0, 1, 2, ..."""
    stems = [f.name.split(".")[0] for f in files]
    if all(s.isdigit() for s in stems) and len({int(s) for s in stems}) == len(stems):
        return [f"{int(s):06d}" for s in stems]
    return [f"{i:06d}" for i in range(len(files))]


STORE_STAGES = "raw, gt or run:NAME"


def is_store(path, storage_options: dict | None = None) -> bool:
    """A folder or URL whose zarr.json names the lidpm store format."""
    from lidpm_data.store import is_store as _is_store

    return _is_store(path, storage_options)


def _store_plans(path, stage: str | None, sequences: list[str] | None,
                 storage_options: dict | None = None) -> list[SequencePlan]:
    from lidpm_data.store import open_store

    store = open_store(path, storage_options=storage_options)
    path = store.path
    if stage is None:
        runs = ", ".join(store.run_names()) or "none"
        raise DataError(path, f"is a build store: pick what to resample with --stage {STORE_STAGES} (runs: {runs})")
    seqs = kitti.select_sequences(store.sequences, sequences, path)
    if stage == "raw":
        keys = store.scan_keys("raw", seqs)
    elif stage == "gt":
        keys = store.scan_keys("crop", seqs)
    elif stage.startswith("run:") and stage[4:]:
        keys = [k for k in store.run_keys(stage[4:]) if k[0] in seqs]
    else:
        raise DataError(path, f"unknown stage {stage!r}; valid: {STORE_STAGES}")
    if not keys:
        raise DataError(path, f"no scan of stage {stage!r} is built in sequences {', '.join(seqs) or 'none'}")
    map_labels: dict[str, np.ndarray] = {}

    def loader(seq: str, i: int) -> Callable[[], Loaded]:
        def load() -> Loaded:
            if stage == "raw":
                pts, lab = store.read_raw(seq, i)
                return pts[:, :3], pts[:, 3], lab
            if stage == "gt":
                if seq not in map_labels:
                    map_labels[seq] = store.read_map(seq)[1]
                _, gidx = store.read_crop_index(seq, i)
                return store.read_gt(seq, i), None, map_labels[seq][gidx].astype(np.uint32)
            return store.read_run(stage[4:], seq, i), None, None

        return load

    plans = []
    for seq in sorted({k[0] for k in keys}):
        idx = sorted(i for s, i in keys if s == seq)
        ids = store.sequence_attrs(seq).get("scan_ids") or [f"{i:06d}" for i in range(store.n_scans(seq))]
        where = [(path / "sequences" / seq / f"{i:06d}") if isinstance(path, Path) else f"{path}:{seq}/{i:06d}"
                 for i in idx]
        refs = [ScanRef(f"{int(ids[i]):06d}", w, loader(seq, i), i) for i, w in zip(idx, where, strict=True)]
        plans.append(SequencePlan(seq, refs, store.poses(seq)[idx], None))
    return plans


def plan_inputs(path: str | Path, sequences: list[str] | None = None, stage: str | None = None,
                storage_options: dict | None = None) -> list[SequencePlan]:
    """What to resample: a cloud file, a folder of cloud files, a SemanticKITTI tree (``sequences`` picks
    sequences) or a build store (``stage``: raw, gt or run:NAME; a local path or a URL)."""
    from lidpm_data.storage import is_url

    if is_url(path):
        if not is_store(path, storage_options):
            raise DataError(path, "is no lidpm store (URL inputs must be build stores)")
        return _store_plans(path, stage, sequences, storage_options)
    path = Path(path)
    if not path.exists():
        raise DataError(path, "does not exist (expected a point-cloud file, a folder of them, a SemanticKITTI tree "
                              "or a build store)")
    if path.is_dir() and is_store(path):
        return _store_plans(path, stage, sequences, storage_options)
    if stage is not None:
        raise DataError(path, "--stage applies to a build store input only")
    if path.is_file():
        cloud_format(path)  # raises for unknown suffixes
        return [SequencePlan("00", [ScanRef(_file_ids([path])[0], path, _cloud_loader(path))], from_files=True)]
    if any((path / d).is_dir() for d in ("sequences", "dataset/sequences", "velodyne")):
        seqs = kitti.select_sequences(kitti.list_sequences(path), sequences, path)
        plans = []
        for s in seqs:
            seq = kitti.open_sequence(path, s)
            refs = [ScanRef(seq.scan_ids[i], seq.scan_path(i), _kitti_loader(seq, i)) for i in range(len(seq))]
            plans.append(SequencePlan(s, refs, seq.poses, seq.tr))
        return plans
    files = sorted((p for p in path.iterdir() if _is_cloud_file(p)), key=natural_key)
    if not files:
        raise DataError(path, f"no point-cloud files ({', '.join(SUFFIXES)}) and no SemanticKITTI tree here\n"
                              f"{kitti.EXPECTED_TREE}")
    refs = [ScanRef(i, f, _cloud_loader(f)) for i, f in zip(_file_ids(files), files, strict=True)]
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


def _resample_scan(plan: SequencePlan, i: int, ref: ScanRef, sensor: Sensor, config: ResampleConfig):
    """(result, source labels or None) of scan ``i`` of ``plan``; errors name the scan's file."""
    xyz, inten, lab = ref.load()
    try:
        res = resample(xyz, sensor, config, intensity=inten, labels=lab, seed=scan_seed(config.seed, plan.sequence, i))
    except DataError as exc:
        raise DataError(ref.source, exc.problem) from None
    return res, lab


def _resampled(plans: list[SequencePlan], sensor: Sensor, config: ResampleConfig, summary: ResampleSummary,
               progress: Progress | None):
    """Per sequence plan, ``(plan, scans)`` where ``scans`` yields ``(ref, result, source labels or None)``.
    Each sequence is tallied into ``summary`` (points, per-ring counts, labels) once its scans are consumed;
    its scans must all have labels or none; ``progress`` hears of every finished scan."""
    total = sum(len(p.scans) for p in plans)
    done = 0

    def scans(plan: SequencePlan):
        nonlocal done
        rings = np.zeros(sensor.n_beams, np.int64)
        n_points = 0
        labelled: set[bool] = set()
        for i, ref in enumerate(plan.scans):
            res, lab = _resample_scan(plan, i, ref, sensor, config)
            labelled.add(lab is not None)
            if len(labelled) > 1:
                raise DataError(ref.source, "some scans of this input have labels and others not")
            yield ref, res, lab
            rings += np.bincount(res.ring, minlength=sensor.n_beams)
            n_points += len(res)
            done += 1
            if progress is not None:
                progress(plan.sequence, done, total)
        summary.sequences[plan.sequence] = {"scans": len(plan.scans), "points": n_points,
                                            "rings": rings.tolist(), "labels": labelled == {True}}

    for plan in plans:
        yield plan, scans(plan)


def default_store_name(sensor: Sensor, stage: str) -> str:
    """``hdl32e_run-lidpm``, ``vlp16_gt``: the resampled set's name when none is given."""
    return f"{sensor.name}_{stage.replace(':', '-')}"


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
) -> ResampleSummary:
    """Resample the scans of a store stage (``plans`` from :func:`plan_inputs` on that store) into the store's
    set ``resampled/NAME`` (layout in :mod:`lidpm_data.store`): per scan the points in the new sensor frame
    with intensity, the ring ids and the carried labels. A failing scan removes the whole set again."""
    from lidpm_data.store import open_store

    store = open_store(store_path, mode="a", storage_options=storage_options)
    meta = {"kind": "lidpm.resample", "lidpm_version": __version__, "source_stage": stage,
            "config": config.model_dump(), "sensor": sensor.model_dump(),
            "frame": "points in the new sensor frame: source frame shifted by -origin, axes parallel"}
    store.create_resampled(name, meta, overwrite=overwrite)
    summary = ResampleSummary()
    t0 = time.perf_counter()
    ok = False
    try:
        for plan, scans in _resampled(plans, sensor, config, summary, progress):
            for ref, res, lab in scans:
                if ref.index is None:
                    raise DataError(ref.source, "resampling into a store needs a build store as the input")
                store.write_resampled(name, plan.sequence, ref.index, res.as_kitti(), res.ring,
                                      res.label if lab is not None else None,
                                      {"origin": [float(v) for v in res.origin], "points": len(res)})
        ok = True
    finally:
        if not ok:
            store.remove_resampled(name)
    summary.seconds = time.perf_counter() - t0
    return summary


def resample_to_kitti(
    source: str | Path,
    plans: list[SequencePlan],
    out: str | Path,
    sensor: Sensor,
    config: ResampleConfig,
    progress: Progress | None = None,
    overwrite: bool = False,
) -> ResampleSummary:
    """Resample every scan of ``plans`` and write ``out/sequences/SS`` (see the module docstring)."""
    out = Path(out)
    _check_out(out, plans, source if isinstance(source, str) and "://" in source else Path(source), overwrite)
    summary = ResampleSummary()
    t0 = time.perf_counter()
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    tmp_root = out / f".resample-tmp{os.getpid()}"
    if tmp_root.exists():
        shutil.rmtree(tmp_root)
    ok = False
    try:
        for plan, scans in _resampled(plans, sensor, config, summary, progress):
            folder = tmp_root / plan.sequence
            sources = []
            origin = None
            for ref, res, lab in scans:
                origin = res.origin
                kitti.write_bin(folder / "velodyne" / f"{ref.scan_id}.bin", res.as_kitti())
                if lab is not None:
                    kitti.write_label(folder / "labels" / f"{ref.scan_id}.label", res.label)
                sources.append(f"{ref.scan_id}\t{ref.source}\n")
            if plan.poses is not None:
                shift = np.eye(4)
                shift[:3, 3] = origin if origin is not None else config.mount_offset or sensor.mount_offset
                poses = plan.poses @ shift
                if plan.tr is not None:
                    kitti.write_calib(folder / "calib.txt", {"P0": kitti.KITTI_P0, "Tr": plan.tr})
                    kitti.write_poses(folder / "poses.txt", kitti.camera_poses(poses, plan.tr))
                else:
                    kitti.write_poses(folder / "poses.txt", poses)
            if plan.from_files:
                (folder / "sources.txt").write_text("".join(sources))
            meta = {"kind": "lidpm.resample", "lidpm_version": __version__, "input": str(source),
                    "sequence": plan.sequence, "config": config.model_dump(), "sensor": sensor.model_dump(),
                    "new_sensor_origin_in_source_frame": None if origin is None else [float(v) for v in origin],
                    "frame": "points in the new sensor frame: source frame shifted by -origin, axes parallel"}
            folder.mkdir(parents=True, exist_ok=True)
            (folder / "resample.json").write_text(json.dumps(meta, indent=2))
        for plan in plans:
            target = out / "sequences" / plan.sequence
            if target.exists():
                shutil.rmtree(target)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(tmp_root / plan.sequence, target)
        ok = True
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
        if not ok and created:
            shutil.rmtree(out, ignore_errors=True)  # we made it and it holds nothing finished
    summary.seconds = time.perf_counter() - t0
    return summary
