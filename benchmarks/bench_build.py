"""Benchmark of ``lidpm-data build`` on a synthetic sequence of full-density HDL-64E scans.

Per stage (raw, map, then crop + sample as a build runs them: one task per scan; or crop and sample
apart): wall time, scans/s, CPU time and peak RSS, each stage in its own process so its peak RSS is its
own. In the same run, the aggregation done LiDiff's way (append each scan, re-quantize the whole map after
each, single process; reference.md §2.4) on the same scans, checked to give the same map, and printed as a
ratio. Also the aggregation's peak RSS for growing prefixes of the
sequence, against the size of the map, to show memory grows with the map and not with the scans, and the ring
recovery's CPU seconds per 100K points on the real frames of ``../shared/data`` (``bench_rings.py``'s table).

    .venv/bin/python benchmarks/bench_build.py                  # 200 scans, --scheduler auto, 2 workers
    .venv/bin/python benchmarks/bench_build.py --scans 250 --scheduler processes
    .venv/bin/python benchmarks/bench_build.py --scans 1800 --stages raw,map  # aggregation at KITTI lengths
    .venv/bin/python benchmarks/bench_build.py --stages raw,map,crop,sample   # crop and sample apart

The world is generated once into ``$LIDPM_CACHE/bench-build-<scans>`` (default ~/.cache/lidpm).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve()
ROOT = HERE.parents[1]


def _rss_mb() -> float:
    """Peak RSS of this process (VmHWM: unlike ru_maxrss it does not inherit the parent's peak across
    fork + exec) or of its largest waited-for child (dask worker processes), in MB."""
    self_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                self_kb = int(line.split()[1])
    except OSError:
        pass
    child_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(self_kb, child_kb) / 1024.0


def _cpu() -> float:
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


# ----------------------------------------------------------------------------- child processes
def child_stage(args) -> dict:
    from pipelines.build import build

    base = _rss_mb()
    t0, c0 = time.perf_counter(), _cpu()
    fused = args.stage == "crop+sample"  # both stages missing: one task per scan (pipelines.build)
    until = "sample" if fused else args.stage
    res = build(args.data, args.store, scheduler=args.scheduler, workers=args.workers, until=until)
    wall, cpu = time.perf_counter() - t0, _cpu() - c0
    rep = [r for r in res.reports if r.stage == until][0]
    assert rep.fused == fused
    return {"stage": args.stage, "wall": wall, "cpu": cpu, "rss_mb": _rss_mb(), "import_rss_mb": base,
            "computed": rep.computed, "stage_seconds": rep.seconds, "points": rep.points}


def child_map_prefix(args) -> dict:
    """The map graph over the first ``args.prefix`` scans, as the build makes it (nothing written)."""
    from lidpm_data.store.build_config import BuildConfig
    from pipelines.build import map_graph, merge_graph
    from pipelines.runner import Runner

    base = _rss_mb()
    _, leaves = map_graph(args.store, "00", list(range(args.prefix)), BuildConfig(), raw_digest="")
    merged = merge_graph([leaf for leaf, _ in leaves], "00")  # the build's leaves and merges; its write left out
    t0 = time.perf_counter()
    with Runner(args.scheduler, args.workers) as r:
        part = r.run([merged])[0]
    return {"prefix": args.prefix, "wall": time.perf_counter() - t0, "rss_mb": _rss_mb(), "import_rss_mb": base,
            "map_points": len(part), "map_mb": part.nbytes / 2**20}


def child_lidiff(args) -> dict:
    """LiDiff's map_from_scans: after every scan, quantize the whole map again (numpy stand-in for
    ``ME.utils.sparse_quantize(map / 0.1, return_index=True)``: floor keys, first index per voxel)."""
    from lidpm_data import geometry as G
    from lidpm_data.store import open_store
    from lidpm_data.store.build_config import BuildConfig

    base = _rss_mb()
    cfg = BuildConfig()
    st = open_store(args.store)
    poses = st.poses("00")
    t0 = time.perf_counter()
    world = np.zeros((0, 3), np.float32)
    labels = np.zeros(0, np.uint16)
    for i in range(st.n_scans("00")):
        pts, raw = st.read_raw("00", i)
        sem = (raw & 0xFFFF).astype(np.uint16)
        keep = G.static_points(pts, sem, cfg.map_min_range)
        world = np.concatenate([world, G.to_world(pts[keep], poses[i])])
        labels = np.concatenate([labels, sem[keep]])
        idx = G.first_per_voxel(G.voxel_keys(world, cfg.map_voxel))
        world, labels = world[idx], labels[idx]
    wall = time.perf_counter() - t0
    ours, our_labels = st.read_map("00")
    o1 = np.lexsort(ours.T[::-1])
    o2 = np.lexsort(world.T[::-1])
    same = bool(np.array_equal(ours[o1], world[o2]) and np.array_equal(our_labels[o1], labels[o2]))
    return {"wall": wall, "rss_mb": _rss_mb(), "import_rss_mb": base, "map_points": len(world), "same_map": same}


def _run_child(kind: str, args, **extra) -> dict:
    cmd = [sys.executable, str(HERE), "--child", kind, "--store", str(args.store), "--data", str(args.data),
           "--scheduler", args.scheduler, "--workers", str(args.workers)]
    for k, v in extra.items():
        cmd += [f"--{k}", str(v)]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"child {kind} failed:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------- driver
def world(n: int) -> Path:
    from lidpm_data.synth import SynthConfig, generate_world
    from pipelines.build import cache_dir

    target = cache_dir() / f"bench-build-{n}"
    if (target / "done").is_file():
        return target
    shutil.rmtree(target, ignore_errors=True)
    t0 = time.perf_counter()
    generate_world(target, SynthConfig(sequences=["00"], n_scans=n, seed=0))
    (target / "done").write_text(f"{time.perf_counter() - t0:.1f} s\n")
    return target


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=200)
    ap.add_argument("--scheduler", default="auto")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--skip-lidiff", action="store_true")
    ap.add_argument("--skip-rings", action="store_true", help="leave out the ring recovery table of the real frames")
    ap.add_argument("--stages", default="raw,map,crop+sample",
                    help="stages to time: raw,map then crop+sample (fused, as a build runs them) or crop,sample "
                         "(one after the other, each reading the previous from the store); raw and map are needed")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--stage", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--prefix", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--store", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--data", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        fn = {"stage": child_stage, "prefix": child_map_prefix, "lidiff": child_lidiff}[args.child]
        print(json.dumps(fn(args)))
        return

    args.data = world(args.scans)
    from lidpm_data.formats import kitti

    seq = kitti.open_sequence(args.data, "00")
    n_points = sum(seq.scan_path(i).stat().st_size // 16 for i in range(len(seq)))
    tmp = Path(tempfile.mkdtemp(prefix="bench-build-"))
    args.store = tmp / "bench.zarr"
    print(f"# build benchmark: {len(seq)} scans, {n_points / len(seq):,.0f} points/scan (HDL-64E, full density), "
          f"scheduler {args.scheduler}, {args.workers} workers, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.1f}")
    rows = []
    for stage in [s for s in ("raw", "map", "crop", "sample", "crop+sample") if s in args.stages.split(",")]:
        r = _run_child("stage", args, stage=stage)
        rows.append(r)
        n = len(seq)
        print(f"{stage:11s} {r['stage_seconds']:7.2f} s  {n / r['stage_seconds']:7.1f} scans/s  "
              f"cpu {r['cpu']:7.1f} s  peak RSS {r['rss_mb']:7.0f} MB (imports {r['import_rss_mb']:.0f} MB)",
              flush=True)
    by = {r["stage"]: r for r in rows}
    if "sample" in by and "crop" in by:
        cs = by["crop"]["stage_seconds"] + by["sample"]["stage_seconds"]
        print(f"crop then sample {len(seq) / cs:.1f} scans/s")
    print(f"map {by['map']['points']:,} points")
    print("aggregation peak RSS by prefix (RSS above imports vs map size):")
    for k in sorted({max(16, args.scans // 4), args.scans // 2, args.scans}):
        r = _run_child("prefix", args, prefix=k)
        print(f"  {k:4d} scans: {r['wall']:6.2f} s, map {r['map_points']:>10,} points ({r['map_mb']:6.1f} MB), "
              f"RSS {r['rss_mb'] - r['import_rss_mb']:7.0f} MB above imports "
              f"({(r['rss_mb'] - r['import_rss_mb']) / max(r['map_mb'], 1e-9):.1f}x the map)", flush=True)
    if not args.skip_lidiff:
        r = _run_child("lidiff", args)
        ours = by["map"]["stage_seconds"]
        print(f"LiDiff way (re-quantize after every scan): {r['wall']:.1f} s, {len(seq) / r['wall']:.2f} scans/s, "
              f"peak RSS {r['rss_mb']:.0f} MB, same map: {r['same_map']}")
        print(f"aggregation speed-up over LiDiff's way: {r['wall'] / ours:.1f}x")
    shutil.rmtree(tmp, ignore_errors=True)
    if not args.skip_rings:  # the raw stage's ring recovery on real point orders (benchmarks/bench_rings.py)
        from bench_rings import DATA, print_table

        print("ring recovery on the real frames with true ring ids (ids removed; CPU s per 100K points):")
        if not print_table(DATA):
            print(f"  none: {DATA} holds no such frames")


if __name__ == "__main__":
    main()
