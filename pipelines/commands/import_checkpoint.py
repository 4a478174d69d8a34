"""``lidpm-data import-checkpoint``: an official LiDPM / LiDiff Lightning checkpoint to this project's format."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import console, user_errors


def register(app: typer.Typer) -> None:
    @app.command("import-checkpoint")
    @user_errors
    def import_checkpoint_cmd(
        source: Path = typer.Argument(..., help="Upstream .ckpt (LiDPM v1.0-weights, LiDiff diff_net.ckpt or "
                                                "refine_net.ckpt)."),
        out: Path = typer.Argument(..., help="Output .pt (loads with torch.load(weights_only=True))."),
        kind: str = typer.Option("auto", "--kind", "-k", help="auto, lidpm, lidiff or lidiff-refine: the kind "
                                 "expected (auto: detected from the state-dict keys)."),
    ) -> None:
        """Convert an official checkpoint without running its pickle code: the pickle may only name tensor and
        dict types, every key and shape is checked against the network of the detected kind and channel ratio,
        and the output records the source file, its sha256 and the upstream hyper-parameters.

        [bold green]Examples:[/]
          $ lidpm-data import-checkpoint diff_net.ckpt lidiff.pt
          $ lidpm-data import-checkpoint LiDPM.ckpt lidpm.pt --kind lidpm
        """
        from lidpm_data.errors import DataError
        from lidpm_model.checkpoint import save_checkpoint
        from lidpm_model.upstream import KINDS, import_checkpoint

        if kind not in ("auto", *KINDS):
            raise DataError(None, f"--kind {kind!r}: use auto, {', '.join(KINDS)}")
        if out.exists() and source.exists() and out.resolve() == source.resolve():
            raise DataError(out, "the output would overwrite the source checkpoint")
        imported = import_checkpoint(source, kind)
        save_checkpoint(out, imported.payload)
        for line in imported.summary():
            console.print(line, highlight=False, soft_wrap=True)
        console.print(f"-> {out}", highlight=False, soft_wrap=True)
