"""Benchmark: what one scan costs with the official models' size (paper preset, 18K / 180K points).

Measured in one run on a real scan (LiDiff's test scan ``000123.ply`` from ``../shared/data/LiDiff`` when
present, else a synthetic HDL-64E scan), with untrained networks of the released sizes (speed does not depend on the
weights, so this is the cost of completing with the imported official files):

1. LiDPM (InstanceNorm, 32.7 M parameters) through ``pipelines.complete.complete_batch`` (what ``complete``
   runs): preprocessing (range filter, FPS 18K, ground disc, × 10; also the trivial alternative a user has, the
   scan's own FPS × 10), then ``--steps`` guided DPM-Solver++ steps (γ = 6), each a batched cond + uncond forward
   at 180K points; per scan = preprocessing + 20 × the mean step (the first includes model load and encoding).
2. LiDiff (BatchNorm, same size): ``--lidiff-steps`` guided steps of LiDiff's loop; per scan 50 × the step.
3. LiDiff's refinement network (21.7 M parameters): one forward over 180K points (-> 1.08M): the start cloud
   with 10 cm noise, as many distinct voxels as a completion has (the start cloud itself has only the 18K of
   its FPS sample). ``--steps 0 --lidiff-steps 0`` runs this part alone.

Both wall-clock and process CPU seconds are printed: on a shared machine the CPU seconds (one thread) are the
cost of the work, the wall-clock seconds include the time other processes held the cores.

    OMP_WAIT_POLICY=PASSIVE nice .venv/bin/python benchmarks/bench_upstream.py [--threads 1] [--device cpu]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from paper_size import load_scan, paper_checkpoint


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--steps", type=int, default=20, help="LiDPM steps to run (20 = a whole completion; 0 skips)")
    ap.add_argument("--lidiff-steps", type=int, default=2, help="LiDiff steps to time (0 skips LiDiff)")
    ap.add_argument("--skip-refine", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from pipelines.complete import CompleteConfig, ScanInput, complete_batch, prepare_points, scan_seed

    scan, source = load_scan()
    print(f"device {args.device}, torch threads {torch.get_num_threads()}, scan {source} ({len(scan)} points)")
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = paper_checkpoint(Path(tmp), "instance", "lidpm")
        cfg = CompleteConfig(checkpoint=ckpt, device=args.device, n_cond=18_000, steps=max(1, args.steps))
        w, c = time.perf_counter(), time.process_time()
        cond, start = prepare_points(scan, cfg, 18_000, np.random.default_rng(0))
        pre = (time.perf_counter() - w, time.process_time() - c)
        print(f"preprocessing = the no-model baseline (range filter, exact FPS 18K, disc, x10 = {len(start)} points): "
              f"{pre[0]:.1f} s wall, {pre[1]:.1f} CPU s", flush=True)
        item = ScanInput(("bench", 0), "bench", cond, start, scan_seed(0, "bench"))
        if not args.steps:
            cfg = None
        stamps: list[tuple[float, float]] = []

        def tick(i: int, n: int) -> None:
            stamps.append((time.perf_counter(), time.process_time()))
            print(f"  step {i}/{n}: {stamps[-1][0] - (stamps[-2][0] if len(stamps) > 1 else w0):.1f} s wall, "
                  f"{stamps[-1][1] - (stamps[-2][1] if len(stamps) > 1 else c0):.1f} CPU s", flush=True)

        w0, c0 = time.perf_counter(), time.process_time()
        if cfg is not None:
            complete_batch([item], cfg, on_step=tick)
        wall = np.diff([w0, *[s[0] for s in stamps]])
        cpu = np.diff([c0, *[s[1] for s in stamps]])
        step_w, step_c = (float(np.mean(wall)), float(np.mean(cpu))) if stamps else (0.0, 0.0)  # step 1: + load
        scan_w = pre[0] + 20 * step_w
        scan_c = pre[1] + 20 * step_c
        if stamps:
            print(f"LiDPM paper, guided DPM-Solver++ step at 180K points (mean of {len(cpu)}, the first with model "
                  f"load and encoding): {step_w:.1f} s wall, {step_c:.1f} CPU s")
            print(f"LiDPM paper per scan ({'measured' if args.steps == 20 else f'{args.steps} steps measured'}, "
                  f"20 steps): {scan_w:.0f} s wall, {scan_c:.0f} CPU s = {scan_c / pre[1]:.0f}x the no-model "
                  f"baseline")
        if args.lidiff_steps:
            ckpt_bn = paper_checkpoint(Path(tmp), "batch", "lidiff")
            cfg_bn = CompleteConfig(checkpoint=ckpt_bn, device=args.device, n_cond=18_000, steps=args.lidiff_steps,
                                    disc_points=0)
            c2, s2 = prepare_points(scan, cfg_bn, 18_000, np.random.default_rng(0))
            marks: list[float] = []
            c1 = time.process_time()
            complete_batch([ScanInput(("bench", 1), "b1", c2, s2, 1)], cfg_bn,
                           on_step=lambda i, n: marks.append(time.process_time()))
            st = np.diff([c1, *marks])
            step = float(np.mean(st))
            print(f"LiDiff paper: guided step {step:.1f} CPU s (of {args.lidiff_steps} measured) -> 50 steps "
                  f"{50 * step:.0f} CPU s per scan (+ preprocessing)")
    if not args.skip_refine:
        from lidpm_model.refine import RefineNet

        torch.manual_seed(0)
        net = RefineNet("refine-paper").to(args.device).eval()
        noisy = start + 0.1 * np.random.default_rng(1).standard_normal(start.shape).astype(np.float32)
        pts = torch.from_numpy(noisy)[None].to(args.device)
        with torch.no_grad():
            t, c = time.perf_counter(), time.process_time()
            up = net(pts)
            dt, dc = time.perf_counter() - t, time.process_time() - c
        print(f"LiDiff refinement (21.7 M parameters) of {pts.shape[1]} points -> {up.shape[1]}: {dt:.1f} s wall, "
              f"{dc:.1f} CPU s")


if __name__ == "__main__":
    main()
