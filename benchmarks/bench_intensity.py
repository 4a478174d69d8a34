"""Measured intensity model (issue 30 item 3): does the range x incidence table predict a real sensor's intensity
better than the trivial alternative, one global median?

SFND drive (22 real KITTI HDL-64E scans, reflectance 0-1): the sensor is measured as ``lidpm-data sensors --from``
measures it (:func:`lidpm_data.sensors.measure.measure_sensor`) on the measuring scans, its intensity table
(:func:`lidpm_data.sensors.intensity.measure_intensity`) on their range images; on every real return of the
held-out scans (the same range images, the same incidence estimator) the prediction is the table's median for the
return's range and incidence bin, against the global median of the measuring scans' returns. Reported: the mean
and the median absolute error of both over the held-out returns. Run::

    .venv/bin/python benchmarks/bench_intensity.py                 # hold out every 4th scan (3, 7, .., 19)
    .venv/bin/python benchmarks/bench_intensity.py --measure-on 0-10   # measure on 0-10, compare on 11-21
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

DRIVE = (Path(__file__).resolve().parents[1].parent
         / "shared/data/SFND_Lidar_Obstacle_Detection/src/sensors/data/pcd/data_1")


def main() -> None:
    from lidpm_data.formats.pointio import read_cloud
    from lidpm_data.sensors.intensity import image_returns, measure_intensity
    from lidpm_data.sensors.measure import measure_sensor

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drive", type=Path, default=DRIVE if DRIVE.is_dir() else
                    Path("/work/shared/data/SFND_Lidar_Obstacle_Detection/src/sensors/data/pcd/data_1"))
    ap.add_argument("--measure-on", default=None, help="scan range a-b to measure on (default: all but every 4th)")
    args = ap.parse_args()
    files = sorted(args.drive.glob("*.pcd"))
    if args.measure_on:
        a, b = (int(v) for v in args.measure_on.split("-"))
        train = list(range(a, b + 1))
    else:
        train = [i for i in range(len(files)) if i % 4 != 3]
    test = [i for i in range(len(files)) if i not in train]
    clouds = [read_cloud(f) for f in files]
    sensor = measure_sensor((clouds[i].xyz, None) for i in train[:: max(1, len(train) // 5)]).sensor
    model = measure_intensity(((clouds[i].xyz, None, clouds[i].intensity) for i in train),
                              n_rows=sensor.n_beams, n_azimuth=sensor.n_azimuth, unit="SFND reflectance")
    train_vals = np.concatenate([image_returns((clouds[i].xyz, None, clouds[i].intensity), sensor.n_beams,
                                               sensor.n_azimuth)[2] for i in train])
    glob = float(np.median(train_vals))
    rng, inc, val = (np.concatenate(v) for v in zip(*(image_returns((clouds[i].xyz, None, clouds[i].intensity),
                                                                     sensor.n_beams, sensor.n_azimuth)
                                                      for i in test), strict=True))
    table = model.median(rng, inc)
    e_t, e_g = np.abs(table - val), np.abs(glob - val)
    print(f"SFND: measured on {len(train)} scans, compared on {len(test)} held out ({test}); "
          f"{len(val):,} held-out returns; {model.unit}")
    print(f"global median {glob:.3f}")
    print(f"table (median per range x incidence bin): MAE {e_t.mean():.4f}, median AE {np.median(e_t):.4f}")
    print(f"global median (trivial):              MAE {e_g.mean():.4f}, median AE {np.median(e_g):.4f}")
    print(f"MAE ratio table / trivial {e_t.mean() / e_g.mean():.3f}")


if __name__ == "__main__":
    main()
