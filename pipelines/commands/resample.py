"""``lidpm-data resample``: re-simulate clouds or a SemanticKITTI tree with another lidar's beam pattern."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import (
    console,
    format_option,
    parse_mount_offset,
    parse_ray_drop,
    parse_sequences,
    reader_options,
    scenes_option,
    storage_options,
    storage_options_option,
    topic_option,
    user_errors,
)


def register(app: typer.Typer) -> None:
    @app.command("resample")
    @user_errors
    def resample_cmd(
        input: str = typer.Argument(..., help="A point-cloud file (.bin/.pcd.bin/.ply/.pcd/.npy), a folder of "
                                              "them, a SemanticKITTI root / sequence folder, or a build store "
                                              "(with --stage; a local path or a URL such as s3://bucket/x.zarr)."),
        sensor: str = typer.Option(..., "--sensor", help="Target sensor: a name or alias from `lidpm-data sensors` "
                                                         "or a .yaml/.json sensor file."),
        out: Path = typer.Option(None, "--out", "-o", help="Output root; scans go to OUT/sequences/SS/velodyne. "
                                 "Without it, a build store input is resampled into the store (resampled/NAME)."),
        name: str = typer.Option(None, "--name", help="[Optional] store output: the set's name "
                                 "(default SENSOR_STAGE, e.g. hdl32e_run-lidpm)."),
        method: str = typer.Option("zbuffer", "--method", help="zbuffer (range-image splatting, fast) or raycast "
                                                               "(mesh the points, cast the rays)."),
        surfel_radius: float = typer.Option(0.05, "--surfel-radius", min=0.0,
                                            help="zbuffer: radius (m) of the disk each point covers; 0 = plain "
                                                 "projection."),
        surface: str = typer.Option("interpolate", "--surface", help="zbuffer: a cell's range interpolated at the "
                                    "ray between the front surface's points nearest to it (interpolate) or the "
                                    "nearest point's own (nearest: short on grazing ground)."),
        ray_drop: str = typer.Option(None, "--ray-drop",
                                     help="[Optional] probability that a ray returns nothing, 'measured': the "
                                          "target sensor's measured ray drop by ring, range and incidence (its "
                                          "ray_drop; the default when it has one, else none), or 'none'."),
        seed: int = typer.Option(0, "--seed", help="Seed of the ray drop (combined with sequence and scan index)."),
        mount_offset: str = typer.Option(None, "--mount-offset",
                                         help="[Optional] X,Y,Z of the new sensor in the source sensor frame (m); "
                                              "default: the sensor's mount_offset (0,0,0 = the source origin)."),
        sequences: str = typer.Option("all", "--sequences", "-s", help="SemanticKITTI or store input: "
                                                                        "comma-separated ids, or 'all'."),
        stage: str = typer.Option(None, "--stage", help="Store input: raw (ingested scans), gt (ground-truth "
                                                        "crops), scene (each scan plus the drive's map around it: "
                                                        "no model) or run:NAME (a completion run)."),
        source: str = typer.Option(None, "--source", help="With --stage run:NAME: scene (default: the scan, the "
                                   "drive's map and the completed points where no scan saw anything), fused (the "
                                   "raw scan plus the completed points where it saw nothing), completion or scan."),
        mesh: str = typer.Option("ball_pivoting", "--mesh", rich_help_panel="Raycast options",
                                 help="Surface reconstruction: ball_pivoting or poisson (fills holes; better "
                                      "for sparse raw scans)."),
        voxel_size: float = typer.Option(0.2, "--voxel-size", min=0.01, rich_help_panel="Raycast options",
                                         help="Voxel downsampling before meshing (m)."),
        max_hit_distance: float = typer.Option(0.3, "--max-hit-distance", min=0.01, rich_help_panel="Raycast options",
                                               help="Drop hits further than this (+1 cm per metre of range) from "
                                                    "every input point (m)."),
        workers: int = typer.Option(None, "--workers", "-j", min=1, help="[Optional] processes resimulating the "
                                    "scans (default: one per core for 16 scans or more, else 1)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing OUT/sequences/SS folders (or "
                                       "the store's set of that name; a rerun with the same settings into the "
                                       "store resumes the set without it)."),
        fmt: str = format_option(),
        scenes: str = scenes_option(),
        topic: str = topic_option(),
        storage: str = storage_options_option(),
    ) -> None:
        """Re-simulate point clouds as another lidar would see them and write a SemanticKITTI tree
        (velodyne/*.bin with x, y, z, intensity; labels/*.label when the input has labels; poses when it has
        poses). The new sensor sits at the source's sensor origin unless --mount-offset moves it; points are
        written in the new sensor's frame, one per (beam, azimuth) cell, exactly on the beam's elevation.

        [bold green]Examples:[/]
          $ lidpm-data resample scan.ply --sensor 32beam --out resampled
          $ lidpm-data resample ~/data/SemanticKITTI --sequences 08 --sensor kitti64-32 --out kitti32
          $ lidpm-data resample ~/data/nuscenes --scenes scene-0061 --sensor 64beam --out nusc64
          $ lidpm-data resample completed/ --sensor vlp16 --method raycast --out vlp16
          $ lidpm-data resample store.zarr --stage scene --sensor 32beam --out scene32      # no model
          $ lidpm-data resample store.zarr --stage run:lidpm --sensor 32beam --out completed32
          $ lidpm-data resample store.zarr --stage run:lidpm --source completion --sensor 32beam --out c32
          $ lidpm-data resample store.zarr --stage gt --sequences 08 --sensor 16beam --out gt16
          $ lidpm-data resample store.zarr --stage run:lidpm --sensor 32beam        # into store.zarr/resampled/
          $ lidpm-data resample scan.bin --sensor my_lidar.yaml --mount-offset 0,0,0.3 --ray-drop 0.1 --out o
        """
        from pydantic import ValidationError
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
        from rich.table import Table

        from lidpm_data.errors import DataError
        from lidpm_data.sensors import get_sensor
        from lidpm_data.sensors.resample import ResampleConfig, resolve_ray_drop
        from pipelines.resampling import (
            default_store_name,
            is_store,
            plan_inputs,
            resample_to_kitti,
            resample_to_store,
        )

        target = get_sensor(sensor)
        drop = resolve_ray_drop(target, parse_ray_drop(ray_drop))
        try:
            cfg = ResampleConfig(method=method, surfel_radius=surfel_radius, surface=surface, ray_drop=drop,
                                 seed=seed,
                                 mount_offset=parse_mount_offset(mount_offset), mesh=mesh, voxel_size=voxel_size,
                                 max_hit_distance=max_hit_distance)
        except ValidationError as exc:
            err = exc.errors()[0]
            where = "--" + str(err["loc"][0]).replace("_", "-") if err.get("loc") else "options"
            raise DataError(None, f"{where}: {err['msg']}") from None
        opts = storage_options(storage)
        plans = plan_inputs(input, parse_sequences(sequences), stage, source, storage_options=opts, fmt=fmt,
                            reader_options=reader_options(scenes, topic))
        into_store = out is None
        if into_store and not is_store(input, opts):
            raise DataError(input, "--out is needed (only a build store input can be resampled into itself)")
        if name is not None and not into_store:
            raise DataError(None, "--name names a set inside the store input; drop --out to write there")
        set_name = (name or default_store_name(target, stage, source)) if into_store else None
        total = sum(len(p.scans) for p in plans)
        with Progress(TextColumn("sequence {task.fields[seq]}"), BarColumn(), MofNCompleteColumn(),
                      TextColumn("scans"), TimeRemainingColumn(), console=console, transient=True) as bar:
            task = bar.add_task("resample", total=total, seq=plans[0].sequence if plans else "-")

            def step(seq: str, done: int, _total: int) -> None:
                bar.update(task, completed=done, seq=seq)

            if into_store:
                what = stage if source is None else f"{stage} ({source})"
                summary = resample_to_store(input, plans, set_name, target, cfg, what, progress=step,
                                            overwrite=overwrite, storage_options=opts, workers=workers)
            else:
                summary = resample_to_kitti(input, plans, out, target, cfg, progress=step, overwrite=overwrite,
                                            workers=workers)
        from lidpm_data.storage import display_url

        where = f"{display_url(input)}:resampled/{set_name}" if into_store else str(out)
        table = Table(title=f"{where} ({target.name}, {cfg.method})")
        for col in ("sequence", "scans", "points", "points/scan", "rings hit", "labels"):
            table.add_column(col)
        for seq, info in summary.sequences.items():
            per = info["points"] / max(info["scans"], 1)
            hit = sum(1 for c in info["rings"] if c > 0)
            table.add_row(seq, str(info["scans"]), f"{info['points']:,}", f"{per:,.0f}", f"{hit}/{target.n_beams}",
                          "yes" if info["labels"] else "no")
        console.print(table)
        rate = summary.n_scans / summary.seconds if summary.seconds > 0 else float("inf")
        kept = f", {summary.kept} kept from an earlier run" if summary.kept else ""
        console.print(f"[green]ok[/]: {summary.n_scans} scan(s){kept} in {summary.seconds:.1f} s ({rate:.1f} scans/s)")
