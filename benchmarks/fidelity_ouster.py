"""Ring-drop on real Ouster frames: does the scene need the true rings, or do the recovered ones do as well?

The three consecutive OS1-128 frames in ``../shared/data/ouster`` (decoded by ouster-sdk into
``*_lb_n3_decoded.npz``, with one KITTI-format pose per frame) are split by row: the **even rows of every frame are
the dataset**, the **odd rows of the middle frame are the truth**, and the target sensor is the odd rows' own beam
pattern (their cones from the true row ids: :meth:`lidpm_data.drive.rings.Beams.as_sensor`). The dataset is written
the way a user would hand it over: posed PCD files (the frame's pose in each header's VIEWPOINT, points in the
sensor frame) **in firing order** (column by column of the staggered image, as the sensor measured them), once
with the true ring ids in a ``ring`` field and once without any, and each is built into a store (``lidpm-data
build FOLDER STORE --format posed-pcd``: a label-free map by visibility, the rings recovered from the points where
the file has none). Sources for the truth frame (z-buffer, as ``fidelity_realdrive.py``):

* ``raw``: the frame's even rows resimulated alone (``lidpm-data resample SCAN``, the trivial alternative);
* ``scene[true rings]`` / ``scene[recovered]``: the frame's scene from each store (``resample STORE --stage scene``).

Metrics within 48 m: Chamfer distance, coverage and precision at 0.2 m. Issue 30 asks the recovered-ring scene to be
as good as the true-ring one (CD within 1 %, coverage within 0.005) and to beat ``raw``. Run::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/fidelity_ouster.py
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from fidelity_realdrive import score  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared/data/ouster"
NPZ, POSES = "OS-1-128_v2.3.0_1024x10_lb_n3_decoded.npz", "OS-1-128_v2.3.0_1024x10_lb_n3_poses_kitti.txt"


def firing_order(z, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``k``'s returns in firing order (column by column of the staggered image) and their rows."""
    xyz, rng = z[f"frame{k}_xyz"], z[f"frame{k}_range_mm"]
    shift = z["pixel_shift_by_row"].astype(int)
    h, w = rng.shape
    stag_xyz = np.stack([np.roll(xyz[r], -shift[r], axis=0) for r in range(h)])  # (H, W, 3) as measured
    stag_rng = np.stack([np.roll(rng[r], -shift[r]) for r in range(h)])
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    order = (stag_rng.T > 0)  # column-major: (W, H)
    return stag_xyz.transpose(1, 0, 2)[order].astype(np.float32), rows.T[order].astype(np.int32)


def write_pcd(path: Path, xyz: np.ndarray, pose: np.ndarray, ring: np.ndarray | None) -> None:
    """A binary PCD (x y z [ring]) with the sensor pose in its VIEWPOINT (tx ty tz qw qx qy qz)."""
    from scipy.spatial.transform import Rotation

    qx, qy, qz, qw = Rotation.from_matrix(pose[:3, :3]).as_quat()
    t = pose[:3, 3]
    fields, sizes, types = ["x", "y", "z"], ["4", "4", "4"], ["F", "F", "F"]
    cols = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if ring is not None:
        fields.append("ring")
        sizes.append("2")
        types.append("U")
        cols.append(("ring", "<u2"))
    rec = np.zeros(len(xyz), cols)
    rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if ring is not None:
        rec["ring"] = ring
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {' '.join(fields)}\nSIZE {' '.join(sizes)}\nTYPE {' '.join(types)}\n"
            f"COUNT {' '.join('1' for _ in fields)}\nWIDTH {len(xyz)}\nHEIGHT 1\n"
            f"VIEWPOINT {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} {qw:.12f} {qx:.12f} {qy:.12f} {qz:.12f}\n"
            f"POINTS {len(xyz)}\nDATA binary\n")
    path.write_bytes(head.encode() + rec.tobytes())


def main() -> None:
    from lidpm_data.drive.rings import recover_rings
    from lidpm_data.formats import kitti
    from lidpm_data.sensors.resample import ResampleConfig, resample
    from lidpm_data.store import open_store
    from pipelines.build import build
    from pipelines.scenes import StoreScenes, scene_ranks

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--truth", type=int, default=1, help="the frame whose odd rows are the truth")
    ap.add_argument("--work", type=Path, default=Path("/tmp/lidpm_fidelity_ouster"))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if not (args.data / NPZ).is_file():
        raise SystemExit(f"no {NPZ} in {args.data}")
    z = np.load(args.data / NPZ)
    poses = kitti.read_poses(args.data / POSES)
    frames = [firing_order(z, k) for k in range(len(poses))]
    shutil.rmtree(args.work, ignore_errors=True)
    stores = {}
    for name, with_ring in (("true rings", True), ("recovered", False)):
        folder = args.work / name.replace(" ", "_")
        folder.mkdir(parents=True)
        for k, (xyz, row) in enumerate(frames):
            even = row % 2 == 0
            write_pcd(folder / f"{k:06d}.pcd", xyz[even], poses[k], row[even] // 2 if with_ring else None)
        store = args.work / f"{folder.name}.zarr"
        build(folder, store, fmt="posed-pcd", reader_options={"frame": "sensor"}, until="map", scheduler="threads")
        stores[name] = open_store(store)
    xyz, row = frames[args.truth]
    odd, even = row % 2 == 1, row % 2 == 0
    truth = xyz[odd].astype(np.float64)
    sensor = recover_rings(truth, row[odd]).beams.as_sensor("odd rows")
    rows = {"raw": score(resample(xyz[even], sensor, ResampleConfig()).xyz, truth)}
    for name, st in stores.items():
        sc = StoreScenes(st).scene("00", args.truth, same_origin=True)
        rows[f"scene[{name}]"] = score(resample(sc.xyz, sensor, ResampleConfig(), secondary=scene_ranks(sc)).xyz,
                                       truth)
        rec = st.scan_record("00", args.truth, "raw")["counts"]
        rings = st.read_rings("00", args.truth)
        rows[f"scene[{name}]"].update(rows_kept=int(rec.get("beams", 0)), ring_source=rings.beams.source,
                                      map_points=int(st.map_record("00")["counts"]["points"]))
    print(f"OS1-128, truth: odd rows of frame {args.truth} ({len(truth)} points), dataset: even rows of "
          f"{len(frames)} frames in firing order; target: the odd rows' {sensor.n_beams} rings")
    print("\n| source | CD (m) | cov 0.2 | prec 0.2 | points / true | rings (source) |")
    print("|---|---|---|---|---|---|")
    for name, r in rows.items():
        rings = f"{r['rows_kept']} ({r['ring_source']})" if "rows_kept" in r else "-"
        print(f"| {name} | {r['cd']:.4f} | {r['cov_0.2']:.4f} | {r['prec_0.2']:.4f} | "
              f"{r['points'] / r['true_points']:.2f} | {rings} |")
    t, rc, raw = rows["scene[true rings]"], rows["scene[recovered]"], rows["raw"]
    checks = [(abs(rc["cd"] - t["cd"]) <= 0.01 * t["cd"],
               f"recovered CD {rc['cd']:.4f} within 1 % of true {t['cd']:.4f}"),
              (abs(rc["cov_0.2"] - t["cov_0.2"]) <= 0.005, f"recovered coverage {rc['cov_0.2']:.4f} within 0.005 of "
                                                            f"{t['cov_0.2']:.4f}"),
              (rc["cd"] < raw["cd"] and rc["cov_0.2"] > raw["cov_0.2"],
               f"recovered scene beats raw: CD {rc['cd']:.4f} < {raw['cd']:.4f}, coverage {rc['cov_0.2']:.4f} > "
               f"{raw['cov_0.2']:.4f}")]
    print()
    for ok, text in checks:
        print(f"{'PASS' if ok else 'FAIL'} {text}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
