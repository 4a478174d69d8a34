"""``lidpm-data info``: what a build store holds."""

from __future__ import annotations

import typer

from ._common import console, storage_options, storage_options_option, user_errors
from .check import ring_line


def register(app: typer.Typer) -> None:
    @app.command("info")
    @user_errors
    def info_cmd(
        store: str = typer.Argument(..., help="A store written by lidpm-data build (local path or URL)."),
        show_config: bool = typer.Option(True, "--config/--no-config", help="Also print the build config."),
        storage: str = storage_options_option(),
    ) -> None:
        """Sequences, scan and point counts, stage completeness, completion runs and the build config.

        [bold green]Examples:[/]
          $ lidpm-data info demo.zarr
          $ lidpm-data info kitti.zarr --no-config
          $ lidpm-data info s3://bucket/kitti.zarr
        """
        from rich.table import Table

        from lidpm_data.store import open_store

        st = open_store(store, storage_options=storage_options(storage))
        a = st.attrs
        console.print(f"[bold]{store}[/]: {a.get('format_name')} v{a.get('format_version')}, "
                      f"created by {a.get('created_by')}, source {a.get('source_root')}")
        stages = Table(title="stages (done/scans)")
        points = Table(title="points")
        for col in ("seq", "scans", "raw", "map", "crop", "sample", "bad"):
            stages.add_column(col, justify="left" if col == "seq" else "right")
        for col in ("seq", "raw", "map", "input/scan", "gt crop/scan"):
            points.add_column(col, justify="left" if col == "seq" else "right")
        summary = st.summary()
        for r in summary:
            n = r["n_scans"]

            def cell(stage: str, r=r, n=n) -> str:
                stale = f" ({r[f'{stage}_stale']} stale)" if r[f"{stage}_stale"] else ""
                return f"{r[stage]}/{n}{stale}"

            per = max(1, r["crop"])
            stages.add_row(r["sequence"], str(n), cell("raw"), r["map"], cell("crop"), cell("sample"), str(r["bad"]))
            points.add_row(r["sequence"], f"{r['raw_points']:,}", f"{r['map_points']:,}",
                           f"{r['crop_input_points'] / per:,.0f}", f"{r['crop_gt_points'] / per:,.0f}")
        console.print(stages)
        console.print(points)
        drive = Table(title="how each map was made")
        for col in ("seq", "reader", "poses", "time", "rings", "labels", "moving things removed by", "deskewed"):
            drive.add_column(col)
        for r in summary:
            d = st.drive_info(r["sequence"])  # what the reader said (stores built before readers: not recorded)
            deskewed = "-" if r["map_deskewed"] is None else ("yes" if r["map_deskewed"] else "no")
            drive.add_row(r["sequence"], f"{d['reader']} ({d['name']})" if d else "-", r["poses"],
                          d.get("time_source", "-"), d.get("ring_source", "-"), d.get("label_source", "-"),
                          r["map_dynamic"], deskewed)
        console.print(drive)
        for r in summary:
            if "ring_rows" in r:  # summaries written before rings were summarised have none
                console.print(f"{r['sequence']}: {ring_line(r)}", markup=False, highlight=False)
            for note in st.drive_info(r["sequence"]).get("notes", []):
                console.print(f"{r['sequence']}: {note}", markup=False, highlight=False)
        for s in st.sequences:
            for i, b in st.bad_scans(s):
                console.print(f"[yellow]bad[/] {s}/{i:06d} ({b['stage']}): {b['path']}: {b['problem']}")
        runs = st.run_names()
        if runs:
            rt = Table(title="runs")
            rt.add_column("run")
            rt.add_column("scans", justify="right")
            for name in runs:
                rt.add_row(name, str(len(st.run_keys(name))))
            console.print(rt)
        else:
            console.print("runs: none")
        scenes = [name for name in runs if st.scene_keys(name)]
        if scenes:
            console.print("sequence scenes (resample --stage run:NAME): " + ", ".join(
                f"{name} ({len(st.scene_keys(name))} scans)" for name in scenes))
        sets = st.resampled_names()
        if sets:
            rs = Table(title="resampled (lidpm-data resample STORE --stage ...)")
            for col in ("set", "sensor", "source", "scans"):
                rs.add_column(col, justify="right" if col == "scans" else "left")
            for name in sets:
                c = st.resampled_config(name)
                rs.add_row(name, str(c.get("sensor", {}).get("name", "?")), str(c.get("source_stage", "?")),
                           str(len(st.resampled_keys(name))))
            console.print(rs)
        from lidpm_data.store.lock import describe_lock, lock_state

        console.print(f"writer lock: {describe_lock(lock_state(st.loc))}", markup=False, highlight=False)
        if show_config:
            import yaml

            console.print("[bold]config[/]:")
            console.print(yaml.safe_dump(st.config, sort_keys=False).rstrip(), markup=False, highlight=False)
