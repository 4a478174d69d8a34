"""The ``lidpm-data`` command line. Only parses, validates and wires; heavy imports live in the commands.

Each command is a module of :mod:`pipelines.commands` with a ``register(app)`` function, listed in
``COMMANDS`` in the order ``--help`` shows them.
"""

from __future__ import annotations

import importlib

import typer

from . import __version__

COMMANDS = [
    "demo",
    "check",
    "sensors",
    "synth",
    "build",
    "info",
    "migrate",
    "train",
    "model_summary",
    "import_checkpoint",
    "complete",
    "generate",
    "evaluate",
    "resample",
]

app = typer.Typer(
    name="lidpm-data",
    add_completion=True,  # --install-completion / --show-completion (bash, zsh, fish, PowerShell)
    rich_markup_mode="rich",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Turn lidar datasets into scene-completion and new-sensor datasets (LiDPM point diffusion).",
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"lidpm-data {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    """Turn lidar datasets into scene-completion and new-sensor datasets (LiDPM point diffusion)."""


for _name in COMMANDS:
    importlib.import_module(f"pipelines.commands.{_name}").register(app)


def main() -> None:
    app()
