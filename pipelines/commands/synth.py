"""``lidpm-data synth``: write the synthetic SemanticKITTI world (the embedded default dataset)."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import console, parse_sequences, user_errors


def register(app: typer.Typer) -> None:
    @app.command("synth")
    @user_errors
    def synth_cmd(
        out: Path = typer.Argument(..., help="Output root; sequences go to OUT/sequences/SS."),
        sequences: str = typer.Option("00", "--sequences", "-s", help="Comma-separated sequence ids."),
        scans: int = typer.Option(20, "--scans", "-n", min=1, help="Scans per sequence."),
        sensor: str = typer.Option("hdl64e", "--sensor", help="Sensor name/alias or a .yaml/.json sensor file."),
        seed: int = typer.Option(0, "--seed", min=0, help="World and noise seed (per sequence)."),
        azimuth: int = typer.Option(None, "--azimuth", min=1,
                                    help="[Optional] columns per sweep (fewer = smaller, faster scans)."),
        sweep: bool = typer.Option(False, "--sweep", help="[Optional] scan like a real spinning lidar: each "
                                   "column measured at its own time while the car drives on (motion distortion; "
                                   "poses are those of the middle of each sweep)."),
    ) -> None:
        """Build a procedural street (labelled mesh), drive a simulated lidar through it and write a
        SemanticKITTI tree with velodyne/, labels/, poses.txt, calib.txt and the exact mesh in synth/.

        [bold green]Examples:[/]
          $ lidpm-data synth demo_out
          $ lidpm-data synth data --sequences 00,08 --scans 100 --seed 3
          $ lidpm-data synth tiny --scans 5 --azimuth 512 --sensor 32beam
          $ lidpm-data synth swept --scans 30 --sweep            # motion-distorted scans, as real drives
        """
        from pydantic import ValidationError
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        from lidpm_data.errors import DataError
        from lidpm_data.synth import SynthConfig, generate_world

        seqs = parse_sequences(sequences)
        if not seqs:
            raise DataError(None, "--sequences: name at least one sequence id (e.g. 00,08)")
        try:
            cfg = SynthConfig(sequences=seqs, n_scans=scans, sensor=sensor, seed=seed, n_azimuth=azimuth,
                              sweep=sweep)
        except ValidationError as exc:
            raise DataError(None, f"invalid synth settings: {exc.errors()[0]['msg']}") from None
        totals: dict[str, int] = {}
        with Progress(TextColumn("sequence {task.fields[seq]}"), BarColumn(), MofNCompleteColumn(),
                      TextColumn("scans"), TimeRemainingColumn(), console=console, transient=True) as bar:
            task = bar.add_task("synth", total=scans * len(seqs), seq=seqs[0])

            def step(seq: str, done: int, total: int) -> None:
                totals[seq] = done
                bar.update(task, completed=sum(totals.values()), seq=seq)

            generate_world(out, cfg, progress=step)
        root = out / "sequences"
        n_pts = sum((root / s / "velodyne" / f"{i:06d}.bin").stat().st_size // 16 for s in seqs for i in range(scans))
        console.print(f"wrote {len(seqs)} sequence(s) ({', '.join(seqs)}) x {scans} scans, "
                      f"{n_pts / (len(seqs) * scans):,.0f} points/scan, sensor {cfg.sensor}, seed {seed} "
                      f"-> {root}/SS/{{velodyne,labels,poses.txt,calib.txt,synth/}}")
