"""Measured ray drop (issue 30 item 4): does resimulating a drive's own sensor with the measured ray drop give the
real scans' per-ring point counts?

Two real drives, each measured on some scans and compared on others (held out):

* **SFND** (22 real KITTI HDL-64E scans, ring by ring): the sensor is measured as ``lidpm-data sensors --from``
  measures it (:func:`lidpm_data.sensors.measure.measure_sensor`: beams, laser heights, columns = the lasers'
  firings per turn, ~2157, where the median azimuth step says 2005) on the ``--measure-on`` scans, its ray drop
  measured (:func:`measure_ray_drop`) on their range images (one cell per firing); the comparison runs on the
  others. The source is the build store's scene of each held-out scan (``lidpm-data build DRIVE STORE --poses
  kiss-icp``, built once into ``--work``; the scene is what ``resample STORE --stage scene`` resimulates), and,
  as the raw alternative, the scan's own points (stage raw). ``--columns 2005 --no-spread``: the nominal grid.
* **Ouster OS1-128** (3 real frames with poses): the sensor is the recording's beam altitudes at 1024 columns; the
  ray drop is measured on frames 0 and 1 (their organized range images), the comparison runs on frame 2,
  resimulated from a scene of all three frames in frame 2's sensor frame (the raw alternative: frame 2 alone).

Per ring, the ratio of resimulated to real points summed over the held-out scans, for: no drop, a uniform drop at
the measured mean rate, and the measured model (ring x range x incidence). The real count is the scan's points
per ring (SFND: also the occupied cells of its range image). Run::

    .venv/bin/python benchmarks/bench_raydrop.py                 # both drives (~2 min with the build)
    .venv/bin/python benchmarks/bench_raydrop.py --only sfnd --measure-on 11-21   # the other split
    .venv/bin/python benchmarks/bench_raydrop.py --only ouster --per-ring
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("OMP_NUM_THREADS", "1")

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SFND = "SFND_Lidar_Obstacle_Detection/src/sensors/data/pcd/data_1"
OUSTER = "ouster/OS-1-128_v2.3.0_1024x10_lb_n3"


def _summary(name: str, ratio: np.ndarray) -> str:
    ok = np.isfinite(ratio)
    dev = np.abs(ratio[ok] - 1.0)
    return (f"  {name:<26} rings within 10 %: {int((dev <= 0.10).sum()):3d}/{int(ok.sum())}   "
            f"median |r-1| {np.median(dev):.3f}   worst |r-1| {dev.max():.3f}   "
            f"ratio range {ratio[ok].min():.3f}-{ratio[ok].max():.3f}")


def _report(title: str, real: dict[str, np.ndarray], resim: dict[str, np.ndarray], per_ring: bool,
            min_real: int) -> None:
    print(f"\n== {title}")
    for rname, r in real.items():
        print(f" against real {rname} ({int(r.sum()):,} in all; rings with fewer than {min_real} left out)")
        for name, c in resim.items():
            ratio = np.where(r >= min_real, c / np.maximum(r, 1), np.nan)
            tot = c.sum() / r.sum()
            print(_summary(name, ratio) + f"   total {tot:.3f}")
    if per_ring:
        names = list(resim)
        head = " ".join(f"{rn:>7} " + " ".join(f"{n[:14]:>14}" for n in names) for rn in real)
        print(f"  ring(row) {head}")
        n_rows = len(next(iter(real.values())))
        for k in range(n_rows):
            cols = " ".join(f"{int(r[k]):7d} " + " ".join(f"{resim[n][k] / max(r[k], 1):14.3f}" for n in names)
                            for r in real.values())
            print(f"  {n_rows - 1 - k:4d}({k:3d}) {cols}")


def _variants(sensor) -> list[tuple[str, object, object]]:
    """(name, ray drop, sensor): none, uniform at the measured mean, the measured table without its blocked
    cells, the whole measured model."""
    from lidpm_data.sensors.raydrop import with_ray_drop

    model = sensor.ray_drop
    table_only = with_ray_drop(sensor, model.model_copy(update={"blocked": None, "n_azimuth": None}))
    return [("no drop", 0.0, sensor), (f"uniform {model.mean_drop:.4f}", model.mean_drop, sensor),
            ("measured, no blocked", "measured", table_only), ("measured model", "measured", sensor)]


def _rows(res, n: int) -> np.ndarray:
    return np.bincount(res.row, minlength=n).astype(np.int64)


def bench_sfnd(args) -> None:
    from lidpm_data.drive.rings import recover_rings
    from lidpm_data.formats.pointio import read_cloud
    from lidpm_data.sensors.measure import measure_sensor
    from lidpm_data.sensors.raydrop import image_from_points, measure_ray_drop
    from lidpm_data.sensors.resample import ResampleConfig, resample
    from lidpm_data.sensors.spec import Sensor
    from pipelines.resampling import _for_origin, plan_inputs, scan_seed

    drive = args.shared / SFND
    files = sorted(drive.glob("*.pcd"))
    clouds = [read_cloud(f).xyz for f in files]
    measure = _span(args.measure_on, len(files))
    held = [i for i in range(len(files)) if i not in measure]
    # the sensor as `lidpm-data sensors --from` measures it (beams, firings per turn), on the measured scans only
    base = measure_sensor(((clouds[i], None) for i in measure), name="sfnd-hdl64e").sensor
    if args.columns:
        base = Sensor(**{**base.model_dump(), "n_azimuth": args.columns})
    h, w = base.n_beams, base.n_azimuth
    spread = not args.no_spread
    scans = []
    for i in measure:
        rings = recover_rings(clouds[i])
        scans.append(image_from_points(clouds[i], rings.row, h, w, spread=spread))
    model = measure_ray_drop(scans, source=f"{SFND} scans {measure[0]}-{measure[-1]}")
    sensor = Sensor(**{**base.model_dump(), "ray_drop": model})
    args.work.mkdir(parents=True, exist_ok=True)
    (args.work / "sfnd-hdl64e.yaml").write_text(_yaml(sensor))
    print(f"SFND: sensor {h} rings x {w} columns; ray drop measured on scans {measure[0]}-{measure[-1]}: "
          f"{model.rays:,} rays, {model.drops:,} drops (mean {model.mean_drop:.4f}); incidence factors "
          f"{model.incidence_factor}; held out: scans {held[0]}-{held[-1]}")
    store = args.work / "sfnd.zarr"
    if not (store / "zarr.json").is_file():
        print(f"building {store} (kiss-icp poses) ...", flush=True)
        subprocess.run([sys.executable, "-m", "pipelines", "build", str(drive), str(store), "--poses", "kiss-icp"],
                       check=True, stdout=subprocess.DEVNULL)
    real_pts = np.zeros(h, np.int64)
    real_cells = np.zeros(h, np.int64)
    for i in held:
        rings = recover_rings(clouds[i])
        if rings.beams.n_beams != h:
            raise SystemExit(f"scan {i}: {rings.beams.n_beams} rings, the sensor {h}")
        real_pts += np.bincount(rings.row[rings.row >= 0], minlength=h)
        img = image_from_points(clouds[i], rings.row, h, w, spread=spread)
        real_cells += (~np.isnan(img[..., 0])).sum(axis=1)
    for stage in ("scene", "raw"):
        plan = plan_inputs(str(store), ["00"], stage, None)[0]
        counts: dict[str, np.ndarray] = {}
        for i in held:
            xyz, inten, lab, secondary, _tags = _for_origin(plan.scans[i].load, True)()
            for name, drop, target in _variants(sensor):
                cfg = ResampleConfig(ray_drop=drop, seed=args.seed)
                res = resample(xyz, target, cfg, intensity=inten, seed=scan_seed(args.seed, "00", i),
                               secondary=secondary)
                counts[name] = counts.get(name, np.zeros(h, np.int64)) + _rows(res, h)
        _report(f"SFND HDL-64E, {len(held)} held-out scans, resimulated from the {stage}" +
                (" (the raw alternative: the scan alone)" if stage == "raw" else " (store's scene)"),
                {"points": real_pts, "cells": real_cells}, counts, args.per_ring, args.min_real)


def _span(text: str, n: int) -> list[int]:
    """Scan indices of ``A-B`` (inclusive) or ``A,B,C``."""
    if "-" in text:
        a, b = (int(v) for v in text.split("-"))
        out = list(range(a, b + 1))
    else:
        out = [int(v) for v in text.split(",")]
    if not out or min(out) < 0 or max(out) >= n:
        raise SystemExit(f"--measure-on {text}: scans 0-{n - 1} exist")
    return out


def _yaml(sensor) -> str:
    import yaml

    return yaml.safe_dump(sensor.model_dump(mode="json"), sort_keys=False, width=200)


def bench_ouster(args) -> None:
    from lidpm_data.sensors.raydrop import measure_ray_drop
    from lidpm_data.sensors.resample import ResampleConfig, resample
    from lidpm_data.sensors.spec import Sensor

    root = args.shared / OUSTER
    z = np.load(f"{root}_decoded.npz")
    poses = np.loadtxt(f"{root}_poses_kitti.txt").reshape(-1, 3, 4)
    pose = np.tile(np.eye(4), (len(poses), 1, 1))
    pose[:, :3] = poses
    imgs = []
    for k in range(3):
        img = z[f"frame{k}_xyz"].astype(np.float64)
        img[z[f"frame{k}_range_mm"] == 0] = np.nan
        imgs.append(img)
    h, w = imgs[0].shape[:2]
    model = measure_ray_drop(imgs[:2], source=f"{OUSTER} frames 0-1")
    sensor = Sensor(name="os1-128-recorded", elevation_deg=tuple(float(v) for v in z["beam_altitude_deg"]),
                    n_azimuth=w, min_range=0.0, max_range=120.0, ray_drop=model,
                    description="Ouster OS1-128 of the recording: its beam altitudes, 1024 columns")
    args.work.mkdir(parents=True, exist_ok=True)
    (args.work / "os1-128-recorded.yaml").write_text(_yaml(sensor))
    print(f"\nOuster OS1-128: ray drop measured on frames 0-1: {model.rays:,} rays, {model.drops:,} drops (mean "
          f"{model.mean_drop:.4f}); incidence factors {model.incidence_factor}; held out: frame 2")
    held = 2
    real = (~np.isnan(imgs[held][..., 0])).sum(axis=1).astype(np.int64)
    to_held = np.linalg.inv(pose[held])
    scene = []
    for k in range(3):
        p = imgs[k][~np.isnan(imgs[k][..., 0])]
        t = to_held @ pose[k]
        scene.append(p @ t[:3, :3].T + t[:3, 3])
    sources = {"scene": (np.concatenate(scene), f"a scene of frames 0-2 in frame {held}'s sensor frame"),
               "raw": (scene[held], f"the raw alternative: frame {held} alone")}
    for _key, (xyz, what) in sources.items():
        counts = {}
        for name, drop, target in _variants(sensor):
            res = resample(xyz.astype(np.float32), target, ResampleConfig(ray_drop=drop, seed=args.seed))
            counts[name] = _rows(res, h)
        _report(f"Ouster OS1-128 frame {held}, resimulated from {what}", {"points": real}, counts, args.per_ring,
                args.min_real)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", type=Path, default=SHARED, help="the shared data folder")
    ap.add_argument("--work", type=Path, default=Path("/tmp/lidpm_bench_raydrop"), help="store and sensor files")
    ap.add_argument("--measure-on", default="0-10", help="SFND: the scans to measure on (A-B or A,B,..); the "
                    "others are held out")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--min-real", type=int, default=100, help="rings with fewer real points are left out")
    ap.add_argument("--only", choices=("sfnd", "ouster"), default=None)
    ap.add_argument("--per-ring", action="store_true", help="print every ring's ratios")
    ap.add_argument("--columns", type=int, default=None, help="SFND: columns of the sensor (default: the "
                    "measured firings per turn)")
    ap.add_argument("--no-spread", action="store_true", help="SFND: range images without one cell per firing "
                    "(each point in its azimuth's column)")
    args = ap.parse_args()
    if args.only in (None, "sfnd"):
        bench_sfnd(args)
    if args.only in (None, "ouster"):
        bench_ouster(args)


if __name__ == "__main__":
    main()
