"""``lidpm-data train``: train the LiDPM diffusion network (or, ``--task refine``, LiDiff's refinement network)
on a build store's samples."""

from __future__ import annotations

import os
from pathlib import Path

import typer

from ._common import console, parse_sequences, storage_options, storage_options_option, user_errors, validation_line

ADVANCED = "Advanced"
#: --task: (progress label, loss shown)
SHOWN = {"diffusion": ("train", "loss"), "refine": ("train refine", "chamfer"), "onepass": ("train onepass", "chamfer")}
#: --preset per task: the option's value -> the preset name
PRESETS = {"diffusion": {"tiny": "tiny", "paper": "paper"},
           "refine": {"tiny": "refine-tiny", "paper": "refine-paper", "refine-tiny": "refine-tiny",
                      "refine-paper": "refine-paper"},
           "onepass": {"tiny": "tiny", "paper": "paper"}}
#: the option of each task setting (named when the other task has no such setting)
FLAGS = {"preset": "--preset", "formulation": "--formulation", "epochs": "--epochs", "max_steps": "--max-steps",
         "batch_size": "--batch-size", "lr": "--lr", "n_points": "--n-points", "n_cond": "--n-cond", "seed": "--seed",
         "t_max": "--t-max", "init_from": "--init", "input_run": "--input-run"}


def register(app: typer.Typer) -> None:
    @app.command("train")
    @user_errors
    def train_cmd(
        store: list[str] = typer.Argument(..., help="A build store with the 'sample' stage (`lidpm-data "
                                                    "build`): a local path or a URL (s3://bucket/kitti.zarr), "
                                                    "streamed through a local cache. Several stores train "
                                                    "together (their samples joined)."),
        out: Path = typer.Option(..., "--out", "-o", help="Run folder: config.yaml and checkpoints/last.pt."),
        task: str = typer.Option("diffusion", "--task", help="diffusion (the LiDPM network), refine (LiDiff's "
                                 "6x upsampling refinement network, trained on jittered ground truth) or onepass "
                                 "(the LiDPM network called once, trained on Chamfer distance)."),
        preset: str = typer.Option(None, "--preset", help="[Optional] network preset: tiny (default) or paper "
                                   "(32.7 M parameters; refine: 21.7 M); with --resume, the checkpoint's."),
        formulation: str = typer.Option(None, "--formulation", help="[Optional] lidpm (default: DDPM, condition "
                                        "scaled by sqrt(ᾱ_t)) or lidiff (local noise + regularizer)."),
        epochs: int = typer.Option(None, "--epochs", help="[Optional] passes over the samples (default 1)."),
        max_steps: int = typer.Option(None, "--max-steps", help="[Optional] optimizer steps instead of epochs."),
        batch_size: int = typer.Option(None, "--batch-size", "-b", help="[Optional] samples per step and "
                                       "process (default: tiny 1, paper 2)."),
        lr: float = typer.Option(None, "--lr", help="[Optional] base learning rate (default 1e-4, scaled by "
                                 "sqrt(world size x batch / 2) as LiDPM)."),
        device: str = typer.Option("cpu", "--device", help="cpu or cuda (AMP on CUDA)."),
        resume: bool = typer.Option(False, "--resume", help="Continue from RUN_DIR/checkpoints/last.pt."),
        rerun: Path = typer.Option(None, "--rerun", help="[Optional] record loss curves and sample previews "
                                   "to this .rrd file."),
        sequences: str = typer.Option("all", "--sequences", "-s", help="Sequences of the store to train on, "
                                      "e.g. 00,01,02 ('all'; every store's)."),
        scans: list[str] = typer.Option(None, "--scans", "-n", help="[Optional] scan indices to train on, e.g. "
                                        "0-15 (default all): once for every store, or once per store in the "
                                        "stores' order ('all' for every scan of that store)."),
        n_points: int = typer.Option(None, "--n-points", help="[Optional] ground-truth points per sample "
                                     "(default: tiny 20000, paper 180000; refine: input points, the target "
                                     "has twice as many).", rich_help_panel=ADVANCED),
        n_cond: int = typer.Option(None, "--n-cond", help="[Optional] condition points per sample "
                                   "(default: tiny 2000, paper 18000).", rich_help_panel=ADVANCED),
        checkpoint_every: int = typer.Option(500, "--checkpoint-every", help="Steps between checkpoints.",
                                             rich_help_panel=ADVANCED),
        keep_checkpoints: bool = typer.Option(False, "--keep-checkpoints", help="Keep every checkpoint as "
                                              "checkpoints/step_NNNNNNN.pt besides last.pt (to evaluate stages).",
                                              rich_help_panel=ADVANCED),
        preview_every: int = typer.Option(100, "--preview-every", help="Steps between sample previews in "
                                          "the --rerun recording.", rich_help_panel=ADVANCED),
        seed: int = typer.Option(None, "--seed", help="[Optional] seed (default 42).", rich_help_panel=ADVANCED),
        no_augment: bool = typer.Option(False, "--no-augment", help="Train without the augmentations.",
                                        rich_help_panel=ADVANCED),
        t_max: int = typer.Option(None, "--t-max", help="[Optional] train on diffusion steps t < T only (the "
                                  "sampler starts at t0 = 300; default: all 1000).", rich_help_panel=ADVANCED),
        init: Path = typer.Option(None, "--init", help="[Optional] start from this checkpoint's weights with a "
                                  "fresh optimizer ('bundled' = the task's bundled tiny model).",
                                  rich_help_panel=ADVANCED),
        threads: int = typer.Option(None, "--threads", help="[Optional] torch CPU threads (1 is steadier on a "
                                    "busy machine).", rich_help_panel=ADVANCED),
        input_run: str = typer.Option(None, "--input-run", help="[Optional] --task refine: train on the stored "
                                      "completions of this run of each store (what the network refines at "
                                      "inference) instead of jittered ground truth; every training scan needs one."),
        cache: Path = typer.Option(None, "--cache", help="[Optional] local cache of a remote store's samples "
                                   "(default: $LIDPM_CACHE/samples or ~/.cache/lidpm/samples).",
                                   rich_help_panel="Storage"),
        storage: str = storage_options_option(),
    ) -> None:
        """Train the LiDPM noise predictor and condition encoder on the store's (scan, ground truth) samples.

        Uses the paper's augmentations (yaw, small rotations, scale, y flip), 10 % condition dropout and Adam
        with LiDPM's batch-size scaling. Under torchrun it trains data-parallel (DDP). A checkpoint of another
        preset, or a truncated one, is an error (exit 2).

        --task refine trains LiDiff's refinement network instead (no diffusion model in the loop): input = the
        augmented ground truth ∪ scan jittered by σ = 0.2 m (clip 0.3 m), target = the ground truth deduplicated
        at 0.1 m with twice the input's points, loss = Chamfer distance of the 6x output, Adam lr 1e-4.

        --task onepass trains the one-pass completer: the diffusion network (same preset; --init bundled starts
        from the bundled diffusion model) given the start cloud FPS(scan ∪ disc) x 10 noised to t = 299 once, its
        output read as the clean cloud, loss = Chamfer distance to the ground truth, Adam lr 1e-4.

        --task refine --input-run RUN trains the refinement network on what it refines at inference: the stored
        completions of run RUN (complete STORE --run RUN --refine none) as its input, instead of jittered ground
        truth; every training scan needs one.

        [bold green]Examples:[/]
          $ lidpm-data train kitti.zarr --out runs/tiny --max-steps 2000
          $ lidpm-data train kitti.zarr --out runs/tiny --max-steps 4000 --resume
          $ lidpm-data train kitti.zarr -o runs/paper --preset paper --device cuda --epochs 40 --rerun train.rrd
          $ torchrun --nproc_per_node 4 -m pipelines train kitti.zarr -o runs/paper --preset paper --device cuda
          $ lidpm-data train kitti.zarr --out runs/refine --task refine --max-steps 2000
          $ lidpm-data train kitti.zarr --out runs/refine --task refine --init bundled --input-run diff
          $ lidpm-data train kitti.zarr --out runs/onepass --task onepass --init bundled --max-steps 2000
          $ lidpm-data train s3://bucket/kitti.zarr --out runs/tiny --max-steps 2000
          $ lidpm-data train synth.zarr drive.zarr --scans all --scans 0-15 --out runs/tiny --init bundled
        """
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        from lidpm_data.errors import DataError

        from ..complete import parse_scan_selection
        from ..train import run_training, training_task

        if epochs is not None and max_steps is not None:
            raise DataError(None, "give --epochs or --max-steps, not both")
        if task not in SHOWN:
            raise DataError(None, f"--task {task!r}: use diffusion, refine or onepass")
        given = {"preset": preset, "formulation": formulation, "epochs": epochs, "max_steps": max_steps,
                 "batch_size": batch_size, "lr": lr, "n_points": n_points, "n_cond": n_cond, "seed": seed,
                 "t_max": t_max, "init_from": init, "input_run": input_run}
        trainer = training_task(task)
        foreign = [FLAGS[k] for k, v in given.items() if v is not None and k not in trainer.config_type.model_fields]
        if foreign:
            raise DataError(None, f"{', '.join(foreign)}: not an option of --task {task}")
        if preset is not None and preset not in PRESETS[task]:
            raise DataError(None, f"--preset {preset!r}: use tiny or paper")
        if formulation not in (None, "lidpm", "lidiff"):
            raise DataError(None, f"--formulation {formulation!r}: use lidpm or lidiff")
        import torch

        if device.startswith("cuda") and not torch.cuda.is_available():
            raise DataError(None, f"--device {device}: CUDA is not available on this machine")
        if threads is not None:
            if threads < 1:
                raise DataError(None, f"--threads {threads}: must be at least 1")
            torch.set_num_threads(threads)
        opts = {k: v for k, v in given.items() if v is not None}
        if preset is not None:
            opts["preset"] = PRESETS[task][preset]
        opts.update(device=device, checkpoint_every=checkpoint_every, keep_checkpoints=keep_checkpoints,
                    preview_every=preview_every if rerun is not None else 0)
        if no_augment:
            opts["augment"] = False
        if init is not None:
            if resume:
                raise DataError(None, "give --init or --resume, not both")
            if str(init) == "bundled":
                from ..complete import default_checkpoint, default_refine_checkpoint

                init = default_refine_checkpoint() if task == "refine" else default_checkpoint()
            elif not init.is_file():
                raise DataError(init, "--init: no such checkpoint file")
            opts["init_from"] = str(init)
        try:
            cfg = trainer.config_type(**opts)
        except ValueError as exc:  # pydantic's ValidationError: its first problem, in one line
            raise DataError(None, validation_line(exc) if hasattr(exc, "errors") else f"bad option: {exc}") from None

        selections = None if not scans else [None if t.strip() == "all" else parse_scan_selection(t) for t in scans]

        label, metric = SHOWN[task]
        show = int(os.environ.get("RANK", "0")) == 0
        columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TextColumn(metric + " {task.fields[loss]}"), TextColumn("{task.fields[speed]}"),
                   TimeRemainingColumn())
        with Progress(*columns, console=console, disable=not show) as progress:
            bar = progress.add_task(label, total=None, loss="-", speed="")

            def on_step(p) -> None:
                progress.update(bar, total=p.total_steps, completed=p.step, loss=f"{p.loss:.4f}",
                                speed=f"{p.seconds:.2f} s/step")

            result = run_training(store, out, cfg, resume=resume, sequences=parse_sequences(sequences),
                                  callback=on_step, rerun=rerun, storage_options=storage_options(storage),
                                  cache=cache, scans=selections)
        if show:
            last = f"{result.losses[-1]:.4f}" if result.losses else "-"
            c = result.config
            what = (f"last Chamfer loss {last} m²; preset {c.preset}" if task in ("refine", "onepass")
                    else f"last loss {last}; preset {c.preset}, {c.formulation}")
            console.print(f"trained to step {result.steps} ({what})")
            if result.checkpoint is not None:
                console.print(f"-> {result.checkpoint}")
            if rerun is not None:
                console.print(f"-> recording {rerun}")
