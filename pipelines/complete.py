"""Scene completion with a trained LiDPM network: preprocessing, guided sampling, post-processing, outputs.

Per scan (reference.md §2.6-2.7, §4.4-4.6):

1. the scan is range-filtered (3.5 < d < 50 m); the **condition** is its farthest-point sample (``n_cond``,
   18K for the paper model); the **start cloud** is FPS(scan ∪ ground disc) repeated ``duplication`` (10) times,
   the disc being 1000 points with r ≤ 3.5 m at z = −1.73 m that fill the hole under the car;
2. the start cloud is noised to t0 = 300 and denoised by DPM-Solver++ (20 steps on the truncated schedule) or
   DDPM (all t0 steps), with classifier-free guidance ε = ε_u + γ(ε_c − ε_u), γ = 6; the condition encoder runs
   once per scan and the two passes share one batched forward. A **one-pass completer** (``model: onepass``, a
   checkpoint of ``train --task onepass``: :mod:`lidpm_model.onepass`) instead noises the start cloud once to its
   t* = 299 and makes one conditional network call (no sampler, no guidance); ``steps`` is recorded as 1;
3. post-processing keeps d < 50 m and mean(z) − 2·std(z) < z < max(z) of the condition; a scan that covers
   only part of the azimuth (a camera-frustum crop, say) keeps its completion inside the sectors it observed;
4. refinement (``refine``: a checkpoint of LiDiff's refinement network, reference.md §5; the bundled tiny one by
   default with the bundled diffusion model): every post-processed point gets k = 6 offsets, the 6× cloud is
   post-processed again (the offsets may cross the range or height limits). Both clouds are kept: a store run
   holds the refined cloud as the scan's completion and the diffusion output beside it
   (``Store.read_run(run, seq, i, stage="diffusion")``); file outputs go to ``ply/`` (refined) and
   ``diffusion/`` (the diffusion output);
5. the **fused scene** (:func:`lidpm_data.drive.fusion.fuse`): the whole observed scan plus the completed (refined)
   points in space it did not observe, stored with the run; it is what ``--resample`` resimulates by default.

Inputs with fewer than ``min_points`` points in 3.5 < d < 50 m are refused.

LiDiff's weights (``lidpm-data import-checkpoint diff_net.ckpt``, or the .ckpt itself; formulation ``lidiff``) run
LiDiff's pipeline instead (reference.md §2.7, §4.5): no ground disc, start cloud FPS(scan) × 10, x_T = start +
N(0, I) at t = 999, 50 DPM-Solver++ steps on the offsets from the start cloud, γ = 6.

The model (:class:`lidpm_model.loader.CompletionModel`: the network, its card and its refiner) is loaded once
per process (:func:`completion_model`); the run and every batch ask it, never the checkpoint file again. Point
budgets, formulation and noise schedule come from its card: a model trained on ``n_cond`` scan points completes
from ``n_cond`` points (the ``tiny`` preset trains on 2K/20K points, the ``paper`` one on 18K/180K), and the
samplers run on the β schedule it was trained on. Each scan draws its noise from its own generator seeded by
(seed, scan), so results do not depend on batching, order or scheduler.
"""

from __future__ import annotations

import contextlib
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from lidpm_data import geometry
from lidpm_data.drive.confidence import ConfidenceConfig, LabelConfig
from lidpm_data.drive.fusion import FusionConfig
from lidpm_data.drive.scene import SceneConfig
from lidpm_data.errors import DataError, naming_path

DISC_STREAM = 7  # scan_rng stream of the ground disc drawn for file inputs


class CompleteConfig(BaseModel):
    """Settings of one completion run (saved with every output)."""

    model_config = ConfigDict(extra="forbid")

    checkpoint: str = Field(description="training checkpoint (.pt)")
    model: Literal["diffusion", "onepass"] | None = Field(
        None, description="which model completes: diffusion (LiDPM's sampler) or onepass (one network call, "
                          "lidpm_model.onepass); None = the checkpoint's kind; a run records the checkpoint's kind "
                          "and refuses a checkpoint of another")
    sampler: Literal["dpm-solver", "ddpm"] = "dpm-solver"
    steps: int | None = Field(None, ge=1, description="DPM-Solver steps (default: 20, LiDiff weights 50; DDPM "
                                                     "always takes t0 steps)")
    solver: Literal["dpm++2m-sde", "dpm++2m", "dpm++3m-sde", "dpm++3m", "unipc"] = Field(
        "dpm++2m-sde", description="multistep solver of the dpm-solver sampler (lidpm_model.samplers.SOLVERS; "
                                   "the paper's: DPM-Solver++ 2M SDE)")
    t0: int = Field(300, ge=1, le=1000, description="start step: the scan is noised to t0 - 1")
    guidance: float = Field(6.0, ge=0, description="classifier-free guidance scale γ (0 = unconditional)")
    seed: int = 0
    batch_size: int = Field(1, ge=1, description="scans per network forward")
    device: str = "cpu"
    n_cond: int | None = Field(None, ge=1, description="condition points (default: the checkpoint's)")
    duplication: int = Field(10, ge=1, description="start cloud = FPS(scan ∪ disc, n_cond) × duplication")
    min_range: float = 3.5
    max_range: float = 50.0
    disc_points: int = 1000
    disc_radius: float = 3.5
    lidar_height: float = 1.73
    postprocess: bool = True
    refine: str | None = Field(None, description="refinement checkpoint (.pt); None = no refinement")
    min_points: int = Field(1000, ge=1, description="refuse scans with fewer points in min_range < d < max_range")
    min_azimuth_coverage: float = Field(
        0.9, ge=0, le=1, description="below this fraction of observed 1-degree azimuth bins, the completion is "
                                     "kept only inside the observed sectors (dilated by SECTOR_MARGIN_DEG)")
    source: Literal["auto", "scene", "fused", "completion", "scan"] = Field(
        "auto", description="what --resample resimulates: auto = the sequence scene for a store (the scan, the "
                            "drive's map around it, the completed points where no scan saw anything), the fused "
                            "scene for files; scene; fused (scan + completed points where the "
                             "scan saw nothing), the completion alone, or the raw scan")
    mount_offset: tuple[float, float, float] | None = Field(
        None, description="--resample: new sensor origin in the scan's frame (m); None = the sensor's own")
    ray_drop: float | Literal["measured"] | None = Field(
        None, description="--resample: ray drop (a probability or 'measured', seeded by seed); None = measured for a "
                          "target sensor with a measured ray drop, else none")
    fusion: FusionConfig = Field(default_factory=FusionConfig)
    confidence: ConfidenceConfig = Field(default_factory=ConfidenceConfig)
    labels: LabelConfig = Field(default_factory=LabelConfig)
    scene: SceneConfig = Field(default_factory=SceneConfig)

    def extra_samples(self) -> int:
        """Completions per scan beyond the first that the confidence rule compares (seeds seed + 1, ...)."""
        return self.confidence.samples - 1 if self.confidence.keep == "confident" else 0


#: Observed azimuth sectors are widened by this much on each side before they bound a partial completion.
SECTOR_MARGIN_DEG = 2


@dataclass
class ScanInput:
    """One scan to complete: its key (store (seq, i), or a file stem), the condition and the start cloud."""

    key: tuple[str, int]
    name: str
    cond: np.ndarray  # (n_cond, 3)
    start: np.ndarray  # (n_cond * duplication, 3)
    seed: int
    source: str = ""
    sectors: np.ndarray | None = None  # (360,) bool observed 1-degree azimuth bins, for a partial scan only
    coverage: float = 1.0  # fraction of observed 1-degree azimuth bins


@dataclass
class Completion:
    key: tuple[str, int]
    name: str
    points: np.ndarray  # (K, 3) post-processed completion, lidar frame
    raw_points: int  # points before post-processing
    seconds: float
    coverage: float = 1.0  # the input's observed azimuth fraction (completion cut to its sectors below 0.9)
    steps: list[np.ndarray] = field(default_factory=list)  # recorded x_t snapshots (for rerun)
    step_ts: list[int] = field(default_factory=list)
    diffusion_points: np.ndarray | None = None  # with refinement: the (post-processed) diffusion output
    refine_seconds: float = 0.0
    others: list[np.ndarray] = field(default_factory=list)  # the other samples (seeds seed + 1, ...), final clouds


# ----------------------------------------------------------------------------- pure pre/post-processing
def scan_seed(seed: int, key: tuple[str, int] | str) -> int:
    """A 63-bit seed that depends only on (seed, scan)."""
    text = f"{seed}/{key[0]}/{key[1]}" if isinstance(key, tuple) else f"{seed}/{key}"
    return (zlib.crc32(text.encode()) << 31) ^ (seed & 0x7FFFFFFF)


def start_cloud(scan: np.ndarray, disc: np.ndarray, n_cond: int, duplication: int) -> np.ndarray:
    """LiDPM's x_init: FPS(disc ∪ scan) to ``n_cond`` points, repeated ``duplication`` times."""
    pts = np.concatenate([np.asarray(disc, np.float32)[:, :3], np.asarray(scan, np.float32)[:, :3]])
    return np.tile(geometry.fps_sample(pts, n_cond), (duplication, 1))


def check_points(pts: np.ndarray, cfg: CompleteConfig) -> None:
    """ValueError unless the range-filtered scan has at least ``cfg.min_points`` points."""
    if len(pts) < cfg.min_points:
        raise ValueError(f"{len(pts)} points with {cfg.min_range} < d < {cfg.max_range} m; completion needs at "
                         f"least {cfg.min_points} (a whole lidar sweep has tens of thousands)")


def azimuth_bins(points: np.ndarray) -> np.ndarray:
    """The 1-degree azimuth bin (0..359) of each point."""
    p = np.asarray(points, np.float64)
    return (np.floor(np.degrees(np.arctan2(p[:, 1], p[:, 0])) + 180.0).astype(np.int64)) % 360


def observed_sectors(pts: np.ndarray, cfg: CompleteConfig) -> tuple[np.ndarray | None, float]:
    """(sectors, coverage): the observed 1-degree azimuth bins widened by :data:`SECTOR_MARGIN_DEG` when
    the scan covers less than ``cfg.min_azimuth_coverage`` of them (else None), and the covered fraction."""
    seen = np.bincount(azimuth_bins(pts), minlength=360) > 0
    coverage = float(seen.mean())
    if coverage >= cfg.min_azimuth_coverage:
        return None, coverage
    wide = seen.copy()
    for k in range(1, SECTOR_MARGIN_DEG + 1):
        wide |= np.roll(seen, k) | np.roll(seen, -k)
    return wide, coverage


def in_range(xyz: np.ndarray, cfg: CompleteConfig) -> np.ndarray:
    """The points of a raw scan (lidar frame) with ``min_range < d < max_range``."""
    pts = np.asarray(xyz, np.float32)[:, :3]
    return pts[geometry.range_mask(pts, cfg.min_range, cfg.max_range)]


def prepare_points(xyz: np.ndarray, cfg: CompleteConfig, n_cond: int, rng: np.random.Generator):
    """(condition, start cloud) for a raw scan in the lidar frame."""
    pts = in_range(xyz, cfg)
    check_points(pts, cfg)
    disc = geometry.ground_disc(cfg.disc_points, cfg.disc_radius, cfg.lidar_height, rng)
    return geometry.fps_sample(pts, n_cond), start_cloud(pts, disc, n_cond, cfg.duplication)


def postprocess(points: np.ndarray, cond: np.ndarray, max_range: float = 50.0) -> np.ndarray:
    """Keep d < max_range and mean(z) − 2·std(z) < z < max(z), z statistics of the condition scan."""
    z = np.asarray(cond, np.float64)[:, 2]
    lo, hi = z.mean() - 2.0 * z.std(), z.max()
    d = np.linalg.norm(points, axis=1)
    keep = (d < max_range) & (points[:, 2] > lo) & (points[:, 2] < hi)
    return np.ascontiguousarray(points[keep], dtype=np.float32)


def diffusion_options(cfg: CompleteConfig) -> list[str]:
    """The diffusion sampler's options that ``cfg`` sets away from their defaults (``--steps 1`` is a one-pass
    completer's own count): what a one-pass checkpoint refuses rather than ignores."""
    fields = CompleteConfig.model_fields
    moved = [f"--{name}" for name in ("sampler", "solver", "t0", "guidance")
             if getattr(cfg, name) != fields[name].default]
    if cfg.steps not in (None, 1):
        moved.insert(1, "--steps")
    return moved


# ----------------------------------------------------------------------------- the model (once per process)
def completion_model(cfg: CompleteConfig):
    """The run's :class:`~lidpm_model.loader.CompletionModel` (``cfg.checkpoint`` with the refiner ``cfg.refine``
    on ``cfg.device``), read once per process: a dask worker loads it on its first batch and keeps it."""
    from lidpm_model.loader import load_model

    return load_model(cfg.checkpoint, cfg.device, cfg.refine)


def refine_clouds(clouds: list[np.ndarray], conds: list[np.ndarray], cfg: CompleteConfig) -> list[np.ndarray]:
    """The refinement network's 6× clouds of ``clouds`` (one batched forward), post-processed as the diffusion
    output when ``cfg.postprocess``. An empty cloud stays empty."""
    refined = completion_model(cfg).refine(clouds)
    return [postprocess(r, cond, cfg.max_range) if cfg.postprocess and len(r) else r
            for r, cond in zip(refined, conds, strict=True)]


def complete_batch(scans: list[ScanInput], cfg: CompleteConfig, record=None,
                   on_step: Callable[[int, int], None] | None = None) -> list[Completion]:
    """Complete scans of equal size in one batch (a dask task: pure inputs, returns arrays). ``record``: a
    :class:`pipelines.recording.Detail` saying which x_t snapshots to keep for a recording (None: none)."""
    import time

    import torch

    if cfg.device == "cpu":  # large activations reuse the process's memory (lidpm_model.cpu_memory)
        from lidpm_model.cpu_memory import keep_freed_memory

        keep_freed_memory()
    t_start = time.perf_counter()
    model = completion_model(cfg)
    device = model.device
    cond = torch.from_numpy(np.stack([s.cond for s in scans])).to(device)
    x_init = torch.from_numpy(np.stack([s.start for s in scans])).to(device)
    n_steps = model.steps_for(cfg.sampler, cfg.t0, cfg.steps)
    keep = record.snapshots(n_steps) if record is not None else set()
    snaps: list[tuple[int, np.ndarray]] = []

    def callback(info: dict) -> None:
        if info["i"] in keep:
            snaps.append((int(info["t"]), info["x"].float().cpu().numpy()))
        if on_step is not None:
            on_step(info["i"] + 1, n_steps)

    def draw(sample: int) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray] | None, float]:
        """One completion of every scan (sample 0: the scans' seeds; sample k: seeds of cfg.seed + k)."""
        seeds = [s.seed if sample == 0 else scan_seed(cfg.seed + sample, s.name if s.key[0] == "files" else s.key)
                 for s in scans]  # sample k draws what seed + k would draw first (a file is seeded by its name)
        gens = [torch.Generator(device=device).manual_seed(sd & 0x7FFF_FFFF_FFFF_FFFF) for sd in seeds]
        x0 = model.sample(x_init, cond, guidance=cfg.guidance, sampler=cfg.sampler, t0=cfg.t0, steps=cfg.steps,
                          solver=cfg.solver, generator=gens, callback=callback if sample == 0 else None)
        out = x0.float().cpu().numpy()
        diffused = [postprocess(out[b], s.cond, cfg.max_range) if cfg.postprocess else out[b]
                    for b, s in enumerate(scans)]
        # a partial scan: complete only the sectors it observed
        diffused = [d if s.sectors is None else d[s.sectors[azimuth_bins(d)]]
                    for d, s in zip(diffused, scans, strict=True)]
        refined, t_refine = None, 0.0
        if cfg.refine is not None:
            t_ref = time.perf_counter()
            refined = refine_clouds(diffused, [s.cond for s in scans], cfg)
            t_refine = (time.perf_counter() - t_ref) / len(scans)
        return out, diffused, refined, t_refine

    out_all, diffused, refined, t_refine = draw(0)
    others: list[list[np.ndarray]] = [[] for _ in scans]
    for sample in range(1, cfg.extra_samples() + 1):  # the confidence rule's other samples
        _, d_k, r_k, _ = draw(sample)
        for b in range(len(scans)):
            others[b].append(d_k[b] if r_k is None else r_k[b])
    seconds = (time.perf_counter() - t_start) / len(scans)
    results = []
    for b, s in enumerate(scans):
        final = diffused[b] if refined is None else refined[b]
        results.append(Completion(s.key, s.name, final, len(out_all[b]), seconds, s.coverage,
                                  [x[b] for _, x in snaps], [t for t, _ in snaps],
                                  diffusion_points=None if refined is None else diffused[b], refine_seconds=t_refine,
                                  others=others[b]))
    return results


# ----------------------------------------------------------------------------- inputs
def store_inputs(store, keys: list[tuple[str, int]], cfg: CompleteConfig, n_cond: int) -> list[ScanInput]:
    """Scans of a built store: condition = the stored 18K FPS sample (or a new FPS of the cropped input for
    another budget), start = FPS(stored disc ∪ cropped input) × duplication."""
    out = []
    for seq, i in keys:
        samples = store.read_samples(seq, i)
        scan = store.read_input(seq, i)
        try:
            check_points(scan, cfg)
        except ValueError as exc:
            raise DataError(f"{store.path}:{seq}/{i:06d}", str(exc)) from None
        cond = samples["scan"] if len(samples["scan"]) == n_cond else geometry.fps_sample(scan, n_cond)
        disc = samples["disc"] if cfg.disc_points else np.zeros((0, 3), np.float32)  # LiDiff: no disc
        start = start_cloud(scan, disc, n_cond, cfg.duplication)
        sectors, coverage = observed_sectors(scan, cfg)
        out.append(ScanInput((seq, i), f"{seq}/{i:06d}", cond, start, scan_seed(cfg.seed, (seq, i)),
                             f"{store.path}:{seq}/{i:06d}", sectors, coverage))
    return out


def file_inputs(paths: list[Path], cfg: CompleteConfig, n_cond: int) -> list[ScanInput]:
    """Point-cloud files (.bin/.ply/.pcd/.npy/.pcd.bin) in the lidar frame."""
    from lidpm_data.formats.pointio import read_cloud

    out = []
    for k, path in enumerate(paths):
        xyz = read_cloud(path).xyz
        stem = path.name.split(".")[0]
        rng = geometry.scan_rng(cfg.seed, 0, zlib.crc32(stem.encode()), DISC_STREAM)
        try:
            cond, start = prepare_points(xyz, cfg, n_cond, rng)
        except ValueError as exc:
            raise DataError(path, str(exc)) from None
        sectors, coverage = observed_sectors(in_range(xyz, cfg), cfg)
        out.append(ScanInput(("files", k), stem, cond, start, scan_seed(cfg.seed, stem), str(path), sectors,
                             coverage))
    return out


def batches(items: list, size: int) -> list[list]:
    return [items[i:i + size] for i in range(0, len(items), size)]


# ----------------------------------------------------------------------------- a whole run
@dataclass
class CompleteResult:
    completions: list[Completion]
    outputs: list[str]
    resampled: dict[str, str]  # sensor -> where its scans went
    seconds: float
    config: dict
    fused: list[dict] = field(default_factory=list)  # per scan: the fusion's counts and the azimuth coverage
    skipped: list[tuple[str, int]] = field(default_factory=list)  # store scans the run had already finished


def parse_scan_selection(text: str | None) -> set[int] | None:
    """'0,5,10-12' -> {0, 5, 10, 11, 12}; None -> every scan."""
    if text is None or not text.strip():
        return None
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise DataError(None, f"--scans {text!r}: use indices and ranges such as 0,5,10-20")
        out.update(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    return out


def select_store_scans(store, sequences: list[str] | None, scans: set[int] | None) -> list[tuple[str, int]]:
    """The sampled scans of the selection; one line naming what exists when a selected scan is not there."""
    keys = store.scan_keys("sample", sequences)
    if not keys:
        raise DataError(store.path, "no sampled scan in the selected sequences (build the store first)")
    if scans is None:
        return keys
    picked = [k for k in keys if k[1] in scans]
    if not picked:
        have = sorted({i for _, i in keys})
        ranges = f"{have[0]}-{have[-1]}" if have == list(range(have[0], have[-1] + 1)) else ",".join(map(str, have))
        asked = sorted(scans)
        shown = ",".join(map(str, asked[:5])) + ("..." if len(asked) > 5 else "")
        raise DataError(store.path, f"--scans {shown}: no sampled scan with these indices (sampled: {ranges})")
    return picked


def _input_files(path: Path) -> list[Path]:
    from lidpm_data.formats.pointio import SUFFIXES
    from lidpm_data.readers.folder import natural_key

    if path.is_file():
        return [path]
    files = sorted((p for p in path.iterdir() if p.is_file() and p.name.lower().endswith(SUFFIXES)), key=natural_key)
    if not files:
        raise DataError(path, f"no point-cloud files ({', '.join(SUFFIXES)}) and not a build store")
    return files


def run_completion(input_path: str | Path, cfg: CompleteConfig, **kw) -> CompleteResult:
    """Complete a store (results become the store run ``run_name``) or point-cloud files; see
    :func:`_run_completion` for the arguments. The scheduler is checked before anything is written, a store
    input is written under its writer lock (:mod:`lidpm_data.store.lock`), and paths handed to workers are absolute
    (a ``tcp://`` cluster may run in another directory)."""
    from lidpm_data.storage import Location, is_url
    from lidpm_data.store.lock import writer_lock

    from .resampling import is_store
    from .runner import Runner

    remote = is_url(input_path)
    input_path = str(input_path) if remote else Path(input_path).absolute()
    cfg = cfg.model_copy(update={"checkpoint": str(Path(cfg.checkpoint).absolute())})
    scheduler = kw.get("scheduler", "auto")
    if scheduler not in ("auto", "synchronous"):
        Runner(scheduler).close()  # unknown or unreachable: one line, nothing written
    if not remote and not (input_path.is_dir() and is_store(input_path)):
        out = kw.get("out")
        if out is None:  # _run_completion refuses it in one line
            return _run_completion(input_path, cfg, **kw)
        from lidpm_data.store.lock import remove_if_only_lock

        out = Path(out).absolute()
        created = not out.exists()
        out.mkdir(parents=True, exist_ok=True)
        try:
            with naming_path(out), writer_lock(out, "lidpm-data complete", tidy=True):  # one writer per output folder
                return _run_completion(input_path, cfg, **{**kw, "out": out})
        finally:
            if created:
                remove_if_only_lock(out)  # refused before any output: no empty folder left
    loc = Location(input_path, kw.get("storage_options"))
    with naming_path(str(loc)), writer_lock(loc, "lidpm-data complete"):
        return _run_completion(input_path, cfg, **kw)


def _run_completion(
    input_path: str | Path,
    cfg: CompleteConfig,
    *,
    run_name: str = "lidpm",
    out: str | Path | None = None,
    sequences: list[str] | None = None,
    scans: set[int] | None = None,
    scheduler: str = "auto",
    workers: int | None = None,
    resample: list[str] | None = None,
    resample_method: str = "zbuffer",
    rerun=None,
    on_progress: Callable[[str, int, int], None] | None = None,
    storage_options: dict | None = None,
    force: bool = False,
) -> CompleteResult:
    """Complete a store (results become the store run ``run_name``) or point-cloud files (written under
    ``out`` as ``ply/NAME.ply`` and ``velodyne/NAME.bin``), then optionally resimulate each completion
    with other sensors (``resample``: names of :mod:`lidpm_data.sensors`). ``rerun``: an .rrd path or an open
    recording stream (see :mod:`pipelines.recording`).

    A store run resumes: the selected scans the run already finished (:func:`resume_keys`) are skipped when
    its stored config is this one (up to :data:`RESUME_IGNORED`); another config is refused in one line unless
    ``force``, which recomputes every selected scan."""
    import json
    import os
    import time

    from lidpm_data.sensors import get_sensor
    from lidpm_data.sensors.resample import resolve_ray_drop
    from lidpm_data.storage import is_url

    from . import __version__
    from .resampling import is_store
    from .runner import Runner

    t_run = time.perf_counter()
    remote = is_url(input_path)  # a URL input is a store (s3://bucket/kitti.zarr)
    input_path = str(input_path) if remote else Path(input_path)
    if not remote and not input_path.exists():
        raise DataError(input_path, "does not exist (expected a build store or point-cloud files)")
    sensors = [get_sensor(s) for s in (resample or [])]  # unknown names fail before any work
    for s in sensors:  # and --ray-drop measured for a sensor without a measured one
        resolve_ray_drop(s, cfg.ray_drop)
    if cfg.refine is not None:
        from lidpm_model.loader import load_refiner

        load_refiner(cfg.refine, cfg.device)  # a bad refinement checkpoint fails before any work (read once)
    store_mode = remote or (input_path.is_dir() and is_store(input_path))
    if store_mode:  # the selection is checked before the checkpoint is read
        from lidpm_data.store import check_run_name, open_store

        check_run_name(run_name, input_path)  # before any work
        store = open_store(input_path, mode="a", storage_options=storage_options)
        input_path = store.path  # credentials never reach the run's config
        keys = select_store_scans(store, sequences, scans)
    model = completion_model(cfg)  # its network is built by the first batch, in whichever process runs it
    card = model.card
    if cfg.model is not None and cfg.model != card.kind:
        raise DataError(Path(cfg.checkpoint), f"--model {cfg.model}: this checkpoint is a {card.kind} model")
    n_cond = cfg.n_cond or card.n_cond
    update: dict = {"n_cond": n_cond, "model": card.kind}
    if card.kind == "onepass":  # one network call: no sampler, steps, solver or guidance
        moved = diffusion_options(cfg)
        if moved:
            verb = "is an option" if len(moved) == 1 else "are options"
            raise DataError(Path(cfg.checkpoint), f"a one-pass completer makes one unguided network call: "
                                                  f"{', '.join(moved)} {verb} of a diffusion model")
        update.update(steps=1, duplication=card.points.start // card.n_cond)
    else:
        model.check_sampler(cfg.sampler)
        update["steps"] = card.default_steps if cfg.steps is None else cfg.steps
    if card.formulation == "lidiff":
        update["disc_points"] = 0  # LiDiff's start cloud is FPS(scan) x 10, no ground disc
    if cfg.source == "auto":
        update["source"] = "scene" if store_mode else "fused"
    elif cfg.source == "scene" and not store_mode:
        raise DataError(input_path, "--source scene needs a build store input (its map); files resimulate the "
                                    "fused scene")
    cfg = cfg.model_copy(update=update)
    config = {"kind": "lidpm-completion", "lidpm_version": __version__, "input": str(input_path),
              "run": run_name if store_mode else None, **cfg.model_dump(), "models": model_digests(cfg)}
    skipped: list[tuple[str, int]] = []
    if store_mode:
        keys, skipped = resume_keys(store, run_name, config, keys, force)
        inputs = store_inputs(store, keys, cfg, n_cond)
    else:
        if out is None:
            raise DataError(input_path, "completing files needs --out DIR")
        files = _input_files(input_path)
        if scans is not None:
            files = [f for k, f in enumerate(files) if k in scans]
        inputs = file_inputs(files, cfg, n_cond)

    from .recording import detail_of

    record = detail_of(rerun) if rerun is not None else None  # which diffusion snapshots the recording keeps
    groups = batches(inputs, cfg.batch_size)
    done = 0
    completions: list[Completion] = []
    outputs: list[str] = []
    fused_stats: list[dict] = []
    fused_clouds: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}  # for the recording only
    scene_clouds: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}
    if store_mode:
        store.create_run(run_name, config)
    else:
        out_dir = Path(out)
        (out_dir / "ply").mkdir(parents=True, exist_ok=True)
        if cfg.refine is not None:
            (out_dir / "diffusion").mkdir(parents=True, exist_ok=True)
        (Path(out) / "complete.json").write_text(json.dumps(config, indent=2))

    by_key = {s.key: s for s in inputs}
    scenes = None
    if store_mode:  # the drive's map: labels of completed points, and the sequence scenes
        from .scenes import StoreScenes

        scenes = StoreScenes(store, cfg.scene)

    def write(c: Completion) -> None:
        nonlocal done
        fz = fuse_with_scan(c, by_key[c.key], cfg, store if store_mode else None, scenes)
        attrs = {"raw_points": c.raw_points, "seconds": round(c.seconds, 3), "azimuth_coverage": c.coverage}
        if store_mode:
            if c.diffusion_points is not None:
                attrs.update(diffusion_points=len(c.diffusion_points), refine_seconds=round(c.refine_seconds, 3))
            # the scan's records are written by the driver (this process) every couple of seconds and at the end
            store.write_run(run_name, c.key[0], c.key[1], c.points, attrs, diffusion=c.diffusion_points, flush=False)
            store.write_fused(run_name, c.key[0], c.key[1], fz.xyz, fz.labels, fz.intensity, fz.stats, flush=False)
            if cfg.source == "scene":
                sc = scene_with_completion(scenes, c, store, cfg)
                added = sc.source == 2
                store.write_scene(run_name, c.key[0], c.key[1], sc.xyz[added],
                                  None if sc.labels is None else sc.labels[added],
                                  None if sc.intensity is None else sc.intensity[added], sc.stats, flush=False)
                if rerun is not None:
                    scene_clouds[c.key] = (sc.xyz, sc.source)
            outputs.append(f"{input_path}:runs/{run_name}/{c.key[0]}/{c.key[1]:06d}")
        else:
            from lidpm_data.formats.kitti import write_bin
            from lidpm_data.formats.pointio import Cloud, write_cloud

            from .resampling import FUSED_SIDECAR

            if c.diffusion_points is not None:
                write_cloud(out_dir / "diffusion" / f"{c.name}.ply", c.diffusion_points)
            write_cloud(out_dir / "ply" / f"{c.name}.ply", c.points)
            write_bin(out_dir / "velodyne" / f"{c.name}.bin", c.points)
            write_cloud(out_dir / "fused" / f"{c.name}.ply", Cloud(fz.xyz, fz.intensity, None, fz.labels))
            (out_dir / "fused" / f"{c.name}{FUSED_SIDECAR}").write_text(json.dumps({**fz.stats, **attrs}))
            outputs.append(str(out_dir / "ply" / f"{c.name}.ply"))
        fused_stats.append({"name": c.name, **fz.stats, "azimuth_coverage": c.coverage})
        if rerun is not None:
            fused_clouds[c.key] = (fz.xyz, fz.observed)
        done += 1
        if on_progress is not None:
            on_progress("complete", done, len(inputs))

    if scheduler == "auto":  # CPU: one single-threaded process per core (torch's threads gain nothing here)
        many = cfg.device == "cpu" and len(groups) > 1 and (workers or os.cpu_count() or 1) > 1
        scheduler = "processes" if many else "synchronous"
    try:
        if scheduler == "synchronous" or len(groups) <= 1:
            for g in groups:
                for c in complete_batch(g, cfg, record):
                    write(c)
                    completions.append(c)
        else:
            import dask

            if scheduler == "processes" and cfg.device != "cpu":
                raise DataError(None, "--scheduler processes runs on CPU; use synchronous with --device cuda")
            tasks = [dask.delayed(complete_batch, pure=False)(g, cfg, record) for g in groups]
            os.environ.setdefault("OMP_NUM_THREADS", "1")
            with Runner(scheduler, workers) as runner, _one_torch_thread(scheduler == "threads"):
                for res in runner.run(tasks, on_item=lambda k, r: [write(c) for c in r]):
                    completions.extend(res)
    finally:
        if store_mode:
            store.flush_records()  # the finished scans' records (an interrupted run keeps them for a rerun)

    resampled: dict[str, str] = {}
    for sensor in sensors:
        resampled[sensor.name] = _resample_outputs(input_path, store_mode, run_name, out, sensor, resample_method,
                                                   cfg, on_progress, {c.name for c in completions}, storage_options)
    result = CompleteResult(completions, outputs, resampled, time.perf_counter() - t_run, config, fused_stats,
                            skipped)
    if rerun is not None:
        from .recording import record_completion

        record_completion(rerun, inputs, completions, store if store_mode else None, resampled_clouds(result),
                          fused_clouds, scene_clouds)
    return result


#: Config fields a resumed run may change: they cannot change a stored result (the version; where the store is;
#: how scans are batched and on which device, which the results do not depend on up to float rounding; what
#: --resample resimulates and from where, which is recomputed on every --resample). A source that writes
#: sequence scenes still counts a scan as finished only once its scene is there (:func:`resume_keys`).
RESUME_IGNORED = ("lidpm_version", "input", "run", "batch_size", "device", "mount_offset", "source")


@contextlib.contextmanager
def _one_torch_thread(on: bool):
    """One intra-op torch thread while ``on`` (scans completed in threads of this process): concurrent tasks share
    torch's intra-op pool, whose work split then varies with their timing and changes the float sums of a run."""
    if not on:
        yield
        return
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def model_digests(cfg: CompleteConfig) -> dict[str, str | None]:
    """Content digests of the checkpoint files (``checkpoint``, ``refine``): a resumed run compares what the
    model is, not where its file lies."""
    from lidpm_model.checkpoint import file_digest

    return {k: None if p is None else file_digest(p) for k, p in (("checkpoint", cfg.checkpoint),
                                                                   ("refine", cfg.refine))}


def config_differences(stored: dict, config: dict) -> list[str]:
    """The fields (``fusion.near_radius`` for nested ones) in which two run configs differ, leaving out
    :data:`RESUME_IGNORED` and, when both name their models' digests, the checkpoint paths (a run stored
    before the digests is compared by the paths)."""
    from .resume import config_differences as differences

    ignored = set(RESUME_IGNORED)
    ignored |= {"checkpoint", "refine"} if stored.get("models") and config.get("models") else {"models"}
    # a run stored before the one-pass completer (no "model") was made by a diffusion model
    stored, config = ({**c, "model": c.get("model") or "diffusion"} for c in (stored, config))
    return differences(stored, config, ignored)


def resume_keys(store, run_name: str, config: dict, keys: list[tuple[str, int]], force: bool = False
                ) -> tuple[list[tuple[str, int]], list[tuple[str, int]]]:
    """(scans to complete, scans skipped) of the selection ``keys`` for run ``run_name``: a scan is finished
    when its record holds every part the run writes (the completion, the fused scene, and the sequence scene
    when ``config['source']`` is ``scene``). A run that holds scans made with another config is refused (one
    line naming the fields) unless ``force``; ``force`` recomputes every selected scan. The records of the
    scans to compute go first (one write), so none is listed while it is written again."""
    if run_name not in store.run_names():
        return keys, []
    records = store.set_scans("runs", run_name)
    if force:
        store.forget_scans("runs", run_name, [k for k in keys if k in records])
        return keys, []
    if records:
        differ = config_differences(store.run_config(run_name), config)
        if differ:
            from .resume import fields_text

            raise DataError(store.path, f"run {run_name!r} was made with other settings ({fields_text(differ)}); "
                                        "--force recomputes the selected scans, or choose another --run")
    need = ("run", "fused") + (("scene",) if config.get("source") == "scene" else ())
    done = [k for k in keys if all(p in records.get(k, {}) for p in need)]
    finished = set(done)
    todo = [k for k in keys if k not in finished]
    store.forget_scans("runs", run_name, [k for k in todo if k in records])  # half done by a killed run
    return todo, done


def fuse_with_scan(c: Completion, scan: ScanInput, cfg: CompleteConfig, store=None, scenes=None):
    """The fused scene of a completion: the whole raw scan it came from (store raw stage, or the input file)
    plus the completed points in space the scan did not observe (:func:`lidpm_data.drive.fusion.fuse`) of which
    the model is confident (:func:`lidpm_data.drive.confidence.confident_mask` against the raw scan and the
    completion's other samples; ``cfg.confidence``). A labelled scan's completed points take the labels of the
    drive's labelled map where it agrees around them (``scenes``: the store's :class:`pipelines.scenes.StoreScenes`;
    :func:`~lidpm_data.drive.confidence.vote_labels`), else 0."""
    from lidpm_data.drive.confidence import confident_mask
    from lidpm_data.drive.fusion import fuse

    if store is not None:
        raw, labels = store.read_raw(*c.key)
        xyz, intensity, ring = raw[:, :3], raw[:, 3], None
    else:
        from lidpm_data.formats.pointio import read_cloud

        cloud = read_cloud(scan.source)
        xyz, intensity, ring, labels = cloud.xyz, cloud.intensity, cloud.ring, cloud.label
    confident = confident_mask(c.points, xyz, c.others, cfg.confidence)
    completed_labels = None
    if labels is not None and scenes is not None:
        completed_labels = completion_labels(scenes, c.key, c.points, confident, cfg)
    try:
        return fuse(xyz, c.points, cfg.fusion, labels=labels, intensity=intensity, ring=ring, confident=confident,
                    completed_labels=completed_labels)
    except DataError as exc:
        raise DataError(scan.source, exc.problem) from None


def scene_with_completion(scenes, c: Completion, store, cfg: CompleteConfig):
    """The sequence scene of a store scan with the completed points the model is confident of (the same rule as
    the fused scene's, against the raw scan) where no scan of the window saw anything; their labels from the
    drive's labelled map (:func:`completion_labels`)."""
    from lidpm_data.drive.confidence import confident_mask

    raw, labels = store.read_raw(*c.key)
    confident = confident_mask(c.points, raw[:, :3], c.others, cfg.confidence)
    comp = c.points[confident]
    comp_labels = None
    if labels is not None:
        comp_labels = completion_labels(scenes, c.key, comp, np.ones(len(comp), bool), cfg)
    return scenes.scene(c.key[0], c.key[1], completion=comp, completion_labels=comp_labels)


def completion_labels(scenes, key: tuple[str, int], points: np.ndarray, wanted: np.ndarray,
                      cfg: CompleteConfig) -> np.ndarray:
    """Labels of a store scan's completed ``points`` (its frame) from the drive's labelled map
    (:func:`lidpm_data.drive.confidence.vote_labels` with ``cfg.labels``), computed for the ``wanted`` points
    only; 0 elsewhere and wherever the map does not agree."""
    from lidpm_data.drive.confidence import vote_labels

    out = np.zeros(len(points), np.uint32)
    if wanted.any():
        seq, i = key
        near, lab = scenes.labelled_map(seq, scenes.store.pose(seq, i), cfg.max_range + cfg.labels.radius)
        out[wanted] = vote_labels(points[wanted], near, lab, cfg.labels)[0]
    return out


def _resample_outputs(input_path, store_mode: bool, run_name: str, out, sensor, method: str, cfg: CompleteConfig,
                      on_progress, names: set[str], storage_options: dict | None = None) -> str:
    """Resimulate ``cfg.source`` (the scenes, the fused scenes, the completions or the raw scans) with ``sensor``
    into a SemanticKITTI tree; returns its root."""
    from lidpm_data.sensors.resample import ResampleConfig, resolve_ray_drop

    from .resampling import plan_inputs, resample_to_kitti

    if store_mode:
        source = input_path
        plans = plan_inputs(input_path, stage=f"run:{run_name}", source=cfg.source, storage_options=storage_options)
        if out is None and not isinstance(input_path, Path):
            raise DataError(input_path, "--resample of a remote store's completions needs --out DIR")
        target = Path(out) if out is not None else input_path.parent / f"{input_path.name}.{run_name}"
    else:
        folder = {"fused": "fused", "completion": "ply"}.get(cfg.source)
        source = Path(out) / folder if folder else input_path
        plans = plan_inputs(source)
        if folder is None:  # the raw scans: only those that were completed
            for plan in plans:
                plan.scans = [r for r in plan.scans if r.source.name.split(".")[0] in names]
        target = Path(out)
    default = "scene" if store_mode else "fused"
    root = target / (f"resampled_{sensor.name}" if cfg.source == default else f"resampled_{sensor.name}_{cfg.source}")

    def prog(seq: str, k: int, n: int) -> None:
        if on_progress is not None:
            on_progress(f"resample {sensor.name}", k, n)

    resample_to_kitti(source, plans, root, sensor,
                      ResampleConfig(method=method, seed=cfg.seed, mount_offset=cfg.mount_offset,
                                     ray_drop=resolve_ray_drop(sensor, cfg.ray_drop)),
                      progress=prog, overwrite=True, workers=None)
    return str(root)


def resampled_clouds(result: CompleteResult) -> dict[str, dict[str, np.ndarray]]:
    """{sensor: {completion name: points}} read back from the written trees (for recordings)."""
    from lidpm_data.formats import kitti

    out: dict[str, dict[str, np.ndarray]] = {}
    for name, root in result.resampled.items():
        clouds = {}
        for seq in kitti.list_sequences(root):
            s = kitti.open_sequence(root, seq)
            for i, sid in enumerate(s.scan_ids):
                clouds[f"{seq}/{sid}"] = s.read_scan(i)[:, :3]
        out[name] = clouds
    return out


BUNDLED_CHECKPOINT = "tiny_synthetic.pt"
BUNDLED_REFINE_CHECKPOINT = "refine_tiny_synthetic.pt"
BUNDLED_ONEPASS_CHECKPOINT = "onepass_tiny_synthetic.pt"
#: The model ``complete --resample`` of a store uses without --model/--checkpoint: the one-pass completer, which
#: completes with a lower CD than the diffusion model on the demo world and on a second world (seed 5), refined and
#: unrefined, at 37.9x less CPU a scan (issue 31's bar: CD <= diffusion's on both, >= 20x cheaper;
#: benchmarks/RESULTS.md, "One-pass completer"). ``complete`` alone keeps LiDPM's diffusion (the paper's method).
RESAMPLE_DEFAULT_MODEL = "onepass"


def default_model_checkpoint(model: str) -> str:
    """The bundled checkpoint of ``model`` (``diffusion`` or ``onepass``)."""
    if model == "onepass":
        return _bundled(BUNDLED_ONEPASS_CHECKPOINT, "this installation has no bundled one-pass completer",
                        "train one with `lidpm-data train --task onepass`")
    return default_checkpoint()


def default_checkpoint() -> str:
    """The bundled ``tiny`` checkpoint (trained on the synthetic world only; see README)."""
    return _bundled(BUNDLED_CHECKPOINT, "no --checkpoint given and this installation has no bundled checkpoint",
                    "train one with `lidpm-data train`")


def default_refine_checkpoint() -> str:
    """The bundled ``refine-tiny`` checkpoint (trained on the synthetic world only; see README)."""
    return _bundled(BUNDLED_REFINE_CHECKPOINT, "this installation has no bundled refinement checkpoint",
                    "give --refine CKPT or none")


def _bundled(name: str, missing: str, advice: str) -> str:
    """The path of ``lidpm_model/resources/NAME``; one line (``missing (where); advice``) when it is absent."""
    from importlib import resources

    path = resources.files("lidpm_model").joinpath("resources", name)
    if not path.is_file():
        raise DataError(None, f"{missing} (lidpm_model/resources/{name}); {advice}")
    return str(path)


def resolve_refine(option: str | None, diffusion_checkpoint: str | None) -> str | None:
    """``--refine``: a checkpoint path, ``bundled`` or ``none``; not given: the bundled refinement model with a
    bundled model (``diffusion_checkpoint`` None: the diffusion model or the one-pass completer), no refinement
    with a user's model."""
    if option is None:
        return default_refine_checkpoint() if diffusion_checkpoint is None else None
    if option.lower() == "none":
        return None
    if option.lower() == "bundled":
        return default_refine_checkpoint()
    if not Path(option).is_file():
        raise DataError(Path(option), "--refine: no such checkpoint file (or use bundled / none)")
    return option
