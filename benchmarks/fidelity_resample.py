"""Fidelity of the resimulation methods on the synthetic world, against the true new-sensor scan.

The synthetic world is a known mesh, so ray-casting it with the target sensor (``cast_mesh``) gives the scan that
sensor really would have recorded. Sources resimulated into that sensor, per evaluated scan:

* ``map``: the aggregated static map (every simulated HDL-64E scan of the sequence in the world frame, moving
  objects removed), cropped to 50 m around the scan pose: dense, like a ground-truth completion crop;
* ``map-180k``: 180K random points of ``map`` (the size of a LiDPM completion);
* ``raw``: the simulated HDL-64E scan itself (static points only);
* ``completion`` (with ``--store STORE --run NAME``): a completion run of a store built from a synthetic world
  (the world is the store's source; the evaluated scans are the run's).

Reported within 50 m: the Chamfer distance (``lidpm_data.metrics.chamfer_distance``: mean of both directed mean
NN distances, metres), the two directed means, the point count against the true scan's and the per-ring point
counts (median and worst |count / true - 1| over the rings with >= 50 true points and >= 50 source points in
the ring's elevation band: no method can show what the source never saw, e.g. above the HDL-64E's +2 deg).
Run::

    .venv/bin/python benchmarks/fidelity_resample.py [--scans 40] [--sensor hdl32e] [--eval 10,20,30]
    .venv/bin/python benchmarks/fidelity_resample.py --store demo_out/store.zarr --run demo
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lidpm_data import kitti  # noqa: E402
from lidpm_data.metrics import nn_distances  # noqa: E402
from lidpm_data.resample import cast_mesh, raycast, zbuffer  # noqa: E402
from lidpm_data.sensors import get_sensor  # noqa: E402
from lidpm_data.synth import SynthConfig, generate_world, load_truth  # noqa: E402

RANGE = 50.0
MOVING = 252  # raw semantic ids >= 252 are moving objects


def _methods():
    return {
        "zbuffer": lambda x, s: zbuffer(x, s),
        "zbuffer r=0": lambda x, s: zbuffer(x, s, surfel_radius=0.0),
        "raycast bpa": lambda x, s: raycast(x, s, mesh="ball_pivoting"),
        "raycast poisson": lambda x, s: raycast(x, s, mesh="poisson"),
    }


def _covered_rings(src: np.ndarray, sensor) -> np.ndarray:
    """Rings of ``sensor`` whose elevation band (half a gap either side) holds >= 50 source points."""
    src = np.asarray(src, np.float64)
    e = np.arctan2(src[:, 2], np.hypot(src[:, 0], src[:, 1]))
    rows = sensor.nearest_row(e)
    counts = np.bincount(sensor.ring_of_row(rows[rows >= 0]), minlength=sensor.n_beams)
    return counts >= 50


def _score(res, true, covered: np.ndarray) -> dict:
    t = true.range < RANGE
    p = res.range < RANGE
    d_pt = nn_distances(res.xyz[p], true.xyz[t])
    d_tp = nn_distances(true.xyz[t], res.xyz[p])
    tc = np.bincount(true.ring[t], minlength=true.sensor.n_beams)
    pc = np.bincount(res.ring[p], minlength=true.sensor.n_beams)
    ok = (tc >= 50) & covered
    rel = np.abs(pc[ok] / tc[ok] - 1.0)
    return {"cd": float((d_pt.mean() + d_tp.mean()) / 2), "pred_to_true": float(d_pt.mean()),
            "true_to_pred": float(d_tp.mean()), "points": int(p.sum()), "true_points": int(t.sum()),
            "ring_rel_err_median": float(np.median(rel)), "ring_rel_err_max": float(rel.max()),
            "rings_pred": pc.tolist(), "rings_true": tc.tolist()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scans", type=int, default=40, help="scans of the synthetic sequence (the map's density)")
    ap.add_argument("--sensor", default="hdl32e", help="target sensor")
    ap.add_argument("--eval", default="10,20,30", help="scan indices to evaluate")
    ap.add_argument("--world", type=Path, default=None, help="reuse (or create) the synthetic world here")
    ap.add_argument("--json", type=Path, default=None, help="write all numbers to this file")
    ap.add_argument("--store", type=Path, default=None, help="a store built from a synthetic world (sequence 00)")
    ap.add_argument("--run", default=None, help="with --store: the completion run to score as a source")
    args = ap.parse_args()
    store = None
    if args.store is not None:
        from lidpm_data.store import open_store

        store = open_store(args.store)
        args.world = Path(store.attrs["source_root"])
        args.eval = ",".join(str(i) for s, i in store.run_keys(args.run) if s == "00")

    sensor = get_sensor(args.sensor)
    tmp = tempfile.TemporaryDirectory(prefix="fidelity_resample_")
    root = args.world or Path(tmp.name) / "world"
    if not (root / "sequences" / "00" / "synth" / "config.json").is_file():
        generate_world(root, SynthConfig(sequences=["00"], n_scans=args.scans, seed=0))
    truth = load_truth(root / "sequences" / "00")
    seq = kitti.open_sequence(root, "00")
    parts = []
    raws = {}
    for i in range(len(seq)):
        pts, lab = seq.read(i)
        keep = (lab & 0xFFFF) < MOVING
        pose = truth.lidar_poses[i]
        parts.append(pts[keep, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3])
        raws[i] = pts[keep, :3]
    world_map = np.concatenate(parts)
    print(f"world: {len(seq)} scans, static map {len(world_map):,} points; target {sensor.name}")

    rng = np.random.default_rng(0)
    rows, results = [], []
    for i in [int(v) for v in args.eval.split(",")]:
        pose = truth.lidar_poses[i]
        true = cast_mesh(truth.vertices, truth.triangles, sensor, pose=pose)
        inv = np.linalg.inv(pose)
        local = world_map @ inv[:3, :3].T + inv[:3, 3]
        local = local[np.linalg.norm(local, axis=1) < RANGE]
        sources = {"map": local, "map-180k": local[rng.choice(len(local), min(180_000, len(local)), replace=False)],
                   "raw": raws[i]}
        if store is not None:
            sources["completion"] = store.read_run(args.run, "00", i)
        for src_name, src in sources.items():
            covered = _covered_rings(src, sensor)
            for m_name, fn in _methods().items():
                t0 = time.perf_counter()
                res = fn(src, sensor)
                dt = time.perf_counter() - t0
                sc = _score(res, true, covered)
                sc.update(scan=i, source=src_name, method=m_name, seconds=dt, source_points=len(src),
                          covered_rings=covered.tolist())
                results.append(sc)
                print(f"scan {i:3d} {src_name:9s} {m_name:16s} cd {sc['cd']:.3f} m  pred->true "
                      f"{sc['pred_to_true']:.3f}  true->pred {sc['true_to_pred']:.3f}  points "
                      f"{sc['points']}/{sc['true_points']}  ring |rel err| median {sc['ring_rel_err_median']:.3f} "
                      f"max {sc['ring_rel_err_max']:.3f}  {dt:.2f} s", flush=True)
    print("\n| source | method | CD (m) | pred->true | true->pred | points / true | ring count err median | "
          "ring count err max | s per scan |")
    print("|---|---|---|---|---|---|---|---|---|")
    for src_name in dict.fromkeys(r["source"] for r in results):
        for m_name in _methods():
            sel = [r for r in results if r["source"] == src_name and r["method"] == m_name]
            mean = {k: float(np.mean([r[k] for r in sel])) for k in
                    ("cd", "pred_to_true", "true_to_pred", "ring_rel_err_median", "ring_rel_err_max", "seconds")}
            ratio = np.sum([r["points"] for r in sel]) / np.sum([r["true_points"] for r in sel])
            rows.append(f"| {src_name} | {m_name} | {mean['cd']:.3f} | {mean['pred_to_true']:.3f} | "
                        f"{mean['true_to_pred']:.3f} | {ratio:.2f} | {mean['ring_rel_err_median']:.3f} | "
                        f"{mean['ring_rel_err_max']:.2f} | {mean['seconds']:.2f} |")
    print("\n".join(rows))
    last = results[-1]["scan"]
    for src_name in ("map-180k", "raw"):
        sel = [r for r in results if r["scan"] == last and r["source"] == src_name]
        cov = sel[0]["covered_rings"]
        print(f"\nper-ring counts within 50 m, scan {last}, source {src_name}, ring 0 (lowest) first; "
              f"* = ring the source covers:")
        print(f"{'':16s}", " ".join(f"{'*' if c else ' ':>4s}" for c in cov))
        print(f"{'true':16s}", " ".join(f"{c:4d}" for c in sel[0]["rings_true"]))
        for r in sel:
            print(f"{r['method']:16s}", " ".join(f"{c:4d}" for c in r["rings_pred"]))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
