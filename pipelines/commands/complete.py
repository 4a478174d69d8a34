"""``lidpm-data complete``: scene completion of store scans or point-cloud files, optionally resimulated."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import (
    StageProgress,
    console,
    parse_mount_offset,
    parse_ray_drop,
    parse_sequences,
    ray_drop_option,
    storage_options,
    storage_options_option,
    user_errors,
    validation_line,
)

#: ``--fast``: the cheapest solver setting within 1 % of the paper's 20-step completion CD at least 2x cheaper
#: (benchmarks/bench_steps.py on the fidelity matrix's synthetic world; benchmarks/RESULTS.md, "steps and solvers")
FAST = {"solver": "dpm++2m-sde", "steps": 6, "note": "3.1x cheaper, completion CD +0.3 %"}


def register(app: typer.Typer) -> None:
    @app.command("complete")
    @user_errors
    def complete_cmd(
        input: str = typer.Argument(..., help="A build store (a local path or a URL such as s3://bucket/x.zarr), "
                                              "or a point-cloud file / folder of them (.bin, .pcd.bin, .ply, .pcd, "
                                              ".npy; lidar frame)."),
        checkpoint: Path = typer.Option(None, "--checkpoint", "-w", help="[Optional] training checkpoint, an "
                                        "imported one, or an official LiDPM/LiDiff .ckpt; default: the bundled "
                                        "tiny model of --model (trained on synthetic data only)."),
        model: str = typer.Option(None, "--model", help="[Optional] diffusion (LiDPM's sampler, the paper's "
                                  "method) or onepass (the same network called once, trained on Chamfer "
                                  "distance: one network call a scan); default: the --checkpoint's kind, else "
                                  "diffusion (onepass with --resample on a store, unless --steps, --solver, --fast "
                                  "or --sampler ddpm is given)."),
        refine: str = typer.Option(None, "--refine", help="[Optional] refinement network (LiDiff's 6x upsampling): "
                                   "a checkpoint, 'bundled' or 'none'; default: bundled with a bundled "
                                   "model, none with --checkpoint."),
        out: Path = typer.Option(None, "--out", "-o", help="Output folder (needed for file inputs; for a store, "
                                 "where resampled trees go)."),
        run: str = typer.Option("lidpm", "--run", help="Store input: name of the completion run; a rerun skips "
                                "the scans it finished (same settings)."),
        force: bool = typer.Option(False, "--force", help="Store input: recompute the selected scans even when "
                                   "the run finished them, or was made with other settings."),
        sequences: str = typer.Option("all", "--sequences", "-s", help="Store input: sequence ids or 'all'."),
        scans: str = typer.Option(None, "--scans", "-n", help="[Optional] scan indices, e.g. 0,5,10-20."),
        sampler: str = typer.Option("dpm-solver", "--sampler", help="dpm-solver (20 steps) or ddpm (t0 steps)."),
        steps: int = typer.Option(None, "--steps", "-T", help="DPM-Solver steps (default: 20; LiDiff weights: 50)."),
        solver: str = typer.Option(None, "--solver", help="Multistep solver of --sampler dpm-solver: "
                                   "dpm++2m-sde (the paper's; default), dpm++2m, dpm++3m-sde, dpm++3m or unipc."),
        fast: bool = typer.Option(False, "--fast", help=f"The fast preset: {FAST['solver']} in {FAST['steps']} "
                                  f"steps instead of 20 ({FAST['note']}; benchmarks/RESULTS.md)."),
        cond_points: int = typer.Option(None, "--cond-points", help="[Optional] condition points per scan "
                                        "(default: the checkpoint's, 18000 for the official models)."),
        t0: int = typer.Option(None, "--t0", help="Start step of --model diffusion (the scan is noised to t0 - 1; "
                               "default 300)."),
        guidance: float = typer.Option(None, "--guidance", "-g", help="Classifier-free guidance γ of --model "
                                       "diffusion (0 = none; default 6)."),
        seed: int = typer.Option(0, "--seed"),
        batch_size: int = typer.Option(1, "--batch-size", "-b", help="Scans per network forward."),
        device: str = typer.Option("cpu", "--device", help="cpu, cuda or cuda:N."),
        scheduler: str = typer.Option("auto", "--scheduler", help="auto (CPU: one single-threaded process per "
                                      "core; GPU: synchronous), synchronous, threads, processes or "
                                      "tcp://HOST:PORT (dask) to spread scan batches over workers."),
        workers: int = typer.Option(None, "--workers", help="[Optional] dask workers."),
        resample: str = typer.Option(None, "--resample", help="[Optional] resimulate each completion with these "
                                     "sensors, e.g. 32beam or hdl32e,vlp16 (see `lidpm-data sensors`)."),
        resample_method: str = typer.Option("zbuffer", "--resample-method", help="zbuffer or raycast."),
        ray_drop: str = ray_drop_option(),
        source: str = typer.Option("auto", "--source", help="What --resample resimulates: scene (a store's scan "
                                   "plus the drive's map around it plus the completed points where no scan saw "
                                   "anything; the default for stores), fused (the whole scan plus the completed "
                                   "points where the scan saw nothing; the default for files), completion (the "
                                   "model's output alone) or scan (the raw scan)."),
        mount_offset: str = typer.Option(None, "--mount-offset", help="[Optional] X,Y,Z of the resimulated "
                                         "sensor in the scan's frame (m), e.g. 0,0,0.5 (default: the scan's "
                                         "sensor origin)."),
        rerun: Path = typer.Option(None, "--rerun", help="[Optional] record input, start cloud, diffusion "
                                   "steps, completion, fused scene and resampled scans to this .rrd file."),
        rerun_steps: str = typer.Option("decimated", "--rerun-steps", help="With --rerun: decimated (every 4th "
                                        "diffusion step and the last, positions on a 1/128 m grid, each cloud "
                                        "once), N (every N-th step) or all (every step, exact positions, every "
                                        "entity)."),
        keep: str = typer.Option("confident", "--keep", help="Completed points the fused scene and the scene "
                                 "take: confident (within 0.14 m of an observed point, or with a point of "
                                 "another sample within 0.03 m; docs/completion-and-resimulation.md) or all."),
        samples: int = typer.Option(2, "--samples", help="With --keep confident: completions per scan (seeds "
                                    "--seed, --seed + 1, ...) whose agreement the rule tests; 1 = the surface "
                                    "test alone (half the time)."),
        storage: str = storage_options_option(),
    ) -> None:
        """Complete lidar scans with LiDPM (DPM-Solver++ from t0 = 300, CFG γ = 6) and resimulate other sensors.

        LiDiff weights run LiDiff's pipeline: no ground disc, 50 DPM-Solver++ steps from t = 999, γ = 6.
        --model onepass completes with the one-pass completer (the start cloud noised once to t = 299, one
        network call, no guidance); the run records which model made it.

        [bold green]Examples:[/]
          $ lidpm-data complete kitti.zarr --sequences 08 --scans 0-9 --run lidpm
          $ lidpm-data complete scan.bin --out completed/ --resample 32beam
          $ lidpm-data complete scan.bin --out moved/ --resample 64beam --mount-offset 1.5,0,0
          $ lidpm-data complete scans/ --out out/ --checkpoint run/last.pt --sampler ddpm --device cuda
          $ lidpm-data complete scan.bin --out out/ --checkpoint lidpm.pt  # imported official weights
          $ lidpm-data complete kitti.zarr --run unrefined --refine none
          $ lidpm-data complete kitti.zarr --run onepass --model onepass
          $ lidpm-data complete kitti.zarr --run lidpm --scans 0-99 --force   # recompute finished scans
          $ lidpm-data complete kitti.zarr --scans 0-2 --rerun c.rrd --rerun-steps all   # every step, exact
          $ lidpm-data complete s3://bucket/kitti.zarr --run lidpm --scheduler tcp://10.0.0.5:8786
        """
        from lidpm_data.drive.confidence import ConfidenceConfig
        from lidpm_data.errors import DataError

        from ..complete import (
            CompleteConfig,
            default_model_checkpoint,
            parse_scan_selection,
            resolve_refine,
            run_completion,
        )

        if model not in (None, "diffusion", "onepass"):
            raise DataError(None, f"--model {model!r}: use diffusion or onepass")
        if model == "onepass" and (steps is not None or solver is not None or fast or sampler != "dpm-solver"
                                   or guidance is not None or t0 is not None):
            raise DataError(None, "--model onepass makes one unguided network call: --steps, --solver, --fast, "
                                  "--sampler, --guidance and --t0 are options of --model diffusion")
        if sampler not in ("dpm-solver", "ddpm"):
            raise DataError(None, f"--sampler {sampler!r}: use dpm-solver or ddpm")
        if fast:
            if steps is not None or solver is not None or sampler != "dpm-solver":
                raise DataError(None, "--fast sets the solver and its steps: give --fast or --steps/--solver/--sampler")
            solver, steps = FAST["solver"], FAST["steps"]
        if resample_method not in ("zbuffer", "raycast"):
            raise DataError(None, f"--resample-method {resample_method!r}: use zbuffer or raycast")
        if source not in ("auto", "scene", "fused", "completion", "scan"):
            raise DataError(None, f"--source {source!r}: use scene, fused, completion or scan")
        if keep not in ("confident", "all"):
            raise DataError(None, f"--keep {keep!r}: use confident or all")
        if device.startswith("cuda"):
            import torch

            if not torch.cuda.is_available():
                raise DataError(None, f"--device {device}: CUDA is not available on this machine")
        sampling = (steps is not None or solver is not None or fast or sampler != "dpm-solver"  # diffusion's options
                    or guidance is not None or t0 is not None)
        if checkpoint is None and model is None:  # the bundled model of the command's default
            from ..complete import RESAMPLE_DEFAULT_MODEL
            from ..resampling import is_store

            on_store = bool(resample) and not sampling and is_store(input, storage_options(storage))
            model = RESAMPLE_DEFAULT_MODEL if on_store else "diffusion"
        ckpt = str(checkpoint) if checkpoint is not None else default_model_checkpoint(model)
        refine_ckpt = resolve_refine(refine, None if checkpoint is None else ckpt)
        try:
            cfg = CompleteConfig(checkpoint=ckpt, model=model, sampler=sampler, solver=solver or "dpm++2m-sde",
                                 steps=steps, t0=300 if t0 is None else t0,
                                 guidance=6.0 if guidance is None else guidance, seed=seed, batch_size=batch_size,
                                 device=device, n_cond=cond_points,
                                 refine=refine_ckpt, source=source, mount_offset=parse_mount_offset(mount_offset),
                                 ray_drop=parse_ray_drop(ray_drop),
                                 confidence=ConfidenceConfig(keep=keep, samples=samples))
        except ValueError as exc:  # pydantic's ValidationError: its first problem, in one line
            raise DataError(None, validation_line(exc) if hasattr(exc, "errors") else f"bad option: {exc}") from None
        sensors = [s.strip() for s in resample.split(",") if s.strip()] if resample else []
        from ..recording import Detail, Recording

        recording = Recording(rerun, Detail.parse(rerun_steps)) if rerun is not None else None
        try:
            with StageProgress() as on_progress:
                result = run_completion(input, cfg, run_name=run, out=out, sequences=parse_sequences(sequences),
                                        scans=parse_scan_selection(scans), scheduler=scheduler, workers=workers,
                                        resample=sensors, resample_method=resample_method, rerun=recording,
                                        on_progress=on_progress, storage_options=storage_options(storage),
                                        force=force)
        finally:
            if recording is not None:
                recording.close()  # opened only once the completion logs to it
        n = len(result.completions)
        per_scan = sum(c.seconds for c in result.completions) / max(n, 1)
        n_steps = result.config["steps"] if cfg.sampler == "dpm-solver" else cfg.t0
        refined = "" if cfg.refine is None else (
            f", refined 6x ({sum(c.refine_seconds for c in result.completions) / max(n, 1):.1f} s/scan)")
        skipped = f", skipped {len(result.skipped)} the run had finished" if result.skipped else ""
        how = ("one-pass completer, 1 network call" if result.config["model"] == "onepass" else
               f"{cfg.solver if cfg.sampler == 'dpm-solver' else 'ddpm'}, {n_steps} steps, γ={cfg.guidance}")
        console.print(f"completed {n} scan(s){skipped}, {per_scan:.1f} s/scan, {result.seconds:.1f} s in all "
                      f"({how}{refined})")
        for f in result.fused:
            if f["azimuth_coverage"] < cfg.min_azimuth_coverage:
                console.print(f"[yellow]note[/]: {f['name']} covers {100 * f['azimuth_coverage']:.0f} % of the "
                              "azimuth; its completion is kept only inside the sectors it observed")
        if result.fused:
            added = sum(f["added"] for f in result.fused) / len(result.fused)
            kept = sum(f["observed"] for f in result.fused) / len(result.fused)
            console.print(f"fused scenes: {kept:,.0f} observed + {added:,.0f} completed points per scan "
                          "(completed points near observed ones or in observed free space dropped)")
            share = sum(f["kept_share"] for f in result.fused) / len(result.fused)
            rule = (f"confident ({cfg.confidence.samples} sample(s))" if cfg.confidence.keep == "confident"
                    else "all")
            console.print(f"kept {100 * share:.1f} % of the completed points in unobserved space (--keep {rule}; "
                          "per scan: kept_share in the fused records)")
        where = (f"store run '{run}' in {result.config.get('input')} (fused scenes: fused/{run})"
                 if result.config.get("run")
                 else f"{out}/ply, {out}/velodyne, {out}/fused")
        if cfg.refine is not None:
            where += " (refined; the diffusion output: " + (
                "stage 'diffusion' of the run)" if result.config.get("run") else f"{out}/diffusion)")
        console.print(f"-> {where}")
        for name, root in result.resampled.items():
            console.print(f"-> resampled {name}: {root}")
        if rerun is not None:
            console.print(f"-> recording {rerun}")
