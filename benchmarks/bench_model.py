"""Benchmark of lidpm_model: sparse 3x3x3 layer, whole networks, a tiny training step.

Measured in one run:

1. One 3x3x3 32->32 submanifold layer at ~20K and ~180K voxels of a dense synthetic surface scene
   (lidpm_model.toy, ~7 neighbours per voxel): kernel-map build (voxelize + map), forward, forward+backward.
   Baseline in the same run: the plain per-offset autograd version (index_select -> mm -> index_add, autograd
   keeps the gathered rows) that dependencies.md §9 measured as fast as MinkowskiEngine 0.5.4 on CPU. If
   MinkowskiEngine is importable the same layer through ME is timed too and reported as a ratio.
2. Whole networks (tiny, paper) on x_t = q_sample(gt, t = 200) of a 20K / 180K-point synthetic scene (the
   noise puts nearly every point in its own voxel, as in training): forward (no grad) and forward+backward,
   conditioned on a scan of N/10 points.
3. The tiny training step at 20K points (lidpm_model.training.train, batch 1): steps per second.
4. Refinement per scan (refine-tiny at 20K points, refine-paper at 180K: the size of each diffusion preset's
   output): the 6x forward (no grad, voxelization included), against the completion it follows, i.e. one
   guided diffusion step of the matching preset (a completion takes 20), as a ratio; and a refine-tiny training
   step (20K in, 40K target, Chamfer loss).

    .venv/bin/python benchmarks/bench_model.py [--device cuda] [--threads 2] [--quick]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from lidpm_model.conv import SubmanifoldConv3d
from lidpm_model.network import LiDPMNet, count_parameters
from lidpm_model.sparse import CENTER_OFFSET, voxelize
from lidpm_model.toy import toy_scene


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device, repeats: int, warmup: int = 1) -> float:
    """Median seconds of ``repeats`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    sync(device)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync(device)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def naive_submanifold(feats: torch.Tensor, kernel: torch.Tensor, kmap) -> torch.Tensor:
    """Baseline: per offset gather -> mm -> index_add with plain autograd."""
    out = feats @ kernel[CENTER_OFFSET]
    for k, rows_in, rows_out in kmap.pairs:
        out = out.index_add(0, rows_out, feats.index_select(0, rows_in) @ kernel[k])
    return out


def scene_points(n_voxels: int, device: torch.device, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A toy scene with about ``n_voxels`` occupied 5 cm voxels (≈1.9 points per voxel)."""
    scan, gt = toy_scene(int(n_voxels * 1.93), seed=seed)
    return torch.from_numpy(scan)[None].to(device), torch.from_numpy(gt)[None].to(device)


def try_minkowski():
    try:
        import MinkowskiEngine as ME  # noqa: N817
    except Exception as exc:  # not installed in the default environment
        return None, f"{type(exc).__name__}: {exc}"
    return ME, None


def bench_layer(n_voxels: int, device: torch.device, repeats: int, me) -> dict:
    _, gt = scene_points(n_voxels, device)
    t_map = timed(lambda: voxelize(gt)[0].manager.submanifold_map(1), device, repeats)
    st, _ = voxelize(gt)
    kmap = st.manager.submanifold_map(1)
    n = st.feats.shape[0]
    conv = SubmanifoldConv3d(32, 32).to(device)
    feats = torch.randn(n, 32, device=device, requires_grad=True)
    x = st.replace(feats)

    def fwd():
        with torch.no_grad():
            conv(x)

    def fwd_bwd():
        conv(x).feats.sum().backward()

    def naive_fwd():
        with torch.no_grad():
            naive_submanifold(feats, conv.kernel, kmap)

    def naive_fwd_bwd():
        naive_submanifold(feats, conv.kernel, kmap).sum().backward()

    row = {"voxels": n, "neighbours": kmap.n_pairs() / n, "map": t_map,
           "fwd": timed(fwd, device, repeats), "fwd_bwd": timed(fwd_bwd, device, repeats),
           "naive_fwd": timed(naive_fwd, device, repeats), "naive_fwd_bwd": timed(naive_fwd_bwd, device, repeats)}
    if me is not None:
        coords = st.coords.int()
        me_conv = me.MinkowskiConvolution(32, 32, kernel_size=3, stride=1, dimension=3).to(device)

        def me_fwd_bwd():
            y = me_conv(me.SparseTensor(feats, coordinates=coords))
            y.F.sum().backward()

        row["me_fwd_bwd"] = timed(me_fwd_bwd, device, repeats)
    return row


def bench_net(preset: str, n_points: int, device: torch.device, repeats: int) -> dict:
    """Both networks on x_t = q_sample(gt, t=200) of an n-point toy scene, conditioned on n/10 scan points."""
    from lidpm_model.diffusion import q_sample

    torch.manual_seed(0)
    net = LiDPMNet(preset).to(device)
    scan, gt = toy_scene(n_points, seed=1)
    scan, gt = torch.from_numpy(scan)[None].to(device), torch.from_numpy(gt)[None].to(device)
    t = torch.tensor([200], device=device)
    x = q_sample(gt, t, torch.randn_like(gt))
    n_vox = voxelize(x)[0].feats.shape[0]

    def fwd():
        with torch.no_grad():
            net(x, t, scan)

    def fwd_bwd():
        net.zero_grad(set_to_none=True)
        ((net(x, t, scan) - 1.0) ** 2).mean().backward()

    return {"preset": preset, "params": count_parameters(net), "points": gt.shape[1], "voxels": n_vox,
            "fwd": timed(fwd, device, repeats), "fwd_bwd": timed(fwd_bwd, device, repeats)}


def bench_train_steps(device: torch.device, steps: int) -> dict:
    from lidpm_model.training import TrainConfig, train

    scan, gt = toy_scene(20_000, seed=2)
    times: list[float] = []
    cfg = TrainConfig(preset="tiny", max_steps=steps + 2, n_points=20_000, n_cond=2_000, device=str(device),
                      checkpoint_every=10_000)
    t0 = time.perf_counter()
    train(cfg, [(scan, gt)] * 4, callback=lambda p: times.append(p.seconds))
    wall = time.perf_counter() - t0
    per_step = statistics.median(times[2:])
    return {"steps": len(times), "median_step": per_step, "steps_per_s": 1.0 / per_step, "wall": wall}


def bench_refine(preset: str, n_points: int, device: torch.device, repeats: int) -> dict:
    """The refinement forward on a jittered n-point toy scene, and one guided step of the matching diffusion net."""
    from lidpm_model.refine import RefineNet

    torch.manual_seed(0)
    net = RefineNet(f"refine-{preset}").to(device).eval()
    scan, gt = toy_scene(n_points, seed=3)
    x = torch.from_numpy(gt)[None].to(device)
    x = x + (0.1 * torch.randn_like(x)).clamp(-0.3, 0.3)
    diff = LiDPMNet(preset).to(device).eval()
    with torch.no_grad():
        cond = diff.encode_condition(torch.from_numpy(scan)[None].to(device))

        def refine():
            net(x)

        def step():
            diff.predict_eps(x, 150, cond, guidance=6.0)

        return {"preset": f"refine-{preset}", "params": count_parameters(net), "points": n_points,
                "out": n_points * net.up_factor, "refine": timed(refine, device, repeats),
                "step": timed(step, device, repeats)}


def bench_refine_train(device: torch.device, steps: int) -> float:
    from lidpm_model.refine_training import RefineTrainConfig, train_refine

    scan, gt = toy_scene(180_000, seed=4, n_scan=18_000)
    times: list[float] = []
    cfg = RefineTrainConfig(max_steps=steps + 2, device=str(device), checkpoint_every=10_000)
    train_refine(cfg, [(scan, gt)] * 4, callback=lambda p: times.append(p.seconds))
    return statistics.median(times[2:])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="small sizes only (smoke run)")
    ap.add_argument("--skip-paper-180k", action="store_true", help="skip the paper net at 180K voxels")
    ap.add_argument("--refine-only", action="store_true", help="only part 4 (the refinement network)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    me, me_why = try_minkowski()
    print(f"device {device}, torch {torch.__version__}, threads {torch.get_num_threads()}")
    print("MinkowskiEngine: " + ("importable, timed in the same run" if me else f"not importable ({me_why}); "
                                  "baseline = per-offset autograd (≈ ME on CPU per dependencies.md §9)"))
    sizes = [20_000] if args.quick else [20_000, 180_000]
    if args.refine_only:
        bench_refine_part(args, device)
        return

    print("\n| layer 3x3x3 32->32 | voxels | nbrs/voxel | map build | fwd | fwd+bwd | baseline fwd | "
          "baseline fwd+bwd | fwd+bwd ratio (baseline / ours) |" + (" ME fwd+bwd | ME / ours |" if me else ""))
    print("|---|---|---|---|---|---|---|---|---|" + ("---|---|" if me else ""))
    for n in sizes:
        r = bench_layer(n, device, args.repeats, me)
        line = (f"| ~{n // 1000}K | {r['voxels']:,} | {r['neighbours']:.1f} | {r['map'] * 1e3:.1f} ms | "
                f"{r['fwd'] * 1e3:.1f} ms | {r['fwd_bwd'] * 1e3:.1f} ms | {r['naive_fwd'] * 1e3:.1f} ms | "
                f"{r['naive_fwd_bwd'] * 1e3:.1f} ms | {r['naive_fwd_bwd'] / r['fwd_bwd']:.2f}x |")
        if me:
            line += f" {r['me_fwd_bwd'] * 1e3:.1f} ms | {r['me_fwd_bwd'] / r['fwd_bwd']:.2f}x |"
        print(line, flush=True)

    print("\n| network | params | points | voxels | fwd (no grad) | fwd+bwd |")
    print("|---|---|---|---|---|---|")
    for preset in ("tiny", "paper"):
        for n in sizes:
            heavy = preset == "paper" and n > 100_000
            if heavy and args.skip_paper_180k:
                continue
            r = bench_net(preset, n, device, 1 if heavy and device.type == "cpu" else args.repeats)
            print(f"| {preset} | {r['params']:,} | {r['points']:,} | {r['voxels']:,} | {r['fwd']:.3f} s | "
                  f"{r['fwd_bwd']:.3f} s |", flush=True)

    r = bench_train_steps(device, 3 if args.quick else 10)
    print(f"\ntiny training step, 20,000 points / 2,000 condition points, batch 1: median {r['median_step']:.3f} s "
          f"= {r['steps_per_s']:.2f} steps/s ({r['steps']} steps, {r['wall']:.1f} s wall incl. setup)")
    bench_refine_part(args, device)


def bench_refine_part(args, device: torch.device) -> None:
    print("\n| refinement per scan | params | points in | points out | refine (no grad) | one guided diffusion "
          "step, same size | refine / step |")
    print("|---|---|---|---|---|---|---|")
    for preset, n in (("tiny", 20_000), ("paper", 180_000)):
        if preset == "paper" and (args.quick or args.skip_paper_180k):
            continue
        r = bench_refine(preset, n, device, 1 if preset == "paper" and device.type == "cpu" else args.repeats)
        print(f"| {r['preset']} | {r['params']:,} | {r['points']:,} | {r['out']:,} | {r['refine']:.3f} s | "
              f"{r['step']:.3f} s | {r['refine'] / r['step']:.2f} |", flush=True)
    t = bench_refine_train(device, 2 if args.quick else 5)
    print(f"\nrefine-tiny training step, 20,000 points in, 40,000 target, 120,000 out, batch 1: median {t:.3f} s")
    print(f"load average at the end: {np.round(__import__('os').getloadavg(), 2).tolist()}")


if __name__ == "__main__":
    main()
