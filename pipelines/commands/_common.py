"""Helpers shared by the commands: one-line red errors with exit status 2, consoles, option parsing."""

from __future__ import annotations

import errno
import functools
import os
from collections.abc import Callable
from typing import TypeVar

import typer
from rich.console import Console

F = TypeVar("F", bound=Callable)

console = Console()
err_console = Console(stderr=True)


def user_errors(fn: F) -> F:
    """Decorate a command so bad input (a ``LidpmError`` of lidpm_data or a ``LidpmModelError`` of
    lidpm_model), the machine's refusals (:data:`OS_ERRORS`) and a storage service's errors that outlasted
    the client's retries print one red line and exit 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from lidpm_data.errors import LidpmError
        from lidpm_model.errors import LidpmModelError

        try:
            return fn(*args, **kwargs)
        except (LidpmError, LidpmModelError) as exc:
            lines = str(exc).splitlines() or [type(exc).__name__]
        except OSError as exc:
            from lidpm_data.storage import is_transport_error, storage_problem

            if exc.errno in OS_ERRORS:
                lines = [os_error_line(exc)]
            elif is_transport_error(exc):  # the storage service's, after the client's retries
                lines = [storage_problem(exc)]
            else:
                raise
        except Exception as exc:  # noqa: BLE001 - re-raised unless a settings model refused the options
            from pydantic import ValidationError

            from lidpm_data.storage import is_transport_error, storage_problem

            if isinstance(exc, ValidationError):
                lines = [validation_line(exc)]
            elif is_transport_error(exc):
                lines = [storage_problem(exc)]
            else:
                raise
        err_console.print(f"[bold red]error:[/] {lines[0]}", markup=True, highlight=False, soft_wrap=True)
        for extra in lines[1:]:  # e.g. the expected dataset tree
            err_console.print(extra, markup=False, highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None

    return wrapper  # type: ignore[return-value]


#: OS errors that are the machine's state, not a bug: reported in one line with exit 2.
OS_ERRORS = {errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EPERM, errno.EROFS, errno.EIO, errno.EMFILE,
             errno.ENAMETOOLONG}


def os_error_line(exc: OSError) -> str:
    """``PATH: ENOSPC (No space left on device)``; the hint says a rerun resumes."""
    name = errno.errorcode.get(exc.errno, str(exc.errno))
    where = exc.filename if exc.filename is not None else "(no path)"
    hint = "; free some space and run the command again (finished work is kept)" if exc.errno in (
        errno.ENOSPC, errno.EDQUOT) else ""
    return f"{where}: {name} ({exc.strerror or os.strerror(exc.errno)}){hint}"


def validation_line(exc, options: dict[str, str] | None = None) -> str:
    """The first problem of a pydantic ``ValidationError`` in one line: ``--option: message``; ``options`` maps
    field names to the options that set them where the two differ."""
    errs = exc.errors()
    if not errs:
        return str(exc).splitlines()[0]
    err = errs[0]
    field = ".".join(str(p) for p in err.get("loc", ()))
    loc = (options or {}).get(field) or ("--" + field.replace("_", "-") if field else "options")
    more = f" (and {len(errs) - 1} more)" if len(errs) > 1 else ""
    return f"{loc}: {err['msg']}{more}"
def storage_options_option():
    """The ``--storage-options`` option of every command that takes a store or dataset URL."""
    return typer.Option(None, "--storage-options", help="[Optional] JSON object of fsspec storage options for "
                        "URLs (e.g. '{\"endpoint_url\": \"http://127.0.0.1:9000\"}'); credentials and endpoints "
                        "otherwise come from the environment or ~/.aws. Never written anywhere.",
                        rich_help_panel="Storage")


def storage_options(text: str | None, config=None) -> dict:
    """Storage options: the ``storage:`` section of ``config`` (a YAML file), overridden by
    ``--storage-options`` JSON."""
    from lidpm_data.storage import config_storage_options, parse_storage_options

    return {**config_storage_options(config), **parse_storage_options(text)}


def parse_sequences(text: str | None) -> list[str] | None:
    """'00,08' -> ['00', '08']; 'all' or None -> None (every sequence)."""
    if text is None or text.strip().lower() == "all":
        return None
    from lidpm_data.formats.kitti import normalize_sequence_id

    return [normalize_sequence_id(s) for s in text.split(",") if s.strip()]


def parse_mount_offset(text: str | None) -> tuple[float, float, float] | None:
    """'1.5,0,0' -> (1.5, 0.0, 0.0); None -> None (the sensor's own mount)."""
    if text is None:
        return None
    from lidpm_data.errors import DataError

    parts = [p for p in text.replace(" ", "").split(",") if p]
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        vals = ()
    if len(vals) != 3:
        raise DataError(None, f"--mount-offset: expected three numbers X,Y,Z in metres, got {text!r}")
    return vals  # type: ignore[return-value]


class StageProgress:
    """A rich progress display with one bar per stage, fed by ``callback(stage, done, total)``.

    ``with StageProgress() as on_progress: run(..., on_progress=on_progress)``
    """

    def __init__(self, width: int = 18):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        columns = (TextColumn(f"{{task.description:<{width}}}"), BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn())
        self.progress = Progress(*columns, console=console)
        self.tasks: dict[str, int] = {}

    def __call__(self, stage: str, done: int, total: int) -> None:
        if stage not in self.tasks:
            self.tasks[stage] = self.progress.add_task(stage, total=total)
        self.progress.update(self.tasks[stage], completed=done, total=total)

    def __enter__(self) -> StageProgress:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.progress.__exit__(*exc)


FORMAT_HELP = ("Dataset layout: auto (detected), semantickitti, folder, nuscenes, kitti360, argoverse2, waymo, rosbag, "
               "ouster, posed-pcd (lidpm-data check INPUT shows what a reader finds).")


def parse_ray_drop(text: str | None):
    """``--ray-drop``: None (unset: the target sensor's measured ray drop where it has one, else none; see
    :func:`lidpm_data.sensors.resample.resolve_ray_drop`), ``"measured"`` or a probability in [0, 1)."""
    from lidpm_data.errors import DataError

    if text is None:
        return None
    value = text.strip().lower()
    if value == "measured":
        return "measured"
    if value == "none":
        return 0.0
    try:
        p = float(value)
    except ValueError:
        p = -1.0
    if not 0.0 <= p < 1.0:
        raise DataError(None, f"--ray-drop: a probability in [0, 1), 'measured' or 'none', got {text!r}")
    return p


def ray_drop_option():
    return typer.Option(None, "--ray-drop", help="[Optional] with --resample: probability that a ray returns "
                        "nothing, 'measured' (the target sensor's measured ray drop by ring, range and incidence) "
                        "or 'none'; default: measured for a sensor that has one (a `sensors --from` file), else "
                        "none. Seeded by --seed.")


def format_option():
    return typer.Option("auto", "--format", "-f", help=FORMAT_HELP)


def scenes_option():
    return typer.Option(None, "--scenes", help="[Optional] the drives to read by their own names, comma-separated "
                                               "(nuScenes scene-0061, a Waymo segment, ...); default: all.")


def topic_option():
    return typer.Option(None, "--topic", help="[Optional] the PointCloud2 topic of a ROS bag / MCAP (default: "
                                              "the only one).")


def metadata_option():
    return typer.Option(None, "--metadata", help="[Optional] an Ouster pcap's metadata json (default: the .json "
                                                 "beside it of the same stem, or the only one).")


def reader_options(scenes: str | None = None, topic: str | None = None, metadata: str | None = None) -> dict:
    """The reader settings the commands pass through (only those given)."""
    out: dict = {}
    if metadata:
        out["metadata"] = metadata
    if scenes:
        out["scenes"] = [s.strip() for s in scenes.split(",") if s.strip()]
    if topic:
        out["topic"] = topic
    return out
