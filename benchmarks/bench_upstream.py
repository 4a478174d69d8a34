"""Benchmark: what one scan costs with the official models' size (paper preset, 18K / 180K points).

Measured in one run on a real scan (LiDiff's test scan ``000123.ply`` from ``../shared/data/LiDiff`` when
present, else a synthetic scene), with untrained networks of the released sizes (speed does not depend on the
weights, so this is the cost of completing with the imported official files):

1. LiDPM (InstanceNorm, 32.7 M parameters): a whole completion through ``pipelines.complete.complete_batch``
   (range filter, FPS 18K, ground disc, 20 DPM-Solver++ steps with γ = 6, post-processing): seconds per scan and
   per step. Baseline: the trivial alternative, the scan's own 18K FPS × 10 (preprocessing only).
2. LiDiff (BatchNorm, same size): ``--lidiff-steps`` guided steps of LiDiff's loop, s/step, and 50 × that.
3. LiDiff's refinement network (21.7 M parameters): one forward over the 180K-point completion.

    OMP_WAIT_POLICY=PASSIVE nice .venv/bin/python benchmarks/bench_upstream.py [--threads 1] [--device cpu]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

SCAN = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "LiDiff" / "lidiff" / "Datasets" / "test" / \
    "000123.ply"


def _checkpoint(tmp: Path, norm: str, formulation: str) -> str:
    from lidpm_model.checkpoint import save_checkpoint
    from lidpm_model.network import LiDPMNet, NetConfig
    from lidpm_model.training import TrainConfig

    torch.manual_seed(0)
    net = LiDPMNet(NetConfig(preset="paper", cr=1.0, norm=norm)).eval()
    tc = TrainConfig(preset="paper", formulation=formulation).resolved()
    path = tmp / f"paper_{norm}.pt"
    save_checkpoint(path, {"format": "lidpm-train-checkpoint", "version": 1, "config": tc.model_dump(),
                           "net_config": net.config.model_dump(), "model": net.state_dict(), "step": 0})
    return str(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--lidiff-steps", type=int, default=2, help="LiDiff steps to time (0 skips LiDiff)")
    ap.add_argument("--skip-refine", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from pipelines.complete import CompleteConfig, ScanInput, complete_batch, prepare_points, scan_seed

    if SCAN.is_file():
        import open3d as o3d

        scan = np.asarray(o3d.io.read_point_cloud(str(SCAN)).points, dtype=np.float32)
        source = SCAN.name
    else:
        from lidpm_model.toy import toy_scene

        scan = toy_scene(120_000, seed=2)[0] * 12.0
        source = "toy scene (x12)"
    print(f"device {args.device}, torch threads {torch.get_num_threads()}, scan {source} ({len(scan)} points)")
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = _checkpoint(Path(tmp), "instance", "lidpm")
        cfg = CompleteConfig(checkpoint=ckpt, device=args.device, n_cond=18_000, steps=20)
        t = time.perf_counter()
        cond, start = prepare_points(scan, cfg, 18_000, np.random.default_rng(0))
        t_pre = time.perf_counter() - t
        print(f"baseline (no model): range filter + FPS 18K + disc + x10 = {len(start)} points: {t_pre:.2f} s")
        item = ScanInput(("bench", 0), "bench", cond, start, scan_seed(0, "bench"))
        stamps: list[float] = []
        t = time.perf_counter()
        out = complete_batch([item], cfg, on_step=lambda i, n: stamps.append(time.perf_counter()))
        per_scan = time.perf_counter() - t + t_pre
        steps = np.diff([t, *stamps])
        print(f"LiDPM paper completion (20 DPM-Solver++ steps, γ = 6): {per_scan:.1f} s/scan "
              f"(model load + encode + steps; median step {np.median(steps):.1f} s, first {steps[0]:.1f} s), "
              f"{len(out[0].points)} points out, {per_scan / t_pre:.0f}x the baseline")
        if args.lidiff_steps:
            ckpt_bn = _checkpoint(Path(tmp), "batch", "lidiff")
            cfg_bn = CompleteConfig(checkpoint=ckpt_bn, device=args.device, n_cond=18_000, steps=args.lidiff_steps,
                                    disc_points=0)
            c2, s2 = prepare_points(scan, cfg_bn, 18_000, np.random.default_rng(0))
            stamps = []
            t = time.perf_counter()
            complete_batch([ScanInput(("bench", 1), "b1", c2, s2, 1)], cfg_bn,
                           on_step=lambda i, n: stamps.append(time.perf_counter()))
            st = np.diff([t, *stamps])
            print(f"LiDiff paper: {args.lidiff_steps} guided steps, median {np.median(st):.1f} s/step -> "
                  f"50 steps ≈ {50 * np.median(st):.0f} s/scan (extrapolated from the measured steps)")
    if not args.skip_refine:
        from lidpm_model.refine import RefineNet

        torch.manual_seed(0)
        net = RefineNet("refine-paper").to(args.device).eval()
        pts = torch.from_numpy(np.ascontiguousarray(start))[None].to(args.device)
        with torch.no_grad():
            t = time.perf_counter()
            up = net(pts)
            dt = time.perf_counter() - t
        print(f"LiDiff refinement (21.7 M parameters) of {pts.shape[1]} points -> {up.shape[1]}: {dt:.1f} s")


if __name__ == "__main__":
    main()
