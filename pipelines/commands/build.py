"""``lidpm-data build``: static maps, per-scan crops and samples in a resumable zarr store."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import (
    console,
    format_option,
    parse_sequences,
    reader_options,
    scenes_option,
    storage_options,
    storage_options_option,
    topic_option,
    user_errors,
)


def register(app: typer.Typer) -> None:
    @app.command("build")
    @user_errors
    def build_cmd(
        paths: list[str] = typer.Argument(..., metavar="[DATASET] STORE",
                                          help="Any drive a reader takes (optional): a SemanticKITTI root, a folder "
                                               "of consecutive point-cloud files (.bin/.pcd/.ply/.npy/.pcd.bin: one "
                                               "sequence, 00), a nuScenes / KITTI-360 / Argoverse 2 / Waymo v2 root, "
                                               "a ROS bag, an Ouster pcap; then the output store; local paths or URLs "
                                               "(s3://bucket/kitti.zarr, file://...). With only STORE the embedded "
                                               "synthetic world is used (generated once into $LIDPM_CACHE or "
                                               "~/.cache/lidpm)."),
        sequences: str = typer.Option("all", "--sequences", "-s", help="Comma-separated ids, or 'all'."),
        scheduler: str = typer.Option("auto", "--scheduler",
                                      help="auto (threads; processes for crop + sample of 24+ scans) | synchronous "
                                           "| threads | processes | tcp://HOST:PORT (dask.distributed)."),
        workers: int = typer.Option(None, "--workers", "-j", min=1,
                                    help="[Optional] threads/processes (default: one per core)."),
        rerun: Path = typer.Option(None, "--rerun", help="[Optional] record the result to this .rrd file."),
        config: Path = typer.Option(None, "--config", "-c", help="[Optional] build settings (YAML); "
                                    "default: the store's, else the paper's."),
        force: str = typer.Option(None, "--force", help="[Optional] recompute this stage (raw, map, crop, sample) "
                                  "and every stage after it.", rich_help_panel="Advanced"),
        rerun_every: int = typer.Option(1, "--rerun-every", min=1, help="Record every Nth scan only (.rrd size).",
                                        rich_help_panel="Advanced"),
        skip_bad: bool = typer.Option(False, "--skip-bad", help="Record unreadable scans as bad and go on "
                                      "(default: stop with exit 2).", rich_help_panel="Advanced"),
        poses: str = typer.Option("file", "--poses", help="file: the dataset's poses (poses.txt, ego poses, ...); "
                                  "kiss-icp: estimate the poses of drives without any with KISS-ICP lidar odometry "
                                  "(recorded in the store)."),
        fmt: str = format_option(),
        scenes: str = scenes_option(),
        topic: str = topic_option(),
        storage: str = storage_options_option(),
    ) -> None:
        """Aggregate static maps, crop every scan's input and ground truth, draw the training samples
        (18K FPS scan, 180K ground truth, 1000-point ground disc) into a zarr store. Resumable: run it again
        after any interruption and only what is missing is computed; on a complete store it does nothing.
        Moving things leave the map by their labels (252-259) or, for a drive without labels, by visibility
        (points another scan saw through); scans measured over a moving sweep are deskewed first.

        [bold green]Examples:[/]
          $ lidpm-data build demo.zarr
          $ lidpm-data build ~/data/SemanticKITTI/dataset kitti.zarr --sequences 08
          $ lidpm-data build drive_pcds/ drive.zarr --poses kiss-icp        # no labels, no poses
          $ lidpm-data build ~/data/nuscenes nusc.zarr --scenes scene-0061,scene-0103
          $ lidpm-data build drive.bag bag.zarr --topic /velodyne_points --poses kiss-icp
          $ lidpm-data build ~/data/SemanticKITTI kitti.zarr --scheduler processes --workers 8
          $ lidpm-data build data kitti.zarr --scheduler tcp://10.0.0.5:8786 --rerun build.rrd
          $ lidpm-data build data kitti.zarr --config build.yaml --force crop
          $ lidpm-data build s3://bucket/SemanticKITTI s3://bucket/kitti.zarr --scheduler tcp://10.0.0.5:8786
        """
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            ProgressColumn,
            TextColumn,
            TimeElapsedColumn,
        )
        from rich.table import Table
        from rich.text import Text

        from lidpm_data.store.build_config import BuildConfig
        from pipelines import build as B

        if len(paths) > 2:
            raise typer.BadParameter("give [DATASET] STORE: at most two paths", param_hint="'[DATASET] STORE'")
        dataset, store = (paths[0], paths[1]) if len(paths) == 2 else (None, paths[0])
        seqs = parse_sequences(sequences)
        cfg = BuildConfig.from_yaml(config) if config is not None else None
        opts = storage_options(storage, config)
        forced = [B.parse_stage(s) for s in force.split(",")] if force else []

        class Rate(ProgressColumn):
            def render(self, task) -> Text:
                speed = task.finished_speed or task.speed
                return Text("" if speed is None else f"{speed:.1f} {task.fields.get('unit', '')}/s")

        with Progress(TextColumn("{task.description:<7}"), BarColumn(), MofNCompleteColumn(),
                      TextColumn("{task.fields[unit]}"), Rate(), TimeElapsedColumn(), console=console) as bar:
            if dataset is None:
                gen = {}

                def synth_step(seq: str, done: int, total: int) -> None:
                    if "t" not in gen:
                        gen["t"] = bar.add_task("synth", total=total, unit="scans")
                    bar.update(gen["t"], completed=done)

                dataset = B.synthetic_dataset(progress=synth_step)
            tasks: dict[str, int] = {}

            def step(stage: str, advance: int, total: int) -> None:
                if stage not in tasks and total == 0:
                    return  # nothing to do in this stage: no bar
                if stage not in tasks:
                    tasks[stage] = bar.add_task(stage, total=total, unit="scans")
                elif advance == 0:
                    bar.update(tasks[stage], total=total)
                bar.advance(tasks[stage], advance)

            result = B.build(dataset, store, sequences=seqs, scheduler=scheduler, workers=workers, config=cfg,
                             force=forced, skip_bad=skip_bad, progress=step, storage_options=opts, poses=poses,
                             fmt=fmt, reader_options=reader_options(scenes, topic))
            if rerun is not None:
                from lidpm_data.store import open_store
                from pipelines.recording import record_build

                st = open_store(store, storage_options=opts)
                keys = st.scan_keys("sample", result.sequences)[::rerun_every]
                rt = bar.add_task("rerun", total=len(keys), unit="scans")
                record_build(st, rerun, keys, on_scan=lambda s, i: bar.advance(rt))

        table = Table(title=f"build {store}")
        for col in ("stage", "total", "done before", "computed", "bad", "s", "rate/s", "points"):
            table.add_column(col, justify="right" if col != "stage" else "left")
        for r in result.reports:
            rate = f"{r.computed / r.seconds:.1f}" if r.computed and r.seconds > 0 else "-"
            table.add_row(r.stage, f"{r.total} {'seq' if r.unit == 'sequences' else 'scans'}", str(r.already),
                          str(r.computed), str(r.bad + r.known_bad), f"{r.seconds:.1f}", rate, f"{r.points:,}")
        console.print(table)
        if any(r.fused for r in result.reports):
            console.print("crop and sample ran as one task per scan: their seconds and rates are shared")
        for b in result.bad:
            console.print(f"[yellow]bad scan[/] {b['seq']}/{b['i']:06d} ({b['stage']}): {b['path']}: {b['problem']}")
        if result.nothing_to_do:
            console.print(f"[green]nothing to do[/]: every stage of {', '.join(result.sequences)} is complete "
                          f"in {store}")
        else:
            console.print(f"[green]wrote[/] {store} (sequences {', '.join(result.sequences)}); "
                          f"see [bold]lidpm-data info {store}[/]")
        if rerun is not None:
            console.print(f"[green]recorded[/] {rerun} (open with: rerun {rerun})")
