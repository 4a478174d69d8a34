"""Reader speed: lidpm's own .ply / .pcd decoders (``lidpm_data.formats.plypcd``) against open3d's reader on the same
files, every format open3d writes (ply binary / ascii, pcd binary / ascii / binary_compressed), and that both
read the same points.

    python benchmarks/bench_readers.py [--points 120000] [--repeats 5]

Prints one line per format: median seconds per read (lidpm, open3d), their ratio, points per second, and
whether the clouds are equal.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=120_000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    import open3d as o3d

    from lidpm_data.formats.pointio import read_cloud

    rng = np.random.default_rng(0)
    n = args.points
    pcd = o3d.t.geometry.PointCloud()
    pcd.point.positions = o3d.core.Tensor(rng.normal(0, 20, (n, 3)).astype(np.float32))
    pcd.point.intensity = o3d.core.Tensor(rng.random((n, 1)).astype(np.float32))
    pcd.point.ring = o3d.core.Tensor(rng.integers(0, 64, (n, 1)).astype(np.int32))
    pcd.point.label = o3d.core.Tensor(rng.integers(0, 1 << 20, (n, 1)).astype(np.int32))
    with tempfile.TemporaryDirectory() as tmp:
        for name, suffix, kw in (("ply binary", ".ply", {}), ("ply ascii", ".ply", {"write_ascii": True}),
                                 ("pcd binary", ".pcd", {}), ("pcd ascii", ".pcd", {"write_ascii": True}),
                                 ("pcd binary_compressed", ".pcd", {"compressed": True})):
            path = Path(tmp) / f"{name.replace(' ', '_')}{suffix}"
            o3d.t.io.write_point_cloud(str(path), pcd, **kw)
            ours = median_time(lambda p=path: read_cloud(p), args.repeats)
            theirs = median_time(lambda p=path: o3d.t.io.read_point_cloud(str(p)), args.repeats)
            same = np.array_equal(read_cloud(path).xyz, o3d.t.io.read_point_cloud(str(path)).point.positions.numpy())
            print(f"{name:22s} {n:,} points: lidpm {ours * 1000:7.1f} ms, open3d {theirs * 1000:7.1f} ms "
                  f"(lidpm / open3d {ours / theirs:5.2f}), lidpm {n / ours / 1e6:5.2f} M points/s; "
                  f"same points: {same}", flush=True)


if __name__ == "__main__":
    main()
