"""Resimulation speed from a 180K-point cloud (the size of a LiDPM completion), on the CPUs of this machine.

The cloud: 180K points drawn from the aggregated static map of a synthetic sequence, cropped to 50 m around one
scan pose (dense near the street, like a completion). Target sensor hdl32e (32 x 1084 rays). Timed:

* ``zbuffer`` at the default surfel radius and at radius 0 (plain projection, the baseline of the splatting cost);
* ``raycast`` with ball pivoting (default) and Poisson, with the share of meshing inside it;
* ``exact mesh``: ray casting the synthetic world's own mesh (Embree alone, the floor of any ray casting).

Targets (issue 5): zbuffer >= 20 scans/s, raycast <= 2 s per scan. Run::

    .venv/bin/python benchmarks/bench_resample.py [--repeat 20] [--sensor hdl32e]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lidpm_data.formats import kitti  # noqa: E402
from lidpm_data.sensors import get_sensor  # noqa: E402
from lidpm_data.sensors.resample import cast_mesh, raycast, reconstruct_mesh, zbuffer  # noqa: E402
from lidpm_data.synth import SynthConfig, generate_world, load_truth  # noqa: E402


def _cloud(n_points: int, scans: int) -> tuple[np.ndarray, np.ndarray, object]:
    with tempfile.TemporaryDirectory(prefix="bench_resample_") as tmp:
        root = generate_world(Path(tmp) / "w", SynthConfig(sequences=["00"], n_scans=scans, seed=0))
        truth = load_truth(root / "sequences" / "00")
        seq = kitti.open_sequence(root, "00")
        parts = []
        for i in range(len(seq)):
            pts, lab = seq.read(i)
            p = truth.lidar_poses[i]
            keep = (lab & 0xFFFF) < 252
            parts.append(pts[keep, :3].astype(np.float64) @ p[:3, :3].T + p[:3, 3])
        world = np.concatenate(parts)
        pose = truth.lidar_poses[scans // 2]
        inv = np.linalg.inv(pose)
        local = world @ inv[:3, :3].T + inv[:3, 3]
        local = local[np.linalg.norm(local, axis=1) < 50.0]
        pick = np.random.default_rng(0).choice(len(local), n_points, replace=False)
        return local[pick].astype(np.float32), pose, truth


CPU: dict[str, float] = {}


def _time(fn, repeat: int, key: str | None = None) -> tuple[float, float]:
    """Median and best wall seconds; the median CPU seconds (all threads of this process) go to CPU[key]."""
    fn()  # warm caches (ray tables, lookups, open3d)
    ts, cs = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    if key is not None:
        CPU[key] = float(np.median(cs))
    return float(np.median(ts)), float(np.min(ts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=180_000)
    ap.add_argument("--scans", type=int, default=20, help="synthetic scans aggregated into the source map")
    ap.add_argument("--sensor", default="hdl32e")
    ap.add_argument("--repeat", type=int, default=20, help="z-buffer repetitions (raycast: a quarter, >= 3)")
    args = ap.parse_args()

    sensor = get_sensor(args.sensor)
    xyz, pose, truth = _cloud(args.points, args.scans)
    rep_rc = max(3, args.repeat // 4)
    print(f"cloud {len(xyz):,} points, sensor {sensor.name} ({sensor.n_beams} x {sensor.n_azimuth} rays), "
          f"{os.cpu_count()} CPUs")

    rows = []
    zb = "zbuffer (surfel 0.05 m)"
    zb_med, zb_min = _time(lambda: zbuffer(xyz, sensor), args.repeat, zb)
    rows.append((zb, zb_med, zb_min, len(zbuffer(xyz, sensor))))
    z0 = "zbuffer (radius 0, projection)"
    z0_med, z0_min = _time(lambda: zbuffer(xyz, sensor, surfel_radius=0.0), args.repeat, z0)
    rows.append((z0, z0_med, z0_min, len(zbuffer(xyz, sensor, surfel_radius=0.0))))
    rc = "raycast (ball pivoting, voxel 0.2)"
    rc_med, rc_min = _time(lambda: raycast(xyz, sensor), rep_rc, rc)
    rows.append((rc, rc_med, rc_min, len(raycast(xyz, sensor))))
    me = "  of which reconstruct_mesh"
    mesh_med, _ = _time(lambda: reconstruct_mesh(xyz, voxel_size=0.2), rep_rc, me)
    rows.append((me, mesh_med, float("nan"), 0))
    rp = "raycast (Poisson depth 9, voxel 0.2)"
    rp_med, rp_min = _time(lambda: raycast(xyz, sensor, mesh="poisson"), rep_rc, rp)
    rows.append((rp, rp_med, rp_min, len(raycast(xyz, sensor, mesh="poisson"))))
    ex = "exact mesh cast (Embree only)"
    ex_med, ex_min = _time(lambda: cast_mesh(truth.vertices, truth.triangles, sensor, pose=pose), args.repeat, ex)
    rows.append((ex, ex_med, ex_min, len(cast_mesh(truth.vertices, truth.triangles, sensor, pose=pose))))

    print("\n| method | s per scan (median) | best | scans/s (median) | CPU s per scan | points out |")
    print("|---|---|---|---|---|---|")
    for name, med, best, n in rows:
        rate = "" if name.startswith("  ") else f"{1.0 / med:.1f}"
        print(f"| {name} | {med:.4f} | {best:.4f} | {rate} | {CPU[name]:.4f} | {n:,} |")
    print(f"\nratios (same run): zbuffer / projection time {zb_med / z0_med:.2f}; raycast / zbuffer time "
          f"{rc_med / zb_med:.0f}; meshing share of raycast {mesh_med / rc_med:.0%}; raycast / exact-mesh cast "
          f"{rc_med / ex_med:.0f}")
    print(f"targets: zbuffer >= 20 scans/s: {'met' if 1 / zb_med >= 20 else 'MISSED'} ({1 / zb_med:.1f}); "
          f"raycast <= 2 s: {'met' if rc_med <= 2 else 'MISSED'} ({rc_med:.2f} s)")


if __name__ == "__main__":
    main()
