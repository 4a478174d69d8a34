"""Synthetic world throughput at full density: scans/s of ``generate_world`` against the bare ray cast.

Baseline: casting the sensor's rays at the same poses against a RaycastingScene of the static mesh built
once (open3d/Embree alone). The ratio shows what the rest costs (per-scan scene rebuild with the moving
objects, noise, labels, writing the files).

    .venv/bin/python benchmarks/bench_synth.py [--scans 10] [--sensor hdl64e]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from lidpm_data.formats import kitti
from lidpm_data.sensors import get_sensor
from lidpm_data.sensors.raycast import cast_sensor, make_scene
from lidpm_data.synth import SynthConfig, generate_world, load_truth


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scans", type=int, default=10)
    ap.add_argument("--sensor", default="hdl64e")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cfg = SynthConfig(sequences=["00"], n_scans=args.scans, sensor=args.sensor, seed=args.seed)
    sensor = get_sensor(args.sensor)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        root = generate_world(Path(tmp), cfg)
        t_gen = time.perf_counter() - t0
        seq = kitti.open_sequence(root, "00")
        n_pts = [len(seq.read_scan(i)) for i in range(len(seq))]
        truth = load_truth(root / "sequences" / "00")

        t0 = time.perf_counter()
        scene = make_scene(truth.vertices, truth.triangles)
        for pose in truth.lidar_poses:
            cast_sensor(scene, sensor, pose)
        t_cast = time.perf_counter() - t0

    rays = sensor.n_beams * sensor.n_azimuth
    print(f"sensor {sensor.name}: {sensor.n_beams} x {sensor.n_azimuth} = {rays:,} rays/scan, {args.scans} scans")
    print(f"static mesh: {len(truth.triangles):,} triangles; moving tracks: {len(truth.tracks)}")
    print(f"points/scan: mean {np.mean(n_pts):,.0f}, min {min(n_pts):,}, max {max(n_pts):,}")
    print(f"generate_world (world + scans + files): {t_gen:.2f} s = {args.scans / t_gen:.1f} scans/s")
    print(f"baseline, bare ray cast of the static mesh: {t_cast:.2f} s = {args.scans / t_cast:.1f} scans/s")
    print(f"ratio generate_world / bare cast time: {t_gen / t_cast:.2f}x")


if __name__ == "__main__":
    main()
