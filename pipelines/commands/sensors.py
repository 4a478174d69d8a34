"""``lidpm-data sensors``: list the registered beam patterns, show one, or make one from a recording (``--from``)."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import console, format_option, metadata_option, user_errors

#: how many scans of a drive ``--from`` reads at most (spread over the drive)
DEFAULT_SCANS = 5


def _pick(n: int, k: int) -> list[int]:
    """``k`` scan indices spread evenly over ``n`` scans (all of them when ``n <= k``)."""
    if n <= k:
        return list(range(n))
    return sorted({int(round(v)) for v in (i * (n - 1) / (k - 1) for i in range(k))}) if k > 1 else [0]


def sensor_from(source: str, fmt: str = "auto", metadata: str | None = None, name: str | None = None,
                points: bool = False, n_scans: int = DEFAULT_SCANS, ray_drop: bool = True):
    """The :class:`~lidpm_data.sensors.Sensor` of ``source`` and how it was found (a line): an Ouster metadata
    ``.json`` -> its vendor tables; a drive whose reader states the beam table (an Ouster pcap) -> that table with
    the range limits of its returns; any other drive (or ``points``) -> measured from up to ``n_scans`` scans.
    ``ray_drop``: a recording's sensor also gets the ray drop measured on those scans (:func:`with_measured_drop`)."""
    sensor, how, scans, reader = _sensor_and_scans(source, fmt, metadata, name, points, n_scans)
    if ray_drop and scans:
        sensor, dropped = with_measured_drop(sensor, scans, source)
        how += f"; {dropped}"
    if any(s.intensity is not None for s in scans):
        sensor, measured = with_measured_intensity(sensor, scans, source, reader)
        how += f"; {measured}"
    return sensor, how


def with_measured_intensity(sensor, scans: list, source: str, reader: str):
    """``sensor`` with the intensity by range and incidence measured on the ``scans`` that have intensities
    (:func:`lidpm_data.sensors.intensity.measure_intensity`, on the sensor's own rows and columns), and a line
    saying so; the sensor as it is when none can be measured (the line says why)."""
    from lidpm_data.errors import DataError
    from lidpm_data.sensors.intensity import measure_intensity

    have = [s for s in scans if s.intensity is not None]
    try:
        model = measure_intensity(((s.xyz, s.ring, s.intensity) for s in have), n_rows=sensor.n_beams,
                                  n_azimuth=sensor.n_azimuth, unit=f"as the {reader} reader gives it",
                                  source=f"{source} ({len(have)} scans)")
    except DataError as exc:
        return sensor, f"no intensity measured ({exc.problem})"
    return (sensor.model_copy(update={"intensity": model}),
            f"intensity of {model.points:,} returns by range and incidence ({model.unit})")


def with_measured_drop(sensor, scans: list, source: str):
    """``sensor`` with the ray drop measured on ``scans`` (:func:`lidpm_data.sensors.raydrop.measure_ray_drop`, on
    the sensor's own rows and columns), and a line saying so; the sensor as it is when the scans' rings do not
    match its rows (the line says why)."""
    from lidpm_data.errors import DataError
    from lidpm_data.sensors.raydrop import measure_ray_drop, with_ray_drop

    try:
        model = measure_ray_drop(((s.xyz, s.ring) for s in scans), n_rows=sensor.n_beams,
                                 n_azimuth=sensor.n_azimuth, source=f"{source} ({len(scans)} scans)")
        return with_ray_drop(sensor, model), f"ray drop {100 * model.mean_drop:.2f} % of {model.rays:,} rays"
    except DataError as exc:
        return sensor, f"no ray drop measured ({exc.problem})"


def _sensor_and_scans(source: str, fmt: str, metadata: str | None, name: str | None, points: bool, n_scans: int):
    """(sensor, how, the scans it came from: none for vendor tables, the reader's name) of :func:`sensor_from`."""
    import numpy as np

    from lidpm_data.errors import DataError
    from lidpm_data.formats.ouster import read_metadata
    from lidpm_data.readers import open_dataset
    from lidpm_data.sensors.measure import measure_sensor, ouster_sensor
    from lidpm_data.storage import as_path

    path = as_path(source)
    if path.name.lower().endswith(".json") and path.is_file():
        meta = read_metadata(path)
        try:
            return ouster_sensor(meta, name), f"vendor tables of {path.name}", [], "ouster"
        except DataError as exc:
            raise DataError(path, exc.problem) from None
    options = {"metadata": metadata} if metadata else {}
    ds = open_dataset(source, fmt, **options)
    drive = ds.open(ds.sequences[0])
    picked = _pick(len(drive), max(1, n_scans))
    if not picked:
        raise DataError(path, "no scans to measure")
    scans = [drive.read(i) for i in picked]
    label = name or drive.info.sensor or path.name.split(".")[0]
    if drive.beam_table is not None and not points:
        dist = np.concatenate([np.linalg.norm(s.xyz.astype(np.float64), axis=1) for s in scans])
        dist = dist[dist > 0]
        update = {"name": label}
        if len(dist):
            update |= {"min_range": float(np.floor(dist.min() * 100) / 100),
                       "max_range": float(np.ceil(dist.max() * 100) / 100)}
        return (drive.beam_table.model_copy(update=update),
                f"the {ds.reader} reader's beam table; range limits of {len(scans)} scans' returns", scans, ds.reader)
    try:
        measured = measure_sensor(((s.xyz, s.ring) for s in scans), label)
    except DataError as exc:
        raise DataError(exc.path or drive.path, exc.problem) from None
    return (measured.sensor, f"measured from the points of {measured.scans} scans ({', '.join(measured.sources)})",
            scans, ds.reader)


def write_sensor(sensor, out: Path) -> None:
    """Write ``sensor`` as ``.yaml``/``.yml`` or ``.json`` and check that it reads back the same."""
    from lidpm_data.errors import DataError
    from lidpm_data.sensors import load_sensor_file
    from lidpm_data.sensors.measure import sensor_yaml

    suffix = out.suffix.lower()
    if suffix not in (".yaml", ".yml", ".json"):
        raise DataError(out, "the sensor file must end in .yaml, .yml or .json (what `sensors FILE` reads)")
    text = sensor.model_dump_json(indent=2) if suffix == ".json" else sensor_yaml(sensor)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    if load_sensor_file(out) != sensor:  # pragma: no cover - a serialisation bug, not bad input
        raise RuntimeError(f"{out}: the written sensor does not read back the same")


def register(app: typer.Typer) -> None:
    @app.command("sensors")
    @user_errors
    def sensors_cmd(
        show: str = typer.Argument(None, help="[Optional] a sensor name, alias or .yaml/.json file to show in full."),
        source: str = typer.Option(None, "--from", help="[Optional] make a sensor from a recording: an Ouster "
                                                        "metadata .json or .pcap (vendor tables), or any drive a "
                                                        "reader takes (measured from its points)."),
        out: Path = typer.Option(None, "--output", "-o", help="[Optional] with --from: the .yaml/.json to write "
                                                              "(default: print the YAML)."),
        name: str = typer.Option(None, "--name", help="[Optional] with --from: the sensor's name (default: the "
                                                      "recording's sensor or file name)."),
        fmt: str = format_option(),
        metadata: str = metadata_option(),
        points: bool = typer.Option(False, "--points", help="With --from: measure from the points even where the "
                                                            "recording states its beam table."),
        n_scans: int = typer.Option(DEFAULT_SCANS, "--scans", min=1, help="With --from: scans to measure (spread "
                                                                          "over the drive)."),
        ray_drop: bool = typer.Option(True, "--ray-drop/--no-ray-drop", help="With --from a recording: also measure "
                                      "its ray drop (by ring, range and incidence; resample applies it)."),
    ) -> None:
        """List the known lidar beam patterns (elevations, azimuth steps, range), show one, or make one from a
        recording with --from (its vendor tables, or measured from its points: per-ring elevation, laser heights,
        columns per turn, range limits) and write it where `sensors FILE`, resampling and simulation read it.

        [bold green]Examples:[/]
          $ lidpm-data sensors
          $ lidpm-data sensors 32beam
          $ lidpm-data sensors my_lidar.yaml
          $ lidpm-data sensors --from OS-1-128.json -o os1_128.yaml
          $ lidpm-data sensors --from recording.pcap -o my_os1.yaml
          $ lidpm-data sensors --from ~/data/my_drive --scans 10 -o my_lidar.yaml
        """
        from rich.table import Table

        from lidpm_data.errors import DataError
        from lidpm_data.sensors import ALIASES, SENSORS, get_sensor

        if source is not None:
            if show is not None:
                raise DataError(None, "give either a sensor to show or --from, not both")
            sensor, how = sensor_from(source, fmt, metadata, name, points, n_scans, ray_drop)
            if out is None:
                from lidpm_data.sensors.measure import sensor_yaml

                typer.echo(sensor_yaml(sensor), nl=False)
                return
            write_sensor(sensor, out)
            el = sensor.elevation_deg
            console.print(f"{sensor.name}: {sensor.n_beams} beams {el[0]:+.2f} .. {el[-1]:+.2f} deg, "
                          f"{sensor.n_azimuth} columns, range {sensor.min_range:g}-{sensor.max_range:g} m "
                          f"({how})", markup=False, highlight=False)
            console.print(f"wrote {out} (lidpm-data sensors {out} shows it)", markup=False, highlight=False)
            return
        for flag, given in (("--output", out), ("--name", name), ("--metadata", metadata)):
            if given is not None:
                raise DataError(None, f"{flag} goes with --from")
        if show is not None:
            s = get_sensor(show)
            console.print_json(s.model_dump_json())
            return
        table = Table(title="sensors (custom: a .yaml/.json file with these fields; see `lidpm-data sensors NAME`)")
        cols = ("name", "aliases", "beams", "elevation top..bottom (deg)", "mean gap (deg)", "azimuth steps",
                "range (m)", "mount (m)", "about")
        for col in cols:
            table.add_column(col)
        for name_, s in SENSORS.items():
            aliases = ", ".join(a for a, t in ALIASES.items() if t == name_)
            gap = (s.elevation_deg[0] - s.elevation_deg[-1]) / max(s.n_beams - 1, 1)
            table.add_row(name_, aliases, str(s.n_beams), f"{s.elevation_deg[0]:+.2f} .. {s.elevation_deg[-1]:+.2f}",
                          f"{gap:.3f}", f"{s.n_azimuth} ({s.azimuth_step_deg:.3f} deg)",
                          f"{s.min_range:g}-{s.max_range:g}", f"{s.mount_height:g}", s.description)
        console.print(table)
