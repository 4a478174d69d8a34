"""Scene completion with a trained LiDPM network: preprocessing, guided sampling, post-processing, outputs.

Per scan (reference.md §2.6-2.7, §4.4-4.6):

1. the scan is range-filtered (3.5 < d < 50 m); the **condition** is its farthest-point sample (``n_cond``,
   18K for the paper model); the **start cloud** is FPS(scan ∪ ground disc) repeated ``duplication`` (10) times,
   the disc being 1000 points with r ≤ 3.5 m at z = −1.73 m that fill the hole under the car;
2. the start cloud is noised to t0 = 300 and denoised by DPM-Solver++ (20 steps on the truncated schedule) or
   DDPM (all t0 steps), with classifier-free guidance ε = ε_u + γ(ε_c − ε_u), γ = 6; the condition encoder runs
   once per scan and the two passes share one batched forward;
3. post-processing keeps d < 50 m and mean(z) − 2·std(z) < z < max(z) of the condition.

Point budgets come from the checkpoint: a model trained on ``n_cond`` scan points completes from ``n_cond``
points (the ``tiny`` preset trains on 2K/20K points, the ``paper`` one on 18K/180K). Each scan draws its noise
from its own generator seeded by (seed, scan), so results do not depend on batching, order or scheduler.
"""

from __future__ import annotations

import functools
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from lidpm_data import geometry
from lidpm_data.errors import DataError

DISC_STREAM = 7  # scan_rng stream of the ground disc drawn for file inputs


class CompleteConfig(BaseModel):
    """Settings of one completion run (saved with every output)."""

    model_config = ConfigDict(extra="forbid")

    checkpoint: str = Field(description="training checkpoint (.pt)")
    sampler: Literal["dpm-solver", "ddpm"] = "dpm-solver"
    steps: int = Field(20, ge=1, description="DPM-Solver steps (DDPM always takes t0 steps)")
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


@dataclass
class ScanInput:
    """One scan to complete: its key (store (seq, i), or a file stem), the condition and the start cloud."""

    key: tuple[str, int]
    name: str
    cond: np.ndarray  # (n_cond, 3)
    start: np.ndarray  # (n_cond * duplication, 3)
    seed: int
    source: str = ""


@dataclass
class Completion:
    key: tuple[str, int]
    name: str
    points: np.ndarray  # (K, 3) post-processed completion, lidar frame
    raw_points: int  # points before post-processing
    seconds: float
    steps: list[np.ndarray] = field(default_factory=list)  # recorded x_t snapshots (for rerun)
    step_ts: list[int] = field(default_factory=list)


# ----------------------------------------------------------------------------- pure pre/post-processing
def scan_seed(seed: int, key: tuple[str, int] | str) -> int:
    """A 63-bit seed that depends only on (seed, scan)."""
    text = f"{seed}/{key[0]}/{key[1]}" if isinstance(key, tuple) else f"{seed}/{key}"
    return (zlib.crc32(text.encode()) << 31) ^ (seed & 0x7FFFFFFF)


def start_cloud(scan: np.ndarray, disc: np.ndarray, n_cond: int, duplication: int) -> np.ndarray:
    """LiDPM's x_init: FPS(disc ∪ scan) to ``n_cond`` points, repeated ``duplication`` times."""
    pts = np.concatenate([np.asarray(disc, np.float32)[:, :3], np.asarray(scan, np.float32)[:, :3]])
    return np.tile(geometry.fps_sample(pts, n_cond), (duplication, 1))


def prepare_points(xyz: np.ndarray, cfg: CompleteConfig, n_cond: int, rng: np.random.Generator):
    """(condition, start cloud) for a raw scan in the lidar frame."""
    pts = np.asarray(xyz, np.float32)[:, :3]
    pts = pts[geometry.range_mask(pts, cfg.min_range, cfg.max_range)]
    if len(pts) == 0:
        raise ValueError(f"no point with {cfg.min_range} < d < {cfg.max_range} m")
    disc = geometry.ground_disc(cfg.disc_points, cfg.disc_radius, cfg.lidar_height, rng)
    return geometry.fps_sample(pts, n_cond), start_cloud(pts, disc, n_cond, cfg.duplication)


def postprocess(points: np.ndarray, cond: np.ndarray, max_range: float = 50.0) -> np.ndarray:
    """Keep d < max_range and mean(z) − 2·std(z) < z < max(z), z statistics of the condition scan."""
    z = np.asarray(cond, np.float64)[:, 2]
    lo, hi = z.mean() - 2.0 * z.std(), z.max()
    d = np.linalg.norm(points, axis=1)
    keep = (d < max_range) & (points[:, 2] > lo) & (points[:, 2] < hi)
    return np.ascontiguousarray(points[keep], dtype=np.float32)


# ----------------------------------------------------------------------------- the model (once per process)
@functools.lru_cache(maxsize=2)
def load_model(checkpoint: str, device: str):
    """(network in eval mode, training config dict) — cached, so each worker process loads it once."""
    import torch

    from lidpm_model.checkpoint import load_checkpoint, net_from_checkpoint

    torch_device = torch.device(device)
    ckpt = load_checkpoint(checkpoint)
    net = net_from_checkpoint(ckpt, checkpoint).to(torch_device).eval()
    return net, dict(ckpt["config"])


def model_point_budget(checkpoint: str) -> int:
    """The condition size the checkpoint was trained with (read from its config; no network is built)."""
    from lidpm_model.checkpoint import load_checkpoint
    from lidpm_model.training import TrainConfig

    return int(TrainConfig(**dict(load_checkpoint(checkpoint)["config"])).resolved().n_cond)


def complete_batch(scans: list[ScanInput], cfg: CompleteConfig, record_steps: int = 0,
                   on_step: Callable[[int, int], None] | None = None) -> list[Completion]:
    """Complete scans of equal size in one batch (a dask task: pure inputs, returns arrays)."""
    import time

    import torch

    from lidpm_model.samplers import sample_ddpm, sample_dpm_solver

    t_start = time.perf_counter()
    net, _ = load_model(cfg.checkpoint, cfg.device)
    device = torch.device(cfg.device)
    cond = torch.from_numpy(np.stack([s.cond for s in scans])).to(device)
    x_init = torch.from_numpy(np.stack([s.start for s in scans])).to(device)
    gens = [torch.Generator(device=device).manual_seed(s.seed & 0x7FFF_FFFF_FFFF_FFFF) for s in scans]
    with torch.no_grad():
        if cfg.guidance == 0.0:  # unconditional: the null condition only
            feats = net.null_condition(len(scans))
            guidance = None
        else:
            feats = net.encode_condition(cond, with_null=cfg.guidance != 1.0)
            guidance = None if cfg.guidance == 1.0 else cfg.guidance

    def eps_fn(x, t):
        return net.predict_eps(x, t, feats, guidance=guidance)

    n_steps = cfg.t0 if cfg.sampler == "ddpm" else cfg.steps
    keep = set(np.linspace(0, n_steps - 1, min(record_steps, n_steps)).round().astype(int).tolist())
    snaps: list[tuple[int, np.ndarray]] = []

    def callback(info: dict) -> None:
        if info["i"] in keep:
            snaps.append((int(info["t"]), info["x"].float().cpu().numpy()))
        if on_step is not None:
            on_step(info["i"] + 1, n_steps)

    if cfg.sampler == "ddpm":
        x0 = sample_ddpm(eps_fn, x_init, cfg.t0, generator=gens, callback=callback)
    else:
        x0 = sample_dpm_solver(eps_fn, x_init, cfg.t0, cfg.steps, generator=gens, callback=callback)
    out_all = x0.float().cpu().numpy()
    seconds = (time.perf_counter() - t_start) / len(scans)
    results = []
    for b, s in enumerate(scans):
        pts = out_all[b]
        final = postprocess(pts, s.cond, cfg.max_range) if cfg.postprocess else pts
        results.append(Completion(s.key, s.name, final, len(pts), seconds,
                                  [x[b] for _, x in snaps], [t for t, _ in snaps]))
    return results


# ----------------------------------------------------------------------------- inputs
def store_inputs(store, keys: list[tuple[str, int]], cfg: CompleteConfig, n_cond: int) -> list[ScanInput]:
    """Scans of a built store: condition = the stored 18K FPS sample (or a new FPS of the cropped input for
    another budget), start = FPS(stored disc ∪ cropped input) × duplication."""
    out = []
    for seq, i in keys:
        samples = store.read_samples(seq, i)
        scan = store.read_input(seq, i)
        cond = samples["scan"] if len(samples["scan"]) == n_cond else geometry.fps_sample(scan, n_cond)
        start = start_cloud(scan, samples["disc"], n_cond, cfg.duplication)
        out.append(ScanInput((seq, i), f"{seq}/{i:06d}", cond, start, scan_seed(cfg.seed, (seq, i)),
                             f"{store.path}:{seq}/{i:06d}"))
    return out


def file_inputs(paths: list[Path], cfg: CompleteConfig, n_cond: int) -> list[ScanInput]:
    """Point-cloud files (.bin/.ply/.pcd/.npy/.pcd.bin) in the lidar frame."""
    from lidpm_data.pointio import read_cloud

    out = []
    for k, path in enumerate(paths):
        xyz = read_cloud(path).xyz
        stem = path.name.split(".")[0]
        rng = geometry.scan_rng(cfg.seed, 0, zlib.crc32(stem.encode()), DISC_STREAM)
        try:
            cond, start = prepare_points(xyz, cfg, n_cond, rng)
        except ValueError as exc:
            raise DataError(path, str(exc)) from None
        out.append(ScanInput(("files", k), stem, cond, start, scan_seed(cfg.seed, stem), str(path)))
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


def _input_files(path: Path) -> list[Path]:
    from lidpm_data.pointio import SUFFIXES

    from .resampling import natural_key

    if path.is_file():
        return [path]
    files = sorted((p for p in path.iterdir() if p.is_file() and p.name.lower().endswith(SUFFIXES)), key=natural_key)
    if not files:
        raise DataError(path, f"no point-cloud files ({', '.join(SUFFIXES)}) and not a build store")
    return files


def run_completion(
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
) -> CompleteResult:
    """Complete a store (results become the store run ``run_name``) or point-cloud files (written under
    ``out`` as ``ply/NAME.ply`` and ``velodyne/NAME.bin``), then optionally resimulate each completion
    with other sensors (``resample``: names of :mod:`lidpm_data.sensors`). ``rerun``: an .rrd path or an open
    recording stream (see :mod:`pipelines.recording`)."""
    import json
    import os
    import time

    from lidpm_data.sensors import get_sensor
    from lidpm_data.storage import is_url

    from . import __version__
    from .build import Runner
    from .resampling import is_store

    t_run = time.perf_counter()
    remote = is_url(input_path)  # a URL input is a store (s3://bucket/kitti.zarr)
    input_path = str(input_path) if remote else Path(input_path)
    if not remote and not input_path.exists():
        raise DataError(input_path, "does not exist (expected a build store or point-cloud files)")
    sensors = [get_sensor(s) for s in (resample or [])]  # unknown names fail before any work
    n_cond = cfg.n_cond or model_point_budget(cfg.checkpoint)
    cfg = cfg.model_copy(update={"n_cond": n_cond})
    store_mode = remote or (input_path.is_dir() and is_store(input_path))
    if store_mode:
        from lidpm_data.store import check_run_name, open_store

        check_run_name(run_name, input_path)  # before any work
        store = open_store(input_path, mode="a", storage_options=storage_options)
        input_path = store.path  # credentials never reach the run's config
        keys = store.scan_keys("sample", sequences)
        if scans is not None:
            keys = [k for k in keys if k[1] in scans]
        if not keys:
            raise DataError(input_path, "no sampled scan matches the selection (build the store first)")
        inputs = store_inputs(store, keys, cfg, n_cond)
    else:
        if out is None:
            raise DataError(input_path, "completing files needs --out DIR")
        files = _input_files(input_path)
        if scans is not None:
            files = [f for k, f in enumerate(files) if k in scans]
        inputs = file_inputs(files, cfg, n_cond)
    config = {"kind": "lidpm-completion", "lidpm_version": __version__, "input": str(input_path),
              "run": run_name if store_mode else None, **cfg.model_dump()}

    record = 20 if rerun is not None else 0
    groups = batches(inputs, cfg.batch_size)
    done = 0
    completions: list[Completion] = []
    outputs: list[str] = []
    if store_mode:
        store.create_run(run_name, config)
    else:
        out_dir = Path(out)
        (out_dir / "ply").mkdir(parents=True, exist_ok=True)
        (Path(out) / "complete.json").write_text(json.dumps(config, indent=2))

    def write(c: Completion) -> None:
        nonlocal done
        if store_mode:
            store.write_run(run_name, c.key[0], c.key[1], c.points,
                            {"raw_points": c.raw_points, "seconds": round(c.seconds, 3)})
            outputs.append(f"{input_path}:runs/{run_name}/{c.key[0]}/{c.key[1]:06d}")
        else:
            from lidpm_data.kitti import write_bin
            from lidpm_data.pointio import write_cloud

            write_cloud(out_dir / "ply" / f"{c.name}.ply", c.points)
            write_bin(out_dir / "velodyne" / f"{c.name}.bin", c.points)
            outputs.append(str(out_dir / "ply" / f"{c.name}.ply"))
        done += 1
        if on_progress is not None:
            on_progress("complete", done, len(inputs))

    if scheduler == "auto":  # CPU: one single-threaded process per core (torch's threads gain nothing here)
        many = cfg.device == "cpu" and len(groups) > 1 and (workers or os.cpu_count() or 1) > 1
        scheduler = "processes" if many else "synchronous"
    if scheduler == "synchronous" or len(groups) == 1:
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
        with Runner(scheduler, workers) as runner:
            for res in runner.run(tasks, on_item=lambda k, r: [write(c) for c in r]):
                completions.extend(res)

    resampled: dict[str, str] = {}
    for sensor in sensors:
        resampled[sensor.name] = _resample_outputs(input_path, store_mode, run_name, out, sensor, resample_method,
                                                   cfg.seed, on_progress, storage_options)
    result = CompleteResult(completions, outputs, resampled, time.perf_counter() - t_run, config)
    if rerun is not None:
        from .recording import record_completion

        record_completion(rerun, inputs, completions, store if store_mode else None, resampled_clouds(result))
    return result


def _resample_outputs(input_path: Path, store_mode: bool, run_name: str, out, sensor, method: str, seed: int,
                      on_progress, storage_options: dict | None = None) -> str:
    """Resimulate the completions with ``sensor`` into a SemanticKITTI tree; returns its root."""
    from lidpm_data.resample import ResampleConfig

    from .resampling import plan_inputs, resample_to_kitti

    if store_mode:
        source = input_path
        plans = plan_inputs(input_path, stage=f"run:{run_name}", storage_options=storage_options)
        if out is None and not isinstance(input_path, Path):
            raise DataError(input_path, "--resample of a remote store's completions needs --out DIR")
        target = Path(out) if out is not None else input_path.parent / f"{input_path.name}.{run_name}"
    else:
        source = Path(out) / "ply"
        plans = plan_inputs(source)
        target = Path(out)
    root = target / f"resampled_{sensor.name}"

    def prog(seq: str, k: int, n: int) -> None:
        if on_progress is not None:
            on_progress(f"resample {sensor.name}", k, n)

    resample_to_kitti(source, plans, root, sensor, ResampleConfig(method=method, seed=seed), progress=prog,
                      overwrite=True)
    return str(root)


def resampled_clouds(result: CompleteResult) -> dict[str, dict[str, np.ndarray]]:
    """{sensor: {completion name: points}} read back from the written trees (for recordings)."""
    from lidpm_data import kitti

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


def default_checkpoint() -> str:
    """The bundled ``tiny`` checkpoint (trained on the synthetic world only; see README)."""
    from importlib import resources

    path = resources.files("lidpm_model").joinpath("resources", BUNDLED_CHECKPOINT)
    if not path.is_file():
        raise DataError(None, "no --checkpoint given and this installation has no bundled checkpoint "
                              f"(lidpm_model/resources/{BUNDLED_CHECKPOINT}); train one with `lidpm-data train`")
    return str(path)
