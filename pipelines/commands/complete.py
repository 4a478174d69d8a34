"""``lidpm-data complete``: scene completion of store scans or point-cloud files, optionally resimulated."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import StageProgress, console, parse_sequences, storage_options, storage_options_option, user_errors


def register(app: typer.Typer) -> None:
    @app.command("complete")
    @user_errors
    def complete_cmd(
        input: str = typer.Argument(..., help="A build store (a local path or a URL such as s3://bucket/x.zarr), "
                                              "or a point-cloud file / folder of them (.bin, .pcd.bin, .ply, .pcd, "
                                              ".npy; lidar frame)."),
        checkpoint: Path = typer.Option(None, "--checkpoint", "-w", help="[Optional] training checkpoint; "
                                        "default: the bundled tiny model (trained on synthetic data only)."),
        out: Path = typer.Option(None, "--out", "-o", help="Output folder (needed for file inputs; for a store, "
                                 "where resampled trees go)."),
        run: str = typer.Option("lidpm", "--run", help="Store input: name of the completion run."),
        sequences: str = typer.Option("all", "--sequences", "-s", help="Store input: sequence ids or 'all'."),
        scans: str = typer.Option(None, "--scans", "-n", help="[Optional] scan indices, e.g. 0,5,10-20."),
        sampler: str = typer.Option("dpm-solver", "--sampler", help="dpm-solver (20 steps) or ddpm (t0 steps)."),
        steps: int = typer.Option(20, "--steps", "-T", help="DPM-Solver steps."),
        t0: int = typer.Option(300, "--t0", help="Start step (the scan is noised to t0 - 1)."),
        guidance: float = typer.Option(6.0, "--guidance", "-g", help="Classifier-free guidance γ (0 = none)."),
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
        rerun: Path = typer.Option(None, "--rerun", help="[Optional] record input, start cloud, every diffusion "
                                   "step, completion and resampled scans to this .rrd file."),
        storage: str = storage_options_option(),
    ) -> None:
        """Complete lidar scans with LiDPM (DPM-Solver++ from t0 = 300, CFG γ = 6) and resimulate other sensors.

        [bold green]Examples:[/]
          $ lidpm-data complete kitti.zarr --sequences 08 --scans 0-9 --run lidpm
          $ lidpm-data complete scan.bin --out completed/ --resample 32beam
          $ lidpm-data complete scans/ --out out/ --checkpoint run/last.pt --sampler ddpm --device cuda
          $ lidpm-data complete s3://bucket/kitti.zarr --run lidpm --scheduler tcp://10.0.0.5:8786
        """
        from lidpm_data.errors import DataError

        from ..complete import CompleteConfig, default_checkpoint, parse_scan_selection, run_completion

        if sampler not in ("dpm-solver", "ddpm"):
            raise DataError(None, f"--sampler {sampler!r}: use dpm-solver or ddpm")
        if resample_method not in ("zbuffer", "raycast"):
            raise DataError(None, f"--resample-method {resample_method!r}: use zbuffer or raycast")
        if device.startswith("cuda"):
            import torch

            if not torch.cuda.is_available():
                raise DataError(None, f"--device {device}: CUDA is not available on this machine")
        ckpt = str(checkpoint) if checkpoint is not None else default_checkpoint()
        try:
            cfg = CompleteConfig(checkpoint=ckpt, sampler=sampler, steps=steps, t0=t0, guidance=guidance, seed=seed,
                                 batch_size=batch_size, device=device)
        except ValueError as exc:
            raise DataError(None, f"bad option: {exc}") from None
        sensors = [s.strip() for s in resample.split(",") if s.strip()] if resample else []
        with StageProgress() as on_progress:
            result = run_completion(input, cfg, run_name=run, out=out, sequences=parse_sequences(sequences),
                                    scans=parse_scan_selection(scans), scheduler=scheduler, workers=workers,
                                    resample=sensors, resample_method=resample_method, rerun=rerun,
                                    on_progress=on_progress, storage_options=storage_options(storage))
        n = len(result.completions)
        per_scan = sum(c.seconds for c in result.completions) / max(n, 1)
        n_steps = cfg.steps if cfg.sampler == "dpm-solver" else cfg.t0
        console.print(f"completed {n} scan(s), {per_scan:.1f} s/scan, {result.seconds:.1f} s in all "
                      f"({cfg.sampler}, {n_steps} steps, γ={cfg.guidance})")
        where = (f"store run '{run}' in {result.config.get('input')}" if result.config.get("run")
                 else f"{out}/ply, {out}/velodyne")
        console.print(f"-> {where}")
        for name, root in result.resampled.items():
            console.print(f"-> resampled {name}: {root}")
        if rerun is not None:
            console.print(f"-> recording {rerun}")
