"""Ring-drop on a real drive: resimulating rings a sensor had from the rest of the drive, against its own returns.

The drive in ``../shared/data/SFND_Lidar_Obstacle_Detection`` (22 consecutive KITTI HDL-64E scans, binary PCD in
sensor order, no poses, no labels) is split by ring (rings from the point order, :mod:`lidpm_data.drive.rings`): the
**even rings of every scan are the dataset**, written as a folder of KITTI .bin files (the file order kept) and
built into a store the way a user would (``lidpm-data build FOLDER STORE --poses kiss-icp``: KISS-ICP poses, a
label-free map by visibility, deskewing when the scans are as recorded). The **odd rings of frames 5, 10 and 15
are the truth**, and the target sensor is their own beam pattern (each ring's cone, its laser's height
included: :meth:`lidpm_data.drive.rings.Beams.as_sensor`).

Sources for each truth frame (z-buffer):

* ``raw`` / ``raw-nearest``: the frame's even rings resimulated alone (``lidpm-data resample SCAN``; its default
  interpolated surface, and the nearest-point rule);
* ``scene``: the frame's scene from the store (``lidpm-data resample STORE --stage scene``): the even rings of
  the frame plus the drive's map around it.

Metrics within 48 m of the sensor: Chamfer distance, coverage at 0.2 m (truth points with a resimulated point
that close), precision at 0.2 m. Variants of the build (``--variants``): ``default``, ``no-deskew``
(``deskew: off``), ``no-visibility`` (``map_dynamic: none``). Run::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/fidelity_realdrive.py
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lidpm_data.drive.rings import ordered_ring_ids, recover_rings  # noqa: E402
from lidpm_data.formats import kitti  # noqa: E402
from lidpm_data.formats.pointio import read_cloud  # noqa: E402
from lidpm_data.metrics import nn_distances  # noqa: E402
from lidpm_data.sensors.resample import ResampleConfig, resample  # noqa: E402
from lidpm_data.store.build_config import BuildConfig  # noqa: E402

DRIVE = Path(__file__).resolve().parents[2] / "shared/data/SFND_Lidar_Obstacle_Detection/src/sensors/data/pcd/data_1"
VARIANTS = {"default": {}, "no-deskew": {"deskew": "off"}, "no-visibility": {"map_dynamic": "none"},
            "min-seen-2": {"visibility_min_seen": 2}}


def score(pred: np.ndarray, true: np.ndarray, max_range: float = 48.0) -> dict:
    p = pred[np.linalg.norm(pred, axis=1) < max_range]
    t = true[np.linalg.norm(true, axis=1) < max_range]
    d_pt, d_tp = nn_distances(p, t), nn_distances(t, p)
    return {"cd": float((d_pt.mean() + d_tp.mean()) / 2), "cov_0.2": float((d_tp < 0.2).mean()),
            "prec_0.2": float((d_pt < 0.2).mean()), "points": int(len(p)), "true_points": int(len(t))}


def split_drive(files: list[str], work: Path) -> tuple[Path, list[np.ndarray]]:
    """Write the even rings of every scan as KITTI .bin files (file order kept); return the folder and the odd
    rings of every scan."""
    folder = work / "even_rings"
    folder.mkdir(parents=True, exist_ok=True)
    odd = []
    for k, f in enumerate(files):
        c = read_cloud(f)
        ring = ordered_ring_ids(c.xyz)[0]
        even = ring % 2 == 0
        kitti.write_bin(folder / f"{k:06d}.bin", np.column_stack([c.xyz[even], c.intensity[even]]))
        odd.append(c.xyz[~even].astype(np.float64))
    return folder, odd


def main() -> None:
    from lidpm_data.store import open_store
    from pipelines.build import build
    from pipelines.scenes import StoreScenes, scene_ranks

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drive", type=Path, default=DRIVE, help="folder of the drive's .pcd files")
    ap.add_argument("--frames", default="5,10,15", help="frames whose odd rings are the truth")
    ap.add_argument("--variants", default="default,no-deskew,no-visibility,min-seen-2", help=", ".join(VARIANTS))
    ap.add_argument("--work", type=Path, default=Path("/tmp/lidpm_realdrive"))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    files = sorted(glob.glob(str(args.drive / "*.pcd")))
    if not files:
        raise SystemExit(f"no .pcd files in {args.drive}")
    args.work.mkdir(parents=True, exist_ok=True)
    folder, odd = split_drive(files, args.work)
    frames = [int(v) for v in args.frames.split(",")]
    rows = []
    for variant in args.variants.split(","):
        store = args.work / f"store_{variant}.zarr"
        if not (store / ".built").is_file():
            t0 = time.perf_counter()
            build(folder, store, poses="kiss-icp", until="map", scheduler="threads",
                  config=BuildConfig(**VARIANTS[variant]))
            (store / ".built").write_text("")
            print(f"built {variant} in {time.perf_counter() - t0:.0f} s", flush=True)
        st = open_store(store)
        rec = st.map_record("00")
        print(f"{variant}: map {rec['counts']['points']} points, dynamic {rec['dynamic']}, deskewed "
              f"{rec['deskewed']}, poses {st.sequence_attrs('00')['pose_source']['method']}", flush=True)
        scenes = StoreScenes(st)
        for i in frames:
            sensor = recover_rings(odd[i]).beams.as_sensor("odd rings")
            even, _ = st.read_raw("00", i)
            out = {}
            if variant == args.variants.split(",")[0]:
                out["raw"] = resample(even[:, :3], sensor, ResampleConfig()).xyz
                out["raw-nearest"] = resample(even[:, :3], sensor, ResampleConfig(surface="nearest")).xyz
            sc = scenes.scene("00", i, same_origin=True)
            t0 = time.perf_counter()
            out[f"scene[{variant}]"] = resample(sc.xyz, sensor, ResampleConfig(), secondary=scene_ranks(sc)).xyz
            seconds = time.perf_counter() - t0
            for name, xyz in out.items():
                row = {"frame": i, "source": name, **score(xyz, odd[i])}
                if name.startswith("scene"):
                    row.update(seconds=seconds, **{f"scene_{k}": v for k, v in sc.stats.items()})
                rows.append(row)
                print(f"frame {i:2d} {name:24s} CD {row['cd']:.3f} cov0.2 {row['cov_0.2']:.3f} "
                      f"prec0.2 {row['prec_0.2']:.3f}", flush=True)
    names = list(dict.fromkeys(r["source"] for r in rows))
    print("\n| source | CD (m) | cov 0.2 | prec 0.2 | points / true |")
    print("|---|---|---|---|---|")
    mean = {}
    for name in names:
        sel = [r for r in rows if r["source"] == name]
        mean[name] = {k: float(np.mean([r[k] for r in sel])) for k in ("cd", "cov_0.2", "prec_0.2")}
        ratio = np.mean([r["points"] / r["true_points"] for r in sel])
        print(f"| {name} | {mean[name]['cd']:.3f} | {mean[name]['cov_0.2']:.3f} | {mean[name]['prec_0.2']:.3f} | "
              f"{ratio:.2f} |")
    best = min(("raw", "raw-nearest"), key=lambda s: mean[s]["cd"])
    scene = f"scene[{args.variants.split(',')[0]}]"
    m, b = mean[scene], mean[best]
    print(f"\n{'PASS' if m['cd'] < b['cd'] else 'FAIL'} {scene} CD {m['cd']:.3f} < {best} {b['cd']:.3f}")
    print(f"{'PASS' if m['cov_0.2'] > b['cov_0.2'] else 'FAIL'} {scene} cov {m['cov_0.2']:.3f} > {b['cov_0.2']:.3f}")
    print(f"{'PASS' if m['prec_0.2'] >= b['prec_0.2'] - 0.03 else 'FAIL'} {scene} prec {m['prec_0.2']:.3f} >= "
          f"{b['prec_0.2']:.3f} - 0.03")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
