"""``lidpm-data demo``: synth → build → complete --resample 32beam → evaluate on a small synthetic world."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import StageProgress, console, user_errors


def register(app: typer.Typer) -> None:
    @app.command("demo")
    @user_errors
    def demo_cmd(
        out: Path = typer.Option(Path("demo_out"), "--out", "-o", help="Folder for everything the demo writes."),
        scans: int = typer.Option(12, "--scans", "-n", help="Scans of the synthetic sequence."),
        complete_scans: int = typer.Option(3, "--complete", help="How many of them to complete."),
        checkpoint: Path = typer.Option(None, "--checkpoint", "-w", help="[Optional] default: the bundled tiny "
                                        "model (trained on synthetic data only)."),
        seed: int = typer.Option(0, "--seed"),
        no_rerun: bool = typer.Option(False, "--no-rerun", help="Skip the .rrd recording."),
        rerun_steps: str = typer.Option("decimated", "--rerun-steps", help="decimated (the completed scans, every "
                                        "4th diffusion step and the last, compact: a few MB a scan), N (every "
                                        "N-th step) or all (every scan and step, exact positions)."),
    ) -> None:
        """Run the whole tool on the embedded synthetic world and summarize what it wrote and measured.

        [bold green]Examples:[/]
          $ lidpm-data demo
          $ lidpm-data demo --out /tmp/demo --scans 20 --complete 5
          $ rerun demo_out/demo.rrd     # open the recording (rerun-sdk ships the viewer)
        """
        import time

        from pydantic import ValidationError
        from rich.table import Table

        from lidpm_data.errors import DataError

        from ..demo import DemoConfig, run_demo
        from ._common import validation_line
        from .evaluate import print_comparison

        try:
            cfg = DemoConfig(n_scans=scans, complete_scans=complete_scans, seed=seed,
                             checkpoint=str(checkpoint) if checkpoint is not None else None, rerun=not no_rerun,
                             rerun_steps=rerun_steps)
        except ValidationError as exc:
            raise DataError(None, validation_line(exc, {"n_scans": "--scans", "complete_scans": "--complete"})) \
                from None
        t0 = time.perf_counter()
        with StageProgress() as on_progress:
            res = run_demo(out, cfg, on_progress)
        print_comparison(res.summary, "completion (tiny model) vs the raw scan, the fused scene and the 10x input "
                                      "scan, against the ground truth")
        if {"fused", "scan"} <= set(res.summary):
            from ..demo import FUSION_TARGETS, fused_verdict

            wins, losses = fused_verdict(res.summary)
            console.print(f"fused scene (scan + confident completed points) vs the raw scan: better on {len(wins)} of "
                          f"{len(FUSION_TARGETS)} target metrics" + (f"; not on {', '.join(losses)}" if losses else ""))
        table = Table(title="demo outputs")
        table.add_column("what")
        table.add_column("where")
        for k, v in res.paths.items():
            table.add_row(k, str(v))
        console.print(table)
        times = ", ".join(f"{k} {v:.1f} s" for k, v in res.seconds.items())
        console.print(f"timings: {times}; total {time.perf_counter() - t0:.1f} s")
        console.print("[yellow]note[/]: the bundled model was trained on the synthetic world only.")
