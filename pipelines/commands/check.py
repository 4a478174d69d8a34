"""``lidpm-data check``: validate a SemanticKITTI tree (every scan, label, pose and calib file) before a build."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import console, parse_sequences, user_errors


def register(app: typer.Typer) -> None:
    @app.command("check")
    @user_errors
    def check_cmd(
        dataset: Path = typer.Argument(..., help="SemanticKITTI root (holding sequences/ or dataset/sequences/) "
                                                 "or one sequence folder."),
        sequences: str = typer.Option("all", "--sequences", "-s", help="Comma-separated ids, or 'all'."),
    ) -> None:
        """Read every file of a SemanticKITTI tree and report counts; the first bad file exits 2.

        [bold green]Examples:[/]
          $ lidpm-data check ~/data/SemanticKITTI/dataset
          $ lidpm-data check ~/data/SemanticKITTI --sequences 08
        """
        from rich.progress import Progress
        from rich.table import Table

        from lidpm_data.errors import DataError
        from lidpm_data.formats import kitti

        seqs = kitti.select_sequences(kitti.list_sequences(dataset), parse_sequences(sequences), dataset)
        table = Table(title=f"{dataset}")
        for col in ("sequence", "scans", "points", "labels", "poses", "calib"):
            table.add_column(col)
        with Progress(console=console, transient=True) as progress:
            for s in seqs:
                seq = kitti.open_sequence(dataset, s)
                task = progress.add_task(f"sequence {s}", total=len(seq))
                n_points = 0
                for i in range(len(seq)):
                    pts, _ = seq.read(i)
                    if len(pts) == 0:
                        raise DataError(seq.scan_path(i), "empty scan (0 bytes, no points)")
                    n_points += len(pts)
                    progress.advance(task)
                table.add_row(s, str(len(seq)), f"{n_points:,}", "yes" if seq.has_labels else "no",
                              "yes" if seq.camera_poses is not None else "no",
                              "Tr" if seq.calib is not None else "none (raw poses)")
        console.print(table)
        console.print(f"[green]ok[/]: {len(seqs)} sequence(s) read without error")
