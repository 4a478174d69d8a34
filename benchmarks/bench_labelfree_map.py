"""Quality of the label-free map (``map_dynamic: visibility``) against the labelled one, on synthetic drives.

For each world (``--worlds``: sensor and seed) three maps are built from the same scans and poses: ``labels``
(SemanticKITTI's rule, what LiDiff/LiDPM train on), ``visibility`` (the same scans without the labels/ folder)
and ``none`` (no dynamic-point removal at all). Reported:

* **kept**: the fraction of the labelled map's points with a label-free map point within 0.2 m (the static
  world the visibility test keeps; target >= 95 %);
* **extra**: the fraction of the label-free map's points farther than 0.3 m from the labelled map (what it
  keeps that the labels would not: movers' trails, target <= 2 %);
* **trail**: map points inside any moving object's box at any scan's time (the exact tracks of the world),
  for each map, and the fraction of the unfiltered map's trail the visibility test removes.

``--grid`` adds ``visibility-grid``: the label-free map with every range image on the sensor-agnostic fixed angular
grid (:mod:`lidpm_data.drive.angular_grid`, what the visibility tests fall back to where rings are unreliable)
instead of the scans' rings, and reports kept / extra of both label-free maps per distance band (a map point's
distance to the nearest scan position): the fallback's cost against the ring-based map. ``--drive FOLDER`` does
the same on a real drive without labels (a folder of clouds, KISS-ICP poses; the worlds are then skipped): the
grid-based label-free map against the ring-based one, per band.

Run::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_labelfree_map.py
    .venv/bin/python benchmarks/bench_labelfree_map.py --worlds hdl64e:13
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_labelfree_map.py --grid --worlds hdl64e:7,hdl64e:13
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_labelfree_map.py \
        --drive ../shared/data/SFND_Lidar_Obstacle_Detection/src/sensors/data/pcd/data_1
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("OMP_NUM_THREADS", "1")


def in_tracks(points: np.ndarray, truth, pad: float = 0.05) -> np.ndarray:
    """True for the world points inside a moving object's box (grown by ``pad``) at any scan's time."""
    from scipy.spatial import cKDTree

    inside = np.zeros(len(points), bool)
    tree = cKDTree(points)
    for i in range(truth.n_scans):
        for b in truth.moving_boxes(i):
            near = np.asarray(tree.query_ball_point(b.center, float(np.linalg.norm(b.half_extents + pad))), np.int64)
            if len(near) == 0:
                continue
            c, s = np.cos(-b.yaw), np.sin(-b.yaw)
            d = points[near] - b.center
            local = np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
            inside[near[(np.abs(local) <= b.half_extents + pad).all(axis=1)]] = True
    return inside


def main() -> None:
    from scipy.spatial import cKDTree

    from lidpm_data.store import open_store
    from lidpm_data.store.build_config import BuildConfig
    from lidpm_data.synth import SynthConfig, generate_world, load_truth
    from pipelines.build import build

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worlds", default="hdl64e:7,hdl32e:7,hdl64e:13", help="SENSOR:SEED, comma-separated")
    ap.add_argument("--world-scans", type=int, default=40)
    ap.add_argument("--work", type=Path, default=Path("/tmp/lidpm_fidelity"))
    ap.add_argument("--grid", action="store_true", help="also the label-free map on the fixed angular grid, per band")
    ap.add_argument("--drive", type=Path, default=None,
                    help="a real drive without labels (folder of clouds): grid-based against ring-based map, per band")
    args = ap.parse_args()
    if args.drive is not None:
        return real_drive(args.drive, args.work)
    print("| world | map | points | kept (labelled within 0.2 m) | extra (> 0.3 m from labelled) | trail points |")
    print("|---|---|---|---|---|---|")
    for spec in args.worlds.split(","):
        sensor, seed = spec.split(":")
        root = args.work / f"world_{sensor}_s{seed}_n{args.world_scans}"
        if not (root / "sequences/00/synth/config.json").is_file():
            generate_world(root, SynthConfig(n_scans=args.world_scans, seed=int(seed), sensor=sensor))
        bare = args.work / f"{root.name}_nolabels"
        seq = bare / "sequences" / "00"
        if not seq.is_dir():
            seq.mkdir(parents=True)
            for name in ("velodyne", "synth", "poses.txt", "calib.txt"):
                (seq / name).symlink_to((root / "sequences/00" / name).resolve())
        truth = load_truth(root / "sequences/00")
        maps = {}
        modes = [("labels", root), ("visibility", bare), ("none", bare)]
        if args.grid:
            modes.append(("visibility-grid", bare))
        for mode, tree in modes:
            store = args.work / f"store_{root.name}_{mode}.zarr"
            if not (store / ".built").is_file():
                t0 = time.perf_counter()
                with on_the_angular_grid(mode.endswith("-grid")):
                    build(tree, store, until="map", scheduler="threads",
                          config=BuildConfig(map_dynamic=mode.removesuffix("-grid")))
                (store / ".built").write_text("")
                print(f"built {store.name} in {time.perf_counter() - t0:.0f} s", flush=True)
            maps[mode] = open_store(store).read_map("00")[0].astype(np.float64)
        ref = cKDTree(maps["labels"])
        trails = {m: int(in_tracks(p, truth).sum()) for m, p in maps.items()}
        for mode, pts in maps.items():
            kept = float((cKDTree(pts).query(maps["labels"])[0] < 0.2).mean())
            extra = float((ref.query(pts)[0] > 0.3).mean())
            print(f"| {sensor} seed {seed} | {mode} | {len(pts):,} | {100 * kept:.1f} % | {100 * extra:.2f} % | "
                  f"{trails[mode]:,} |", flush=True)
        removed = 1 - trails["visibility"] / max(trails["none"], 1)
        print(f"| {sensor} seed {seed} | visibility removes | | | | {100 * removed:.1f} % of the trail |")
        if args.grid:
            bands(maps, truth, f"{sensor} seed {seed}")


BANDS = ((0.0, 20.0), (20.0, 40.0), (40.0, 80.0), (80.0, 1e9))


def bands(maps: dict, truth, world: str) -> None:
    """Kept and extra of the two label-free maps per distance band (to the nearest scan position), and the grid's
    difference (percentage points)."""
    from scipy.spatial import cKDTree

    positions = cKDTree(truth.lidar_poses[:, :3, 3])
    ref = cKDTree(maps["labels"])
    dist_ref = positions.query(maps["labels"])[0]
    print(f"\n{world}: per band (distance to the nearest scan position)")
    print("| band (m) | labelled points | kept rings / grid | extra rings / grid | grid - rings (kept, extra) |")
    print("|---|---|---|---|---|")
    for lo, hi in BANDS:
        sel = (dist_ref >= lo) & (dist_ref < hi)
        row = {}
        for mode in ("visibility", "visibility-grid"):
            pts = maps[mode]
            d = positions.query(pts)[0]
            mine = pts[(d >= lo) & (d < hi)]
            kept = float((cKDTree(pts).query(maps["labels"][sel])[0] < 0.2).mean()) if sel.any() else float("nan")
            extra = float((ref.query(mine)[0] > 0.3).mean()) if len(mine) else float("nan")
            row[mode] = (100 * kept, 100 * extra)
        (kr, er), (kg, eg) = row["visibility"], row["visibility-grid"]
        print(f"| {lo:g}-{hi:g} | {int(sel.sum()):,} | {kr:.2f} / {kg:.2f} % | {er:.2f} / {eg:.2f} % | "
              f"{kg - kr:+.2f}, {eg - er:+.2f} |", flush=True)


def real_drive(folder: Path, work: Path) -> None:
    """The label-free map of a real drive (KISS-ICP poses) on the angular grid against the one on its rings, per
    band: kept (ring-map points with a grid-map point within 0.2 m) and extra (grid-map points farther than 0.3 m
    from the ring map), and the reverse."""
    from scipy.spatial import cKDTree

    from lidpm_data.store import open_store
    from lidpm_data.store.build_config import BuildConfig
    from pipelines.build import build

    maps = {}
    for mode in ("visibility", "visibility-grid"):
        store = work / f"store_drive_{folder.name}_{mode}.zarr"
        if not (store / ".built").is_file():
            t0 = time.perf_counter()
            with on_the_angular_grid(mode.endswith("-grid")):
                build(folder, store, poses="kiss-icp", until="map", scheduler="threads",
                      config=BuildConfig(map_dynamic="visibility"))
            (store / ".built").write_text("")
            print(f"built {store.name} in {time.perf_counter() - t0:.0f} s", flush=True)
        st = open_store(store)
        maps[mode] = st.read_map("00")[0].astype(np.float64)
    positions = cKDTree(st.poses("00")[:, :3, 3])
    rings, grid = maps["visibility"], maps["visibility-grid"]
    d_r, d_g = positions.query(rings)[0], positions.query(grid)[0]
    near_g = cKDTree(grid).query(rings)[0]  # each ring-map point to the grid map
    near_r = cKDTree(rings).query(grid)[0]
    print(f"{folder}: ring map {len(rings):,} points, grid map {len(grid):,}")
    print("| band (m) | ring-map points | grid keeps of the ring map | grid extra | ring map keeps of the grid map |")
    print("|---|---|---|---|---|")
    for lo, hi in (*BANDS, (0.0, 1e9)):
        sr, sg = (d_r >= lo) & (d_r < hi), (d_g >= lo) & (d_g < hi)
        if not sr.any():
            continue
        print(f"| {lo:g}-{hi:g} | {int(sr.sum()):,} | {100 * (near_g[sr] < 0.2).mean():.2f} % | "
              f"{100 * (near_r[sg] > 0.3).mean():.2f} % | {100 * (near_r[sg] < 0.2).mean():.2f} % |", flush=True)


def on_the_angular_grid(on: bool):
    """Every range image of this process on the fixed angular grid (no kept rings, recovered rings never trusted)
    while ``on``: how the label-free map fares where the fallback is all it has."""
    import contextlib
    from unittest import mock

    from lidpm_data.drive import angular_grid
    from lidpm_data.store import Store

    stack = contextlib.ExitStack()
    if on:
        stack.enter_context(mock.patch.object(Store, "read_rings", lambda self, seq, i, counts=None: None))
        stack.enter_context(mock.patch.object(angular_grid, "reliable", lambda rings: False))
    return stack


if __name__ == "__main__":
    main()
