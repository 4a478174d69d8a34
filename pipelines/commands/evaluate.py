"""``lidpm-data evaluate``: LiDiff's completion metrics for two point clouds, or a report for a run in a store."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ._common import console, storage_options, storage_options_option, user_errors


def _read_points(path: Path, max_range: float | None):
    from lidpm_data.errors import DataError
    from lidpm_data.formats.pointio import read_cloud
    from lidpm_data.metrics import crop_prediction

    xyz = read_cloud(path).xyz
    if max_range is not None:
        xyz = crop_prediction(xyz, max_range)
    if len(xyz) == 0:
        where = f" within {max_range:g} m" if max_range is not None else ""
        raise DataError(path, f"no points{where}; the metrics need a non-empty cloud")
    return xyz


def _evaluate_files(pred: Path, gt: Path, max_range: float | None, as_json: bool) -> None:
    from rich.table import Table

    from lidpm_data.errors import DataError
    from lidpm_data.metrics import evaluate_pair
    from pipelines.report import format_value, jsonable, metric_unit

    for path in (pred, gt):
        if path.is_dir():
            from pipelines.resampling import is_store

            what = ("is a build store: score one of its runs with `lidpm-data evaluate STORE --run NAME`"
                    if is_store(path) else "is a folder; file mode compares two point-cloud files")
            raise DataError(path, what)
    p, g = _read_points(pred, max_range), _read_points(gt, max_range)
    result = evaluate_pair(p, g)
    if as_json:
        typer.echo(json.dumps(jsonable(result), allow_nan=False))
        return
    table = Table(title=f"{pred.name} vs {gt.name}  ({len(p):,} vs {len(g):,} points)")
    for col in ("metric", "value", "unit"):
        table.add_column(col)
    for k, v in result.items():
        table.add_row(k, format_value(k, v), metric_unit(k))
    console.print(table)


def _evaluate_store(store: str, run: str, baselines: list[str], out: Path | None, max_range: float,
                    max_images: int, n_scans: int | None, as_json: bool, stage: str = "final",
                    opts: dict | None = None) -> None:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from pipelines.report import evaluate_store, jsonable

    out = Path(out) if out is not None else Path(f"eval_{run}")
    columns = (TextColumn("scoring"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console, transient=True) as progress:
        task = progress.add_task("scans", total=None)

        def on_scan(done: int, total: int) -> None:
            progress.update(task, completed=done, total=total)

        ev = evaluate_store(store, run, baselines, out, max_range=max_range, max_images=max_images,
                            n_scans=n_scans, on_scan=on_scan, stage=stage, storage_options=opts)
    summary = ev.summary()
    if as_json:
        typer.echo(json.dumps(jsonable(summary), allow_nan=False))
        return
    print_comparison(summary, f"run {run}{'' if stage == 'final' else f' ({stage})'}: {len(ev.records)} scans")
    console.print(f"[green]report[/]: {out / 'report.md'} (also scans.csv, dataset.csv, metrics.json, "
                  f"summary.png, images/)")


def print_comparison(summary: dict, title: str) -> None:
    """The dataset metrics of each method side by side (model first), with the difference and the winner."""
    from rich.table import Table

    from pipelines.report import comparison_rows

    methods = list(summary)
    header = ["metric", "unit", *methods] + ([f"{methods[0]} - {methods[1]}", "better"] if len(methods) > 1 else [])
    table = Table(title=title)
    for col in header:
        table.add_column(col)
    for row in comparison_rows(summary):
        table.add_row(*row)
    console.print(table)


def register(app: typer.Typer) -> None:
    @app.command("evaluate")
    @user_errors
    def evaluate_cmd(
        source: str = typer.Argument(..., metavar="PRED|STORE",
                                     help="A predicted point cloud (.ply/.pcd/.bin/.npy), or a lidpm store "
                                          "(local path or URL such as s3://bucket/x.zarr) together with --run."),
        gt: Path = typer.Argument(None, metavar="GT", help="[Optional] the ground-truth point cloud (file mode)."),
        run: str = typer.Option(None, "--run", "-r", help="[Optional] store mode: the completion run to score."),
        baseline: list[str] = typer.Option([], "--baseline", "-b",
                                           help="[Optional] store mode: the baselines scored beside the model "
                                                "(default all): 'fused' = the run's fused scene (scan + completed "
                                                "points where it saw nothing), 'scan' = the whole raw scan, "
                                                "'input' = the model's own condition (FPS of the scan) repeated "
                                                "10x (brings 'scan' along)."),
        out: Path = typer.Option(None, "--out", "-o", help="[Optional] store mode: report folder "
                                                           "(default ./eval_<run>; replaced when it exists)."),
        stage: str = typer.Option(None, "--stage", help="[Optional] store mode: score the run's 'refined' cloud "
                                                        "or its 'diffusion' output (default: what the run "
                                                        "delivers, refined when it was refined)."),
        as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of a table."),
        max_range: float = typer.Option(None, "--max-range", min=0.0,
                                        help="[Optional] crop to points closer than this (m). File mode: no crop "
                                             "unless given; store mode: 50 (the protocol)."),
        images: int = typer.Option(50, "--images", help="Store mode: BEV pictures for at most this many scans, "
                                                        "evenly spaced (0 none, -1 all).",
                                   rich_help_panel="Additional Options"),
        n_scans: int = typer.Option(None, "--n-scans", "-n", min=1, help="[Optional] store mode: only the first N "
                                                                          "scans of the run.",
                                    rich_help_panel="Additional Options"),
        storage: str = storage_options_option(),
    ) -> None:
        """Score a completion with LiDiff's metrics (after its IoU fix): CD, JSD 3D/BEV, IoU, P/R/F.

        File mode compares PRED with GT as given (scan frame, metres).

        Store mode applies LiDiff's protocol to every scan of a run (GT cut from the sequence map).

        It writes report.md, scans.csv, dataset.csv, metrics.json, summary.png and BEV pictures.

        IoU at 0.5/0.2/0.1 m is a fraction in JSON/CSV, x100 in tables; P/R/F are % (AUC over 5-10 cm).

        [bold green]Examples:[/]
          $ lidpm-data evaluate completed/000123.ply gt/000123.ply
          $ lidpm-data evaluate pred.npy gt.npy --json
          $ lidpm-data evaluate kitti.zarr --run lidpm_tiny --out reports/tiny
          $ lidpm-data evaluate kitti.zarr --run lidpm_tiny --baseline scan
          $ lidpm-data evaluate kitti.zarr --run lidpm_tiny --stage diffusion --out reports/unrefined
        """
        if run is None:
            if gt is None:
                raise typer.BadParameter("give PRED and GT point-cloud files, or a store with --run NAME",
                                         param_hint="'GT'")
            if baseline or out is not None or n_scans is not None or stage is not None:
                raise typer.BadParameter("--baseline, --out, --n-scans and --stage need store mode (--run NAME)")
            _evaluate_files(Path(source), gt, max_range, as_json)
            return
        if gt is not None:
            raise typer.BadParameter("store mode (--run) takes one path, the store", param_hint="'GT'")
        from pipelines.report import BASELINES

        unknown = [b for b in baseline if b not in BASELINES]
        if unknown:
            raise typer.BadParameter(f"unknown baseline {', '.join(unknown)}; choose from: {', '.join(BASELINES)}",
                                     param_hint="'--baseline'")
        if stage not in (None, "diffusion", "refined"):
            raise typer.BadParameter(f"{stage!r}: use diffusion or refined", param_hint="'--stage'")
        baselines = list(dict.fromkeys(baseline)) or list(BASELINES)
        _evaluate_store(source, run, baselines, out, 50.0 if max_range is None else max_range, images, n_scans,
                        as_json, stage or "final", storage_options(storage))
