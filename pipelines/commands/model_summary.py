"""``lidpm-data model-summary``: the network's module tree with parameter counts."""

from __future__ import annotations

import typer

from ._common import console, user_errors


def register(app: typer.Typer) -> None:
    @app.command("model-summary")
    @user_errors
    def model_summary_cmd(
        preset: str = typer.Option("paper", "--preset", help="Network preset: paper or tiny (diffusion), "
                                   "refine-paper or refine-tiny (LiDiff's 6x refinement network)."),
        depth: int = typer.Option(2, "--depth", help="Module levels to list (1 = partial_enc / model)."),
    ) -> None:
        """Print the LiDPM network (condition encoder + noise predictor) or the refinement network with the size
        of every module.

        The last line is `parameters: N` (32672467 for the paper preset, 21722926 for refine-paper).

        [bold green]Examples:[/]
          $ lidpm-data model-summary
          $ lidpm-data model-summary --preset tiny --depth 3
          $ lidpm-data model-summary --preset refine-paper
        """
        from rich.table import Table

        from lidpm_data.errors import DataError
        from lidpm_model.network import PRESETS, LiDPMNet, count_parameters, module_table
        from lidpm_model.refine import REFINE_PRESETS, RefineNet

        if preset in REFINE_PRESETS:
            net = RefineNet(preset)
            title = f"refinement network (k = {net.up_factor})"
        elif preset in PRESETS:
            net = LiDPMNet(preset)
            title = "LiDPM network"
        else:
            raise DataError(None, f"--preset {preset!r}: use one of {', '.join(sorted([*PRESETS, *REFINE_PRESETS]))}")
        cfg = net.config
        table = Table(title=f"{title}, preset {preset} (cr={cfg.cr:g}, channels {cfg.channels})")
        table.add_column("module")
        table.add_column("type")
        table.add_column("parameters", justify="right")
        for name, kind, n in module_table(net, max(depth, 0)):
            indent = "  " * (0 if name == "(root)" else name.count(".") + 1)
            table.add_row(indent + name, kind, f"{n:,}")
        console.print(table)
        console.print(f"parameters: {count_parameters(net)}", highlight=False)
