"""Ring recovery on the real frames with true ring ids (issue 30): per frame and layout the rows found, the
share of points in their true ring (a row's true ring: the one most of its points have) and the CPU seconds per
100K points (``time.process_time``, best of 3, after one warm-up call that compiles the kernels).

    python benchmarks/bench_rings.py [--data ../shared/data]

``bench_build.py`` prints the same table after the build's stages (the raw stage recovers every scan's rings).
"""

from __future__ import annotations

import argparse
import glob
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def frames(data: Path):
    """(name, layout, xyz, true ring, lidar or None) of every real frame with ring ids."""
    for f in sorted(glob.glob(str(data / "ouster/*_decoded.npz"))):
        d = np.load(f)
        shift = d["pixel_shift_by_row"]
        for key in sorted(k for k in d.files if k.endswith("_xyz")):
            img, hit = d[key], d[key.replace("_xyz", "_range_mm")] > 0
            h, w, _ = img.shape
            ring = np.repeat(np.arange(h)[:, None], w, axis=1)
            name = Path(f).name.split("_v")[0] + "/" + key[:-4]
            yield name, "ring order", img[hit], ring[hit], None
            stag = np.stack([np.roll(img[r], -shift[r], axis=0) for r in range(h)])
            shit = np.stack([np.roll(hit[r], -shift[r]) for r in range(h)])
            yield name, "firing order", stag.transpose(1, 0, 2)[shit.T], ring.T[shit.T], None
    for f in sorted(glob.glob(str(data / "mmdetection3d/demo/data/nuscenes/*.pcd.bin"))):
        a = np.fromfile(f, np.float32).reshape(-1, 5)
        xyz, ring = a[:, :3], a[:, 4].astype(np.int64)
        az = np.arctan2(xyz[:, 1], xyz[:, 0])
        yield "nuScenes", "file order", xyz, ring, None
        o = np.lexsort((az, ring))
        yield "nuScenes", "ring order", xyz[o], ring[o], None
        o = np.lexsort((ring, az))
        yield "nuScenes", "firing order (re-sorted)", xyz[o], ring[o], None
    for f in sorted(glob.glob(str(data / "argoverse2/sensor/val/*/sensors/lidar/*.feather"))):
        yield ("argoverse2/" + Path(f).stem, "file order, per lidar", *_argoverse(f))


def _argoverse(f: str):
    import pyarrow.feather as feather

    t = feather.read_table(f)
    xyz = np.stack([t.column(c).to_numpy().astype(np.float64) for c in "xyz"], axis=1)
    laser = t.column("laser_number").to_numpy().astype(np.int64)
    cal = feather.read_table(f.split("/sensors/")[0] + "/calibration/egovehicle_SE3_sensor.feather")
    cal = {k: cal.column(k).to_pylist() for k in cal.column_names}
    lidar = (laser >= 32).astype(np.int64)
    for k, name in enumerate(("up_lidar", "down_lidar")):
        j = cal["sensor_name"].index(name)
        qw, qx, qy, qz = (cal[q][j] for q in ("qw", "qx", "qy", "qz"))
        rot = np.array([[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
                        [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
                        [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)]])
        m = lidar == k
        xyz[m] = (xyz[m] - np.array([cal[q][j] for q in ("tx_m", "ty_m", "tz_m")])) @ rot
    return xyz, laser, lidar


def in_true_ring(row: np.ndarray, ring: np.ndarray) -> float:
    ok = row >= 0
    table = np.zeros((int(row.max()) + 1, int(ring.max()) + 1), np.int64)
    np.add.at(table, (row[ok], ring[ok]), 1)
    return float(table.max(axis=1).sum()) / len(row)


def print_table(data: Path) -> int:
    """Recover the rings of every real frame under ``data`` and print one row each: rows found, share in the
    true ring, CPU seconds per 100K points (best of 3 after a warm-up). Returns the frames measured."""
    from lidpm_data.drive.rings import recover_rings

    print(f"{'frame':38s} {'layout':26s} {'points':>7s} {'rings':>5s} {'rows':>4s} {'in ring':>8s} "
          f"{'CPU s/100K':>10s}  source / confidence")
    warm, n = False, 0
    for name, layout, xyz, ring, lidar in frames(data):
        if not warm:
            recover_rings(xyz, lidar=lidar)
            warm = True
        best = np.inf
        for _ in range(3):
            t0 = time.process_time()
            rings = recover_rings(xyz, lidar=lidar)
            best = min(best, time.process_time() - t0)
        conf = " ".join(f"{k}={v:.3g}" for k, v in rings.confidence.items())
        print(f"{name:38s} {layout:26s} {len(xyz):7d} {len(np.unique(ring)):5d} {rings.beams.n_beams:4d} "
              f"{100 * in_true_ring(rings.row, ring):7.2f}% {best / len(xyz) * 1e5:10.3f}  "
              f"{rings.beams.source}; {conf}", flush=True)
        n += 1
    return n


#: where the real frames are when the project sits beside ``shared/``
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA)
    args = ap.parse_args()
    print_table(args.data)


if __name__ == "__main__":
    main()
