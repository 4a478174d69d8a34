"""``lidpm-data demo``: the whole tool on a small synthetic world, in one go.

synth (one sequence at full HDL-64E density) → build (map, crops, 18K/180K samples) → complete a few scans with
the bundled tiny model (DPM-Solver, 20 steps, γ = 6, then the bundled 6× refinement network) and resimulate their
fused scenes as HDL-32E scans → evaluate against the ground truth beside the raw scan, the fused scene and the
10×-duplicated input. Every stage goes into one rerun recording. The fused scene holds only the completed points
the model is confident of (two samples per scan: :mod:`lidpm_data.drive.confidence`); :func:`fused_verdict` says on
which target metrics it beats the raw scan.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from lidpm_data.errors import DataError


class DemoConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    n_scans: int = Field(12, ge=2, description="scans of the synthetic sequence")
    complete_scans: int = Field(3, ge=1, description="scans to complete (evenly spaced)")
    seed: int = 0
    checkpoint: str | None = Field(None, description="default: the bundled tiny checkpoint")
    refine: str | None = Field(None, description="refinement checkpoint, 'bundled' or 'none'; default: bundled "
                                                 "with the bundled diffusion model")
    resample: str = "32beam"
    rerun: bool = True
    rerun_steps: str = Field("decimated", description="--rerun-steps: decimated (the completed scans only, every "
                                                       "4th diffusion step and the last, compact), N or all "
                                                       "(every scan and step, exact)")


#: The metrics on which the fused scene must beat the raw scan (issue 31): evaluate's table but precision and recall,
#: which F-score combines.
FUSION_TARGETS = ("cd", "jsd_3d", "jsd_bev", "iou_0.5", "iou_0.2", "iou_0.1", "fscore")


def fused_verdict(summary: dict) -> tuple[list[str], list[str]]:
    """(target metrics on which the fused scene beats the raw scan, those on which it does not) of an
    evaluation summary holding both (``summary[method][metric]``)."""
    from .report import better

    wins = [k for k in FUSION_TARGETS if better(k, summary["fused"][k], summary["scan"][k])]
    return wins, [k for k in FUSION_TARGETS if k not in wins]


@dataclass
class DemoResult:
    out: Path
    paths: dict[str, Path] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    summary: dict = field(default_factory=dict)


def run_demo(out: str | Path, cfg: DemoConfig = DemoConfig(),
             on_progress: Callable[[str, int, int], None] | None = None) -> DemoResult:
    from lidpm_data.store import open_store
    from lidpm_data.store.build_config import BuildConfig
    from lidpm_data.synth import SynthConfig, generate_world

    from . import recording
    from .build import build
    from .complete import CompleteConfig, default_checkpoint, resolve_refine, run_completion
    from .report import evaluate_store

    detail = recording.Detail.parse(cfg.rerun_steps)  # a bad value fails before any work
    out = Path(out)
    if out.exists() and not (out / "demo.json").is_file():
        if any(out.iterdir()):
            raise DataError(out, "exists and is not an earlier demo folder; choose another --out")
    for sub in ("synth", "store.zarr", "report", "resampled_hdl32e", "demo.rrd"):  # start clean, every run
        target = out / sub
        if target.is_dir():
            shutil.rmtree(target)
        elif target.exists():
            target.unlink()
    out.mkdir(parents=True, exist_ok=True)
    res = DemoResult(out)
    progress = on_progress or (lambda *_: None)
    checkpoint = cfg.checkpoint or default_checkpoint()
    refine = resolve_refine(cfg.refine, cfg.checkpoint)

    t = time.perf_counter()
    world = generate_world(out / "synth", SynthConfig(sequences=["00"], n_scans=cfg.n_scans, seed=cfg.seed),
                           progress=lambda s, k, n: progress("synth", k, n))
    res.seconds["synth"] = time.perf_counter() - t
    res.paths["dataset"] = world

    t = time.perf_counter()
    store_path = out / "store.zarr"
    done: dict[str, int] = {}

    def build_progress(stage: str, advance: int, total: int) -> None:  # the build reports increments
        done[stage] = done.get(stage, 0) + advance
        progress(f"build {stage}", done[stage], total)

    build(world, store_path, config=BuildConfig(), scheduler="auto", progress=build_progress)
    res.seconds["build"] = time.perf_counter() - t
    res.paths["store"] = store_path

    n = cfg.n_scans
    picks = sorted({round(k * (n - 1) / max(cfg.complete_scans - 1, 1)) for k in range(cfg.complete_scans)})
    rec = None
    if cfg.rerun:
        res.paths["recording"] = out / "demo.rrd"
        rec = recording.Recording(res.paths["recording"], detail)
    try:
        if rec is not None:
            t = time.perf_counter()  # a compact recording shows the build of the completed scans only
            recording.record_build(open_store(store_path), rec,
                                   None if rec.detail.full else [("00", i) for i in picks])
            res.seconds["rerun (build)"] = time.perf_counter() - t

        t = time.perf_counter()
        comp = run_completion(store_path, CompleteConfig(checkpoint=checkpoint, seed=cfg.seed, refine=refine),
                              run_name="demo", out=out, scans=set(picks), resample=[cfg.resample], rerun=rec,
                              on_progress=progress)
        res.seconds["complete + resample"] = time.perf_counter() - t
        res.seconds["per scan"] = sum(c.seconds for c in comp.completions) / len(comp.completions)
        for name, root in comp.resampled.items():
            res.paths[f"resampled {name}"] = Path(root)
    finally:
        if rec is not None:
            rec.close()

    t = time.perf_counter()
    ev = evaluate_store(store_path, "demo", ["scan", "fused", "input"], out / "report",
                        on_scan=lambda k, total: progress("evaluate", k, total))
    res.seconds["evaluate"] = time.perf_counter() - t
    res.paths["report"] = out / "report" / "report.md"
    res.summary = ev.summary()

    import json

    (out / "demo.json").write_text(json.dumps({"config": cfg.model_dump(), "seconds": res.seconds,
                                               "paths": {k: str(v) for k, v in res.paths.items()},
                                               "scans": picks}, indent=2))
    return res

