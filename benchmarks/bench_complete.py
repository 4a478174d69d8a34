"""Benchmark of completion: seconds per scan and per step, and batched cond+uncond against two passes.

Measured in one run, on a synthetic scene (lidpm_model.toy) with an untrained network of each preset (speed
does not depend on the weights):

1. ``tiny``: a whole DPM-Solver completion (20 steps, γ = 6) from its 2K-point condition (20K start points):
   seconds per scan and per step, through pipelines.complete.complete_batch (the code `lidpm-data complete`
   runs), without and with the refine-tiny network after it (the default with the bundled models), and the
   refinement's share of the refined completion.
2. ``paper``: one guided step at its 18K / 180K budget (one batched forward of cond + uncond).
3. The CFG pass of each preset both ways: one forward over the doubled batch (what lidpm does) and two
   separate forwards (cond, then uncond), as a ratio.

``--onepass``: instead, CPU seconds (process time) and wall seconds a scan of the one-pass completer against
20-step DPM-Solver (γ = 6) at the same network size, both through complete_batch with the bundled models (the
``tiny`` preset; ``--onepass-checkpoint`` for another one-pass checkpoint), one sample a scan, unrefined (or with
the bundled refinement network after both: ``--with-refine``), on
``--scenes`` toy scenes (the voxel counts, hence the cost, depend on where the points are, so trained weights).

    .venv/bin/python benchmarks/bench_complete.py [--threads 1] [--device cpu] [--skip-paper]
    .venv/bin/python benchmarks/bench_complete.py --onepass [--threads 1]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from lidpm_model.checkpoint import save_checkpoint
from lidpm_model.network import LiDPMNet
from lidpm_model.toy import toy_scene
from lidpm_model.training import TrainConfig


def median_time(fn, repeats: int) -> float:
    fn()  # warm-up (allocator, first kernel maps)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def cfg_pass_ratio(net: LiDPMNet, n_points: int, device: torch.device, repeats: int) -> tuple[float, float]:
    scan, gt = toy_scene(n_points, seed=1)
    x = torch.from_numpy(gt)[None].to(device) + 0.5 * torch.randn(1, n_points, 3, device=device)
    cond_pts = torch.from_numpy(scan)[None].to(device)
    with torch.no_grad():
        cond = net.encode_condition(cond_pts)

        def batched():
            net.predict_eps(x, 150, cond, guidance=6.0)

        def two_passes():
            net.predict_eps(x, 150, cond)
            net.predict_eps(x, 150, cond.null)

        return median_time(batched, repeats), median_time(two_passes, repeats)


def onepass_against_diffusion(args) -> None:
    """``--onepass``: CPU and wall seconds a scan, one-pass completer vs 20-step DPM-Solver (see module doc)."""
    from lidpm_data.drive.confidence import ConfidenceConfig
    from lidpm_model.loader import load_model
    from pipelines.complete import (
        CompleteConfig,
        ScanInput,
        complete_batch,
        default_model_checkpoint,
        default_refine_checkpoint,
        prepare_points,
        scan_seed,
    )

    one = args.onepass_checkpoint or default_model_checkpoint("onepass")
    dif = default_model_checkpoint("diffusion")
    cards = {name: load_model(path).card for name, path in (("onepass", one), ("diffusion", dif))}
    if {c.preset for c in cards.values()} != {"tiny"} or cards["onepass"].kind != "onepass":
        raise SystemExit("--onepass compares a tiny one-pass completer with the bundled tiny diffusion model")
    n_cond = cards["diffusion"].n_cond
    keep_all = ConfidenceConfig(keep="all")  # one completion a scan (the confidence rule's extra sample aside)
    refine = default_refine_checkpoint() if args.with_refine else None
    cfgs = {"onepass": CompleteConfig(checkpoint=one, device=args.device, confidence=keep_all, refine=refine),
            "diffusion": CompleteConfig(checkpoint=dif, device=args.device, steps=20, guidance=6.0,
                                        confidence=keep_all, refine=refine)}
    items = []
    for k in range(args.scenes):
        scan, _ = toy_scene(120_000, seed=2 + k)
        cond, start = prepare_points(scan, cfgs["diffusion"], n_cond, np.random.default_rng(k))
        items.append(ScanInput(("bench", k), f"b{k}", cond, start, scan_seed(0, f"b{k}")))
    cpu: dict[str, list[float]] = {"onepass": [], "diffusion": []}
    wall: dict[str, list[float]] = {"onepass": [], "diffusion": []}
    for name, cfg in cfgs.items():
        complete_batch(items[:1], cfg.model_copy(update={"steps": 1}) if name == "diffusion" else cfg)  # warm-up
        for _ in range(args.repeats):
            for it in items:
                c0, w0 = time.process_time(), time.perf_counter()
                complete_batch([it], cfg)
                cpu[name].append(time.process_time() - c0)
                wall[name].append(time.perf_counter() - w0)
    med = {k: (float(np.median(cpu[k])), float(np.median(wall[k]))) for k in cpu}
    print(f"device {args.device}, torch threads {torch.get_num_threads()}, {args.scenes} toy scenes x "
          f"{args.repeats}, {n_cond} condition / {len(items[0].start)} start points (tiny)"
          + (", each followed by the bundled refine-tiny" if refine else ", unrefined"))
    for k, (c, w) in med.items():
        how = "1 network call" if k == "onepass" else "20 DPM-Solver steps, γ=6 (cond + uncond batched)"
        print(f"{k:9s} ({how}): {c:.3f} CPU s/scan, {w:.3f} wall s/scan")
    print(f"ratio diffusion/onepass: {med['diffusion'][0] / med['onepass'][0]:.1f}x CPU seconds, "
          f"{med['diffusion'][1] / med['onepass'][1]:.1f}x wall seconds (bar: >= 20x)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--onepass", action="store_true", help="one-pass completer vs 20-step DPM-Solver only")
    ap.add_argument("--onepass-checkpoint", default=None, help="with --onepass: a one-pass checkpoint "
                                                               "(default: the bundled one)")
    ap.add_argument("--scenes", type=int, default=3, help="with --onepass: toy scenes")
    ap.add_argument("--with-refine", action="store_true", help="with --onepass: the bundled refinement network "
                                                               "after both (what complete runs by default)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-paper", action="store_true")
    ap.add_argument("--parallel-scans", type=int, default=8,
                    help="scans for the throughput of `complete --scheduler auto` (one single-threaded process per "
                         "core); 0 skips it")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.onepass:
        onepass_against_diffusion(args)
        return
    device = torch.device(args.device)
    from pipelines.complete import CompleteConfig, ScanInput, complete_batch, prepare_points, scan_seed

    print(f"device {device}, torch threads {torch.get_num_threads()}")
    torch.manual_seed(0)
    net = LiDPMNet("tiny").eval()
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "tiny.pt"
        tc = TrainConfig(preset="tiny").resolved()
        save_checkpoint(ckpt, {"format": "lidpm-train-checkpoint", "version": 1, "config": tc.model_dump(),
                               "net_config": net.config.model_dump(), "model": net.state_dict(), "step": 0})
        cfg = CompleteConfig(checkpoint=str(ckpt), device=args.device, n_cond=tc.n_cond)
        scan, _ = toy_scene(120_000, seed=2)
        cond, start = prepare_points(scan, cfg, tc.n_cond, np.random.default_rng(0))
        item = ScanInput(("bench", 0), "bench", cond, start, scan_seed(0, "bench"))
        per_scan = median_time(lambda: complete_batch([item], cfg), args.repeats)
        print(f"tiny completion ({tc.n_cond} cond / {len(start)} start points, 20 DPM-Solver steps, γ=6): "
              f"{per_scan:.2f} s/scan, {per_scan / 20:.3f} s/step")
        from lidpm_model.refine import RefineNet
        from lidpm_model.refine_training import RefineTrainConfig

        rnet = RefineNet("refine-tiny").eval()
        rckpt = Path(tmp) / "refine.pt"
        save_checkpoint(rckpt, {"format": "lidpm-train-checkpoint", "version": 1, "task": "refine",
                                "config": RefineTrainConfig().resolved().model_dump(),
                                "net_config": rnet.config.model_dump(), "model": rnet.state_dict(), "step": 0})
        rcfg = cfg.model_copy(update={"refine": str(rckpt)})
        shares = []

        def refined_scan():
            shares.append(complete_batch([item], rcfg)[0].refine_seconds)

        per_refined = median_time(refined_scan, args.repeats)
        print(f"tiny completion + refine-tiny (6x, {len(start) * 6:,} points out at most): {per_refined:.2f} s/scan "
              f"({per_refined / per_scan:.2f}x the unrefined completion; refinement {np.median(shares):.2f} s)")
        if args.parallel_scans and args.device == "cpu":
            import os

            from pipelines.runner import Runner

            os.environ["OMP_NUM_THREADS"] = "1"  # what `complete --scheduler auto` gives its workers
            items = []
            for k in range(args.parallel_scans):
                sc, _ = toy_scene(120_000, seed=10 + k)
                c, st = prepare_points(sc, cfg, tc.n_cond, np.random.default_rng(k))
                items.append(ScanInput(("bench", k), f"b{k}", c, st, scan_seed(0, f"b{k}")))
            import dask

            workers = os.cpu_count() or 1
            t = time.perf_counter()
            with Runner("processes", workers) as r:
                r.run([dask.delayed(complete_batch, pure=False)([it], cfg) for it in items])
            wall = time.perf_counter() - t
            print(f"tiny completion throughput, {len(items)} scans on {workers} single-threaded processes "
                  f"(worker start-up and model loading included): {wall:.1f} s = {wall / len(items):.2f} s/scan "
                  f"({per_scan / (wall / len(items)):.2f}x one scan at a time)")
    b, two = cfg_pass_ratio(net, 20_000, device, args.repeats)
    print(f"tiny CFG pass at 20K points: batched {b:.3f} s, two passes {two:.3f} s, ratio two/batched "
          f"{two / b:.2f}")
    if not args.skip_paper:
        paper = LiDPMNet("paper").to(device).eval()
        b, two = cfg_pass_ratio(paper, 180_000, device, max(1, args.repeats - 2))
        print(f"paper guided step at 180K points (18K cond): {b:.2f} s (batched); two passes {two:.2f} s; "
              f"ratio two/batched {two / b:.2f}")


if __name__ == "__main__":
    main()
