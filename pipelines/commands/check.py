"""``lidpm-data check``: read every scan of a drive through its reader and report what the reader found."""

from __future__ import annotations

import typer

from ._common import (
    console,
    format_option,
    metadata_option,
    parse_sequences,
    reader_options,
    scenes_option,
    storage_options,
    storage_options_option,
    topic_option,
    user_errors,
)


def register(app: typer.Typer) -> None:
    @app.command("check")
    @user_errors
    def check_cmd(
        dataset: str = typer.Argument(..., help="Any drive a reader takes: a SemanticKITTI root or sequence folder, "
                                                "a folder of clouds, a nuScenes / KITTI-360 / Argoverse 2 / Waymo "
                                                "root, a bag, an Ouster pcap (local path or URL)."),
        sequences: str = typer.Option("all", "--sequences", "-s", help="Comma-separated ids, or 'all'."),
        fmt: str = format_option(),
        scenes: str = scenes_option(),
        topic: str = topic_option(),
        metadata: str = metadata_option(),
        storage: str = storage_options_option(),
    ) -> None:
        """Read every scan (and label, pose, calibration) of a dataset through its reader; report the drives,
        their scans and points, where the poses come from, per-point times, rings, labels and the sensor. The
        first bad file exits 2.

        [bold green]Examples:[/]
          $ lidpm-data check ~/data/SemanticKITTI/dataset
          $ lidpm-data check ~/data/SemanticKITTI --sequences 08
          $ lidpm-data check ~/data/nuscenes --scenes scene-0061
          $ lidpm-data check ~/data/av2/sensor/val/LOG_ID
          $ lidpm-data check drive.bag --topic /velodyne_points
          $ lidpm-data check recording.pcap --metadata sensor.json
        """
        from rich.progress import Progress
        from rich.table import Table

        from lidpm_data.readers import open_dataset
        from lidpm_data.store import kept_rings
        from lidpm_data.store.stage_records import ring_summary

        ds = open_dataset(dataset, fmt, parse_sequences(sequences), storage_options(storage),
                          **reader_options(scenes, topic, metadata))
        table = Table(title=f"{dataset} ({ds.reader})")
        for col in ("sequence", "drive", "scans", "points", "poses", "time", "rings", "labels", "sensor"):
            table.add_column(col)
        notes: list[str] = []
        with Progress(console=console, transient=True) as progress:
            for s in ds.sequences:
                drive = ds.open(s)
                info = drive.info
                task = progress.add_task(f"sequence {s}", total=len(drive))
                n_points, rings = 0, []
                for i in range(len(drive)):
                    scan = drive.read_nonempty(i)
                    n_points += len(scan)
                    rings.append(kept_rings(scan.xyz, scan.ring, scan.lidar)[1])  # as the build keeps them
                    progress.advance(task)
                notes += [f"{s}: {n}" for n in info.notes] + [f"{s}: {ring_line(ring_summary(rings))}"]
                sensor = info.sensor or "-"
                if info.lidars:
                    sensor += f" ({len(info.lidars)} lidars: {', '.join(info.lidars)})"
                table.add_row(s, info.name, str(len(drive)), f"{n_points:,}", info.pose_source, info.time_source,
                              info.ring_source, info.label_source, sensor)
        console.print(table)
        for n in notes:
            console.print(n, markup=False, highlight=False)
        console.print(f"[green]ok[/]: {len(ds.sequences)} sequence(s) read without error")


def ring_line(r: dict) -> str:
    """One line on a drive's rings (:func:`lidpm_data.store.stage_records.ring_summary`): rows, source, confidence."""
    if not r["ring_rows"]:
        return "no ring structure found (range images use a fixed angular grid)"
    share = "-" if r["ring_assigned_min"] is None else f"{100 * r['ring_assigned_min']:.1f} %"
    res = "-" if r["ring_residual_deg"] is None else f"{r['ring_residual_deg']:.3f} deg"
    return f"rings {r['ring_rows']} rows ({r['ring_source']}), points assigned a ring >= {share}, median cone " \
           f"residual {res}"
