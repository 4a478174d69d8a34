"""``lidpm-data migrate``: convert a version-1 store (one folder per scan) to the version-2 layout in place."""

from __future__ import annotations

import typer

from ._common import console, storage_options_option, user_errors


def register(app: typer.Typer) -> None:
    @app.command("migrate")
    @user_errors
    def migrate_cmd(
        store: str = typer.Argument(..., help="A version-1 store (local path or URL such as s3://bucket/x.zarr)."),
        storage_options: str = storage_options_option(),
    ) -> None:
        """Rewrite a store of format version 1 (about 18 files per scan) as version 2 (4 objects per scan,
        consolidated metadata), in place. Safe to interrupt and run again.

        [bold green]Examples:[/]
          $ lidpm-data migrate kitti.zarr
          $ lidpm-data migrate s3://bucket/kitti.zarr
        """
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

        from lidpm_data.storage import Location, parse_storage_options
        from lidpm_data.store import migrate_v1
        from lidpm_data.store.lock import writer_lock

        opts = parse_storage_options(storage_options)
        loc = Location(store, opts)
        if loc.is_local and not loc.local.is_dir():
            from lidpm_data.errors import DataError

            raise DataError(loc.local, "store does not exist" if not loc.local.exists() else "is a file, not a store")

        with Progress(TextColumn("sequence {task.fields[seq]}"), BarColumn(), MofNCompleteColumn(), console=console,
                      transient=True) as bar:
            task = bar.add_task("migrate", total=None, seq="-")

            def step(seq: str, done: int, total: int) -> None:
                bar.update(task, completed=done, total=total, seq=seq)

            with writer_lock(loc, "lidpm-data migrate"):  # the build's own lock: no build runs meanwhile
                n = migrate_v1(loc, progress=step)
        if n:
            console.print(f"[green]migrated[/] {store}: {n} scans, now format version 2")
        else:
            console.print(f"{store} is already format version 2 (nothing to migrate)")
