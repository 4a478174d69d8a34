"""Unconditional scene generation (LiDPM with γ = 0) from a street layout, written as datasets.

The LiDPM paper's second use of its vanilla-DDPM formulation: switch the conditioning off and start the
denoising from a cloud sampled from an arbitrary shape instead of a scan. Per scene ``k`` (``first``,
``first + 1``, …):

1. the **start cloud**: the layout's surfaces (:mod:`lidpm_data.synth.layouts`: roads, parking strips, curbs,
   sidewalks, façades, poles, parked cars; its random lots, poles and cars drawn from the scene's seed) sampled
   by area, farthest-point sampled to the model's unique budget (``points / duplication``; the bundled tiny
   model: 2K) and repeated ``duplication`` (10) times like a scan's start cloud;
2. noised to t0 − 1 (t0 = 300; ``t0 = 1000`` starts from pure noise and is refused for a model trained on t < 300
   only, as the bundled one is) and denoised with DPM-Solver++ (20 steps) or DDPM on the model's schedule, γ = 0:
   the unconditional branch alone, one network pass per step, no condition;
3. post-processed as a completion (:func:`pipelines.complete.postprocess`, the layout's start cloud standing in for
   the condition: d < 50 m, mean(z) − 2·std(z) < z < max(z)); then the refinement network (6× points, post-
   processed again) when the run has one (the bundled refine-tiny model with the bundled diffusion model).

Each scene has its own seed (a function of the run's seed and the scene's index only), runs alone in its
network forward and, on CPU, on one torch thread: a scene is byte-identical whatever ``scenes``, ``first``,
the scheduler or the order. Outputs under ``out`` (see :func:`run_generation`).
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from lidpm_data.errors import DataError
from lidpm_data.synth.layouts import LayoutConfig

SEQUENCE = "00"
OUTPUT_FOLDERS = ("ply", "diffusion", "start", "sequences")
CONFIG_NAME = "generate.json"


class GenerateConfig(BaseModel):
    """Settings of one generation run (saved as ``generate.json`` beside the outputs)."""

    model_config = ConfigDict(extra="forbid")

    layout: str = Field(description="straight, crossing, turn, or a polyline file (see lidpm_data.synth.layouts)")
    scenes: int = Field(1, ge=1, description="scenes to generate")
    first: int = Field(0, ge=0, description="index of the first scene (scene k is the same in every run)")
    seed: int = Field(0, ge=0)
    checkpoint: str = Field(description="diffusion checkpoint")
    refine: str | None = Field(None, description="refinement checkpoint; None = no refinement")
    sampler: Literal["dpm-solver", "ddpm"] = "dpm-solver"
    steps: int | None = Field(None, ge=1, description="DPM-Solver steps (default 20; DDPM takes t0 steps)")
    t0: int = Field(300, ge=1, le=1000, description="start step: the layout cloud is noised to t0 - 1")
    guidance: float = Field(0.0, ge=0.0, le=0.0, description="γ: always 0 (the unconditional branch only)")
    points: int | None = Field(None, ge=1, description="start points (default: the checkpoint's budget)")
    duplication: int = Field(10, ge=1, description="start cloud = FPS(layout, points / duplication) x duplication")
    density: float | None = Field(None, gt=0, description="layout samples per m² before the FPS (default: about "
                                                          "10 per unique start point on the ground)")
    postprocess: bool = True
    max_range: float = Field(50.0, gt=0)
    device: str = "cpu"
    resample: list[str] = Field(default_factory=list, description="resimulate every scene with these sensors")
    resample_method: Literal["zbuffer", "raycast"] = "zbuffer"
    ray_drop: float | Literal["measured"] | None = Field(
        None, description="ray drop of the resimulation (a probability or 'measured', seeded by seed); None = "
                          "measured for a sensor with a measured ray drop, else none")
    params: LayoutConfig = Field(default_factory=LayoutConfig, description="the street's cross-section")

    @property
    def indices(self) -> list[int]:
        return list(range(self.first, self.first + self.scenes))


@dataclass
class Scene:
    """One generated scene: its start cloud (unique points + layout labels), the diffusion output and the
    final scene (refined when the run refines; else the diffusion output)."""

    index: int
    seed: int
    start: np.ndarray  # (n_unique, 3) the layout sample the start cloud repeats
    start_labels: np.ndarray  # (n_unique,) raw SemanticKITTI ids of the layout surfaces
    diffusion: np.ndarray  # (K, 3) post-processed diffusion output
    points: np.ndarray  # (K', 3) the scene
    raw_points: int
    seconds: float
    refine_seconds: float = 0.0
    steps: list[np.ndarray] = field(default_factory=list)  # recorded x_t (for rerun)
    step_ts: list[int] = field(default_factory=list)
    refined: bool = False  # ``points`` is the refinement network's output of ``diffusion``

    @property
    def name(self) -> str:
        return f"{self.index:06d}"


@dataclass
class GenerateResult:
    scenes: list[Scene]
    out: Path
    resampled: dict[str, str]  # sensor -> root of its tree
    seconds: float
    config: dict


# ----------------------------------------------------------------------------- seeds and the layout
def scene_seeds(seed: int, index: int) -> tuple[np.random.Generator, int]:
    """(layout generator, torch seed) of scene ``index``: functions of (seed, index) only."""
    state = np.random.SeedSequence([int(seed), int(index), 0x6E7]).generate_state(2, np.uint32)
    torch_seed = ((int(state[0]) << 32) | int(state[1])) & 0x7FFF_FFFF_FFFF_FFFF
    return np.random.default_rng([int(seed), int(index), 0x1A7]), torch_seed


def resolve_layout(spec: str, params: LayoutConfig):
    """A named layout, or a polyline file (one DataError naming it when it is unusable)."""
    from lidpm_data.synth.layouts import layout_from

    return layout_from(spec, params)


def start_for(cfg: GenerateConfig, index: int) -> tuple[np.ndarray, np.ndarray, int]:
    """(start cloud (points, 3), labels of its unique points, torch seed) of scene ``index`` of a resolved config
    (``points`` set)."""
    from lidpm_data.synth.layouts import layout_start_cloud

    rng, torch_seed = scene_seeds(cfg.seed, index)
    layout = resolve_layout(cfg.layout, cfg.params)
    start, labels = layout_start_cloud(layout, cfg.params, cfg.points // cfg.duplication, cfg.duplication, rng,
                                       cfg.density)
    return start, labels, torch_seed


@contextlib.contextmanager
def _torch_threads(device: str, n: int = 1):
    """On CPU, run with ``n`` torch threads (a scene's bytes then do not depend on the machine's default)."""
    import torch

    if not device.startswith("cpu"):
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def generation_model(cfg: GenerateConfig):
    """The run's :class:`~lidpm_model.loader.CompletionModel` (read once per process)."""
    from lidpm_model.loader import load_model

    return load_model(cfg.checkpoint, cfg.device, cfg.refine)


def generate_scene(cfg: GenerateConfig, index: int, record_steps: int = 0,
                   on_step: Callable[[int, int], None] | None = None) -> Scene:
    """Generate scene ``index`` of a resolved config (a dask task: pure inputs, returns arrays)."""
    import torch

    from .complete import postprocess

    t_start = time.perf_counter()
    model = generation_model(cfg)
    start, labels, torch_seed = start_for(cfg, index)
    n_unique = cfg.points // cfg.duplication
    unique = start[:n_unique]
    n_steps = model.steps_for(cfg.sampler, cfg.t0, cfg.steps)
    keep = set(np.linspace(0, n_steps - 1, min(record_steps, n_steps)).round().astype(int).tolist())
    snaps: list[tuple[int, np.ndarray]] = []

    def callback(info: dict) -> None:
        if info["i"] in keep:
            snaps.append((int(info["t"]), info["x"][0].float().cpu().numpy()))
        if on_step is not None:
            on_step(info["i"] + 1, n_steps)

    with _torch_threads(cfg.device):
        device = model.device
        x_init = torch.from_numpy(start)[None].to(device)
        gen = torch.Generator(device=device).manual_seed(torch_seed)
        x0 = model.sample(x_init, None, guidance=0.0, sampler=cfg.sampler, t0=cfg.t0, steps=cfg.steps,
                          generator=[gen], callback=callback)
        out = x0[0].float().cpu().numpy()
        diffused = postprocess(out, unique, cfg.max_range) if cfg.postprocess else np.ascontiguousarray(out)
        final, t_refine = diffused, 0.0
        refined = cfg.refine is not None and len(diffused) > 0
        if refined:
            t_ref = time.perf_counter()
            final = model.refine([diffused])[0]
            if cfg.postprocess:
                final = postprocess(final, unique, cfg.max_range)
            t_refine = time.perf_counter() - t_ref
    return Scene(index, torch_seed, unique, labels, diffused, final, len(out), time.perf_counter() - t_start,
                 t_refine, [x for _, x in snaps], [t for t, _ in snaps], refined)


# ----------------------------------------------------------------------------- checks before any work
def resolve_config(cfg: GenerateConfig) -> GenerateConfig:
    """Check everything a run needs before anything is written, and fill in the model's budgets: the layout
    (file), the sensors, the checkpoints, the formulation, t0 against the steps the model was trained on, the
    solver steps and the point budget. One error (a DataError or the model's CheckpointError) per problem."""
    from lidpm_data.sensors import get_sensor
    from lidpm_data.sensors.resample import resolve_ray_drop
    from lidpm_data.synth.layouts import LAYOUT_NAMES
    from lidpm_model.errors import CheckpointError

    layout_path = cfg.layout
    if cfg.layout not in LAYOUT_NAMES:
        layout_path = str(Path(cfg.layout).absolute())
    resolve_layout(layout_path, cfg.params)
    for s in cfg.resample:
        resolve_ray_drop(get_sensor(s), cfg.ray_drop)  # an unknown name, or --ray-drop measured without one, fails here
    model = generation_model(cfg.model_copy(update={"refine": None}))
    card = model.card
    if card.kind != "diffusion" or card.formulation != "lidpm":
        what = ("a one-pass completer: it completes a scan in one call and cannot generate"
                if card.kind == "onepass" else f"{card.formulation or card.kind}: LiDiff's local diffusion only "
                                               "perturbs its start cloud around fixed points and cannot generate")
        raise CheckpointError(model.path, f"generation needs a LiDPM diffusion model (this one is {what})")
    card.check_start_step(cfg.t0)  # t0 = 1000 with a model trained on t < 300 only: one line, naming its t-max
    model.check_sampler(cfg.sampler)
    if cfg.sampler == "dpm-solver" and cfg.steps is not None and cfg.steps > cfg.t0:
        raise DataError(None, f"--steps {cfg.steps}: DPM-Solver takes at most t0 = {cfg.t0} steps")
    if cfg.refine is not None:
        from lidpm_model.loader import load_refiner

        load_refiner(cfg.refine, cfg.device)  # a bad refinement checkpoint fails before any work
    points = cfg.points or card.points.start
    if points < cfg.duplication:
        raise DataError(None, f"--points {points}: need at least --duplication ({cfg.duplication}) points")
    points = (points // cfg.duplication) * cfg.duplication
    steps = model.steps_for(cfg.sampler, cfg.t0, cfg.steps)
    return cfg.model_copy(update={"layout": layout_path, "points": points, "steps": steps,
                                  "checkpoint": str(Path(cfg.checkpoint).absolute()),
                                  "refine": None if cfg.refine is None else str(Path(cfg.refine).absolute())})


def check_out(out: Path) -> None:
    """``out`` must be missing, empty, or an earlier generation's output (scenes of the same index are
    replaced); anything else is refused before any work."""
    if out.exists() and not out.is_dir():
        raise DataError(out, "exists and is not a folder")
    if out.is_dir() and not (out / CONFIG_NAME).is_file():
        from lidpm_data.store.lock import LOCK_NAME

        if any(p.name != LOCK_NAME for p in out.iterdir()):
            raise DataError(out, f"exists, is not empty and holds no {CONFIG_NAME}: refusing to write into it "
                                 "(give a new or empty folder)")


# ----------------------------------------------------------------------------- a whole run
def run_generation(cfg: GenerateConfig, out: str | Path, *, scheduler: str = "auto", workers: int | None = None,
                   rerun=None, on_progress: Callable[[str, int, int], None] | None = None) -> GenerateResult:
    """Generate ``cfg.scenes`` scenes into ``out``::

        out/generate.json                    the resolved GenerateConfig, the model's card, per-scene records
        out/ply/NNNNNN.ply                   the scene (refined when the run refines)
        out/diffusion/NNNNNN.ply             with refinement: the diffusion output it refined
        out/start/NNNNNN.ply                 the layout sample the start cloud repeats (labels: surface ids)
        out/sequences/00/velodyne/NNNNNN.bin the scene as a KITTI scan (intensity 0)
        out/sequences/00/poses.txt, calib.txt identity poses (one per index up to the last), Tr = identity
        out/resampled_SENSOR/sequences/00/   with ``cfg.resample``: every scene of this run resimulated

    Everything is checked before anything is written (:func:`resolve_config`, :func:`check_out`); ``out`` is
    written under its writer lock. ``rerun``: an .rrd path (start cloud, steps, result, resampled scans)."""
    from lidpm_data.store.lock import remove_if_only_lock, writer_lock

    from .runner import Runner

    t_run = time.perf_counter()
    out = Path(out).absolute()
    check_out(out)
    if scheduler not in ("auto", "synchronous"):
        Runner(scheduler).close()  # unknown or unreachable: one line, nothing written
    cfg = resolve_config(cfg)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        with writer_lock(out, "lidpm-data generate", tidy=True):
            return _run_locked(cfg, out, scheduler, workers, rerun, on_progress, t_run)
    finally:
        if created:
            remove_if_only_lock(out)


def _config_doc(cfg: GenerateConfig, scenes: list[Scene], resampled: dict[str, str]) -> dict:
    from . import __version__

    card = generation_model(cfg).card
    return {"kind": "lidpm-generation", "lidpm_version": __version__, **cfg.model_dump(mode="json"),
            "model": {"preset": card.preset, "formulation": card.formulation, "t_max": card.noise.t_max,
                      "points": card.points.model_dump(), "note": card.provenance.note},
            "scenes_written": [{"index": s.index, "seed": s.seed, "points": len(s.points),
                                "diffusion_points": len(s.diffusion), "raw_points": s.raw_points,
                                "seconds": round(s.seconds, 3), "refine_seconds": round(s.refine_seconds, 3)}
                               for s in scenes],
            "resampled": resampled}


def _write_json(path: Path, doc: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(doc, indent=2))
    tmp.replace(path)


def _run_locked(cfg: GenerateConfig, out: Path, scheduler: str, workers: int | None, rerun, on_progress,
                t_run: float) -> GenerateResult:
    import os

    from lidpm_data.formats import kitti
    from lidpm_data.formats.pointio import Cloud, write_cloud

    from .runner import Runner

    _write_json(out / CONFIG_NAME, _config_doc(cfg, [], {}))
    velodyne = out / "sequences" / SEQUENCE / "velodyne"
    record = 20 if rerun is not None else 0
    scenes: list[Scene] = []

    def write(scene: Scene) -> None:
        write_cloud(out / "start" / f"{scene.name}.ply", Cloud(scene.start, label=scene.start_labels))
        if cfg.refine is not None:
            write_cloud(out / "diffusion" / f"{scene.name}.ply", scene.diffusion)
        write_cloud(out / "ply" / f"{scene.name}.ply", scene.points)
        kitti.write_bin(velodyne / f"{scene.name}.bin", scene.points)
        scenes.append(scene)
        if on_progress is not None:
            on_progress("generate", len(scenes), cfg.scenes)

    if scheduler == "auto":  # CPU: one single-threaded process per core
        many = cfg.device == "cpu" and cfg.scenes > 1 and (workers or os.cpu_count() or 1) > 1
        scheduler = "processes" if many else "synchronous"
    if scheduler == "synchronous" or cfg.scenes == 1:
        for k in cfg.indices:
            write(generate_scene(cfg, k, record))
    else:
        import dask

        if scheduler == "processes" and cfg.device != "cpu":
            raise DataError(None, "--scheduler processes runs on CPU; use synchronous with --device cuda")
        tasks = [dask.delayed(generate_scene, pure=False)(cfg, k, record) for k in cfg.indices]
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        with Runner(scheduler, workers) as runner:
            runner.run(tasks, on_item=lambda k, s: write(s))
    scenes.sort(key=lambda s: s.index)
    ids = sorted(int(p.name[:6]) for p in velodyne.glob("*.bin") if p.name[:6].isdigit())
    poses = np.tile(np.eye(4), (max(ids) + 1, 1, 1))  # one identity pose per index: poses[int(stem)]
    kitti.write_calib(velodyne.parent / "calib.txt", {"P0": kitti.KITTI_P0, "Tr": np.eye(4)})
    kitti.write_poses(velodyne.parent / "poses.txt", poses)
    resampled = {}
    for name in cfg.resample:
        resampled.update(resample_scenes(out, cfg, name, {s.name for s in scenes}, on_progress))
    _write_json(out / CONFIG_NAME, _config_doc(cfg, scenes, resampled))
    if rerun is not None:
        from .recording import record_generation

        record_generation(rerun, scenes, resampled_scenes(resampled))
    return GenerateResult(scenes, out, resampled, time.perf_counter() - t_run, _config_doc(cfg, scenes, resampled))


def resample_scenes(out: Path, cfg: GenerateConfig, sensor_name: str, names: set[str],
                    on_progress=None) -> dict[str, str]:
    """Resimulate this run's scenes (``out``'s KITTI tree) with one sensor into ``out/resampled_SENSOR``."""
    from lidpm_data.sensors import get_sensor
    from lidpm_data.sensors.resample import ResampleConfig, resolve_ray_drop

    from .resampling import plan_inputs, resample_to_kitti

    sensor = get_sensor(sensor_name)
    plans = plan_inputs(out)
    for plan in plans:
        plan.scans = [r for r in plan.scans if r.scan_id in names]

    def prog(seq: str, k: int, n: int) -> None:
        if on_progress is not None:
            on_progress(f"resample {sensor.name}", k, n)

    root = out / f"resampled_{sensor.name}"
    resample_to_kitti(out, plans, root, sensor,
                      ResampleConfig(method=cfg.resample_method, seed=cfg.seed,
                                     ray_drop=resolve_ray_drop(sensor, cfg.ray_drop)),
                      progress=prog, overwrite=True)
    return {sensor.name: str(root)}


def resampled_scenes(resampled: dict[str, str]) -> dict[str, dict[str, np.ndarray]]:
    """{sensor: {scene name: points}} read back from the resampled trees (for the recording)."""
    from lidpm_data.formats import kitti

    out: dict[str, dict[str, np.ndarray]] = {}
    for name, root in resampled.items():
        seq = kitti.open_sequence(root, SEQUENCE)
        out[name] = {sid: seq.read_scan(i)[:, :3] for i, sid in enumerate(seq.scan_ids)}
    return out
