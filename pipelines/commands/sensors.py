"""``lidpm-data sensors``: list the registered beam patterns."""

from __future__ import annotations

import typer

from ._common import console, user_errors


def register(app: typer.Typer) -> None:
    @app.command("sensors")
    @user_errors
    def sensors_cmd(
        show: str = typer.Argument(None, help="[Optional] a sensor name, alias or .yaml/.json file to show in full."),
    ) -> None:
        """List the known lidar beam patterns (elevations, azimuth steps, range).

        [bold green]Examples:[/]
          $ lidpm-data sensors
          $ lidpm-data sensors 32beam
          $ lidpm-data sensors my_lidar.yaml
        """
        from rich.table import Table

        from lidpm_data.sensors import ALIASES, SENSORS, get_sensor

        if show is not None:
            s = get_sensor(show)
            console.print_json(s.model_dump_json())
            return
        table = Table(title="sensors (custom: a .yaml/.json file with these fields; see `lidpm-data sensors NAME`)")
        cols = ("name", "aliases", "beams", "elevation top..bottom (deg)", "mean gap (deg)", "azimuth steps",
                "range (m)", "mount (m)", "about")
        for col in cols:
            table.add_column(col)
        for name, s in SENSORS.items():
            aliases = ", ".join(a for a, t in ALIASES.items() if t == name)
            gap = (s.elevation_deg[0] - s.elevation_deg[-1]) / max(s.n_beams - 1, 1)
            table.add_row(name, aliases, str(s.n_beams), f"{s.elevation_deg[0]:+.2f} .. {s.elevation_deg[-1]:+.2f}",
                          f"{gap:.3f}", f"{s.n_azimuth} ({s.azimuth_step_deg:.3f} deg)",
                          f"{s.min_range:g}-{s.max_range:g}", f"{s.mount_height:g}", s.description)
        console.print(table)
