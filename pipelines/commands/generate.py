"""``lidpm-data generate``: unconditional scene generation (LiDPM, γ = 0) from a street layout, as datasets."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import StageProgress, console, parse_ray_drop, ray_drop_option, user_errors, validation_line


def register(app: typer.Typer) -> None:
    @app.command("generate")
    @user_errors
    def generate_cmd(
        layout: str = typer.Option(..., "--layout", "-l", help="straight (along +x), crossing (a four-way junction "
                                   "at the origin), turn (a left turn ahead: the road continues toward +y), or a "
                                   "polyline file of the road centre line(s): one 'x y' vertex per line in metres, "
                                   "sensor frame, a blank line between roads, '#' comments."),
        scenes: int = typer.Option(1, "--scenes", "-n", min=1, help="Scenes to generate."),
        out: Path = typer.Option(..., "--out", "-o", help="Output folder (new, empty, or an earlier generate "
                                 "output)."),
        first: int = typer.Option(0, "--first", min=0, help="Index of the first scene (scene k is the same in "
                                  "every run: shard a big job with --first)."),
        seed: int = typer.Option(0, "--seed", min=0),
        checkpoint: Path = typer.Option(None, "--checkpoint", "-w", help="[Optional] a LiDPM diffusion checkpoint; "
                                        "default: the bundled tiny model (trained on the synthetic world only)."),
        refine: str = typer.Option(None, "--refine", help="[Optional] refinement network: a checkpoint, 'bundled' "
                                   "or 'none'; default: bundled with the bundled model, none with --checkpoint."),
        t0: int = typer.Option(300, "--t0", help="Start step: the layout cloud is noised to t0 - 1 (1000: from pure "
                               "noise, for a model trained on every step)."),
        steps: int = typer.Option(None, "--steps", "-T", help="DPM-Solver steps (default 20)."),
        sampler: str = typer.Option("dpm-solver", "--sampler", help="dpm-solver or ddpm (t0 steps)."),
        points: int = typer.Option(None, "--points", help="[Optional] start points (default: the model's budget, "
                                   "20000 for the tiny model; FPS of the layout to points/10, repeated 10x)."),
        road_width: float = typer.Option(7.0, "--road-width", help="Road width (m); parking, sidewalks and façades "
                                         "follow it."),
        no_cars: bool = typer.Option(False, "--no-cars", help="No parked cars."),
        no_poles: bool = typer.Option(False, "--no-poles", help="No street-light poles."),
        resample: str = typer.Option(None, "--resample", help="[Optional] resimulate every scene with these "
                                     "sensors into OUT/resampled_SENSOR, e.g. hdl64e or 32beam,vlp16."),
        resample_method: str = typer.Option("zbuffer", "--resample-method", help="zbuffer or raycast."),
        ray_drop: str = ray_drop_option(),
        rerun: Path = typer.Option(None, "--rerun", help="[Optional] record start clouds, diffusion steps, scenes "
                                   "and resampled scans to this .rrd file."),
        device: str = typer.Option("cpu", "--device", help="cpu, cuda or cuda:N."),
        scheduler: str = typer.Option("auto", "--scheduler", help="auto (CPU: one single-threaded process per "
                                      "core), synchronous, threads, processes or tcp://HOST:PORT."),
        workers: int = typer.Option(None, "--workers", help="[Optional] dask workers."),
    ) -> None:
        """Generate street scenes from a layout with LiDPM's unconditional branch (γ = 0; DPM-Solver++ from
        t0 = 300), refine them, and write one .ply per scene and a KITTI tree (identity poses).

        [bold green]Examples:[/]
          $ lidpm-data generate --layout straight --scenes 4 --out gen_straight
          $ lidpm-data generate --layout turn --scenes 2 --out gen_turn --resample hdl64e --rerun gen_turn.rrd
          $ lidpm-data generate --layout road.txt --scenes 8 --first 8 --out gen_file --seed 3
        """
        from lidpm_data.errors import DataError
        from lidpm_data.synth.layouts import LayoutConfig

        from ..complete import default_checkpoint, resolve_refine
        from ..generate import GenerateConfig, run_generation

        if device.startswith("cuda"):
            import torch

            if not torch.cuda.is_available():
                raise DataError(None, f"--device {device}: CUDA is not available on this machine")
        ckpt = str(checkpoint) if checkpoint is not None else default_checkpoint()
        refine_ckpt = resolve_refine(refine, None if checkpoint is None else ckpt)
        sensors = [s.strip() for s in resample.split(",") if s.strip()] if resample else []
        try:
            params = LayoutConfig(road_width=road_width, cars=not no_cars, poles=not no_poles)
            cfg = GenerateConfig(layout=layout, scenes=scenes, first=first, seed=seed, checkpoint=ckpt,
                                 refine=refine_ckpt, t0=t0, steps=steps, sampler=sampler, points=points,
                                 device=device, resample=sensors, resample_method=resample_method, params=params,
                                 ray_drop=parse_ray_drop(ray_drop))
        except ValueError as exc:  # pydantic's ValidationError: its first problem, in one line
            raise DataError(None, validation_line(exc) if hasattr(exc, "errors") else f"bad option: {exc}") from None
        with StageProgress() as on_progress:
            result = run_generation(cfg, out, scheduler=scheduler, workers=workers, rerun=rerun,
                                    on_progress=on_progress)
        n = len(result.scenes)
        per = sum(s.seconds for s in result.scenes) / max(n, 1)
        c = result.config
        refined = "" if c["refine"] is None else ", refined 6x"
        console.print(f"generated {n} scene(s) from layout {layout}, {per:.1f} s/scene, {result.seconds:.1f} s in "
                      f"all ({c['sampler']}, {c['steps']} steps from t0 = {c['t0']}, γ = 0, {c['points']} start "
                      f"points{refined})")
        console.print(f"-> {out}/ply, {out}/sequences/00 (KITTI tree), {out}/start, {out}/generate.json")
        for name, root in result.resampled.items():
            console.print(f"-> resampled {name}: {root}")
        if rerun is not None:
            console.print(f"-> recording {rerun}")
