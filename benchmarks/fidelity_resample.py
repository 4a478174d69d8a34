"""Resimulation fidelity as a matrix: targets x sources x methods, against the exact new-sensor scan.

A synthetic world is a known mesh, so ray-casting it (static mesh + the moving objects where they are at that
scan's time) with the target sensor at the target mount gives the scan that sensor really would have recorded.
Targets (``--targets``, default all four):

* ``64to32``: HDL-64E world -> HDL-32E, same mount;
* ``32to64``: HDL-32E world -> HDL-64E (upsampling);
* ``32up``: HDL-64E world -> HDL-32E mounted 0.5 m higher;
* ``64fwd``: HDL-64E world -> HDL-64E mounted 1.5 m forward.

Sources per scan: ``raw`` (the whole scan, every point: what ``lidpm-data resample SCAN`` uses), ``completion``
(the model's output as ``complete`` writes it), ``fused`` (the default source of ``complete --resample``:
:func:`lidpm_data.fusion.fuse` of the scan and the completion, resimulated with the completed points as the
z-buffer's secondary points), ``map`` (the oracle: the aggregated static map of the whole sequence cropped to
50 m, i.e. a perfect dense ground-truth completion). Methods: ``zbuffer`` and ``raycast`` (ball pivoting).
Completions come from ``pipelines.complete.run_completion`` on the world's scan files (the bundled model and, as
``complete`` does, the bundled refinement network by default; ``--checkpoint``, ``--refine``), cached in
``--work`` (a cache made before refinement existed is found under the diffusion checkpoint's name alone).

Metrics within ``--range`` (48 m) of the new sensor: Chamfer distance (mean of both directed mean NN distances),
coverage at 0.1 / 0.2 m (fraction of true points with a resimulated point that close), precision at 0.2 m
(fraction of resimulated points with a true point that close), per-ring point-count error (mean over rings with
>= 50 true points of |count / true - 1|), same-ray agreement (fraction of true (beam, azimuth) cells that the
resimulation also returned with |range error| < 0.2 m). Run::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/fidelity_resample.py            # the whole matrix
    .venv/bin/python benchmarks/fidelity_resample.py --targets 64to32 --scans 4,8 --methods zbuffer
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lidpm_data import kitti  # noqa: E402
from lidpm_data.fusion import FusionConfig, fuse  # noqa: E402
from lidpm_data.metrics import nn_distances  # noqa: E402
from lidpm_data.resample import ResampleConfig, cast_mesh, resample  # noqa: E402
from lidpm_data.sensors import get_sensor  # noqa: E402
from lidpm_data.synth import SynthConfig, generate_world, load_truth  # noqa: E402

MOVING = 252  # raw semantic ids >= 252 are moving objects
TARGETS = {  # name: (world sensor, target sensor, mount offset in the source frame)
    "64to32": ("hdl64e", "hdl32e", (0.0, 0.0, 0.0)),
    "32to64": ("hdl32e", "hdl64e", (0.0, 0.0, 0.0)),
    "32up": ("hdl64e", "hdl32e", (0.0, 0.0, 0.5)),
    "64fwd": ("hdl64e", "hdl64e", (1.5, 0.0, 0.0)),
}
METRICS = ("cd", "cov_0.1", "cov_0.2", "prec_0.2", "ring_err", "same_ray")


def score(res, true, max_range: float) -> dict:
    """The metrics of one resimulated scan ``res`` against the true scan ``true`` (both ResampleResults of
    the same sensor at the same origin)."""
    t = true.range < max_range
    p = res.range < max_range
    d_pt = nn_distances(res.xyz[p], true.xyz[t]) if p.any() else np.full(1, np.inf)
    d_tp = nn_distances(true.xyz[t], res.xyz[p]) if p.any() else np.full(int(t.sum()), np.inf)
    n = true.sensor.n_beams
    tc = np.bincount(true.ring[t], minlength=n)
    pc = np.bincount(res.ring[p], minlength=n)
    ok = tc >= 50
    w = true.sensor.n_azimuth
    true_cells = true.row[t].astype(np.int64) * w + true.col[t]
    img = np.full(n * w, np.nan)
    img[res.row[p].astype(np.int64) * w + res.col[p]] = res.range[p]
    agree = np.abs(img[true_cells] - true.range[t]) < 0.2
    return {"cd": float((d_pt.mean() + d_tp.mean()) / 2), "cov_0.1": float((d_tp < 0.1).mean()),
            "cov_0.2": float((d_tp < 0.2).mean()), "prec_0.2": float((d_pt < 0.2).mean()),
            "ring_err": float(np.abs(pc[ok] / tc[ok] - 1.0).mean()), "same_ray": float(agree.mean()),
            "points": int(p.sum()), "true_points": int(t.sum())}


def world(work: Path, sensor: str, n_scans: int, seed: int) -> Path:
    root = work / f"world_{sensor}_s{seed}_n{n_scans}"
    if not (root / "sequences" / "00" / "synth" / "config.json").is_file():
        generate_world(root, SynthConfig(sequences=["00"], n_scans=n_scans, seed=seed, sensor=sensor))
    return root


def completions(root: Path, work: Path, scans: list[int], args) -> dict[int, np.ndarray]:
    """{scan: completion} of the world's scan files, computed once per (world, checkpoint, refinement, options).
    A refined completion refines the cached unrefined one (what ``complete`` does: the post-processed diffusion
    output gets its 6x offsets and is post-processed again), so both share one diffusion run."""
    from lidpm_data.pointio import read_cloud, write_cloud
    from pipelines.complete import (
        CompleteConfig,
        completion_model,
        default_checkpoint,
        in_range,
        refine_clouds,
        resolve_refine,
        run_completion,
    )

    ckpt = args.checkpoint or default_checkpoint()
    refine = resolve_refine(args.refine, args.checkpoint)
    tag = Path(ckpt).stem + (f"_{args.tag}" if args.tag else "")
    out = work / f"complete_{root.name}_{tag}"
    names = {i: out / "ply" / f"{i:06d}.ply" for i in scans}
    todo = [i for i, p in names.items() if not p.is_file()]
    velodyne = root / "sequences" / "00" / "velodyne"
    cfg = CompleteConfig(checkpoint=ckpt, seed=0, **json.loads(args.complete_options))
    if todo:
        files = sorted(velodyne.iterdir())
        t0 = time.perf_counter()
        run_completion(velodyne, cfg, out=out, scans={files.index(velodyne / f"{i:06d}.bin") for i in todo})
        print(f"completed {len(todo)} scans of {root.name} in {time.perf_counter() - t0:.0f} s", flush=True)
    clouds = {i: read_cloud(p).xyz for i, p in names.items()}
    if refine is None:
        return clouds
    from lidpm_data.geometry import fps_sample

    rdir = out / f"refined_{Path(refine).stem}"
    cfg = cfg.model_copy(update={"refine": refine})
    n_cond = cfg.n_cond or completion_model(cfg).card.n_cond
    for i in scans:
        path = rdir / f"{i:06d}.ply"
        if not path.is_file():
            cond = fps_sample(in_range(read_cloud(velodyne / f"{i:06d}.bin").xyz, cfg), n_cond)
            write_cloud(path, refine_clouds([clouds[i]], [cond], cfg)[0])
        clouds[i] = read_cloud(path).xyz
    return clouds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--targets", default=",".join(TARGETS), help=f"comma list of {', '.join(TARGETS)}")
    ap.add_argument("--methods", default="zbuffer,raycast", help="zbuffer, raycast")
    ap.add_argument("--sources", default="raw,completion,fused,map", help="raw, completion, fused, map")
    ap.add_argument("--world-scans", type=int, default=40, help="scans of each synthetic sequence")
    ap.add_argument("--scans", default="4,8,12,16,20,24,28,32", help="evaluated scan indices")
    ap.add_argument("--seed", type=int, default=7, help="world seed (no bundled model was trained on 7)")
    ap.add_argument("--truth", choices=("static", "scene"), default="static",
                    help="the true scan: of the static mesh (default) or of the scene with its moving objects")
    ap.add_argument("--range", type=float, default=48.0, help="metrics within this range of the new sensor (m)")
    ap.add_argument("--checkpoint", default=None, help="diffusion checkpoint (default: the bundled one)")
    ap.add_argument("--refine", default=None, help="refinement: CKPT, bundled or none (default: as `complete`, "
                                                   "the bundled one with the bundled diffusion model)")
    ap.add_argument("--complete-options", default="{}", help="JSON of extra CompleteConfig fields")
    ap.add_argument("--tag", default="", help="names the cached completions of these options")
    ap.add_argument("--fusion", default="{}", help="JSON of FusionConfig fields")
    ap.add_argument("--no-secondary", action="store_true", help="z-buffer the fused cloud without priorities")
    ap.add_argument("--work", type=Path, default=Path("/tmp/lidpm_fidelity"), help="worlds + completions cache")
    ap.add_argument("--json", type=Path, default=None, help="write every per-scan number here")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    scans = [int(v) for v in args.scans.split(",")]
    methods = args.methods.split(",")
    sources = args.sources.split(",")
    fcfg = FusionConfig(**json.loads(args.fusion))
    rows: list[dict] = []
    for target in args.targets.split(","):
        src_sensor, dst_name, offset = TARGETS[target]
        root = world(args.work, src_sensor, args.world_scans, args.seed)
        truth = load_truth(root / "sequences" / "00")
        seq = kitti.open_sequence(root, "00")
        comp = completions(root, args.work, scans, args) if {"completion", "fused"} & set(sources) else {}
        static = []
        for i in range(len(seq)):
            pts, lab = seq.read(i)
            pose = truth.lidar_poses[i]
            keep = (lab & 0xFFFF) < MOVING
            static.append(pts[keep, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3])
        world_map = np.concatenate(static)
        sensor = get_sensor(dst_name)
        for i in scans:
            pose = truth.lidar_poses[i]
            mount = np.eye(4)
            mount[:3, 3] = offset
            v, f = (truth.vertices, truth.triangles) if args.truth == "static" else truth.mesh_at(i)[:2]
            true = cast_mesh(v, f, sensor, pose=pose @ mount)
            pts, lab = seq.read(i)
            inv = np.linalg.inv(pose)
            local = world_map @ inv[:3, :3].T + inv[:3, 3]
            srcs = {"raw": (pts[:, :3], None), "map": (local[np.linalg.norm(local, axis=1) < 50.0], None)}
            if i in comp:
                fz = fuse(pts[:, :3], comp[i], fcfg, labels=lab)
                srcs["completion"] = (comp[i], None)
                srcs["fused"] = (fz.xyz, None if args.no_secondary else ~fz.observed)
            for name in sources:
                xyz, secondary = srcs[name]
                for method in methods:
                    t0 = time.perf_counter()
                    res = resample(xyz, sensor, ResampleConfig(method=method, mount_offset=offset),
                                   secondary=secondary)
                    row = {"target": target, "scan": i, "source": name, "method": method,
                           "seconds": time.perf_counter() - t0, **score(res, true, args.range)}
                    if name == "fused":
                        row.update(fz.stats)
                    rows.append(row)
                    print(f"{target:7s} scan {i:3d} {name:10s} {method:8s} "
                          + " ".join(f"{k} {row[k]:.3f}" for k in METRICS), flush=True)
    print("\n| target | source | method | CD (m) | cov 0.1 | cov 0.2 | prec 0.2 | ring err | same ray |")
    print("|---|---|---|---|---|---|---|---|---|")
    for target in dict.fromkeys(r["target"] for r in rows):
        for name in sources:
            for method in methods:
                sel = [r for r in rows if (r["target"], r["source"], r["method"]) == (target, name, method)]
                m = {k: float(np.mean([r[k] for r in sel])) for k in METRICS}
                print(f"| {target} | {name} | {method} | {m['cd']:.3f} | {m['cov_0.1']:.3f} | {m['cov_0.2']:.3f} | "
                      f"{m['prec_0.2']:.3f} | {m['ring_err']:.3f} | {m['same_ray']:.3f} |")
    for target in dict.fromkeys(r["target"] for r in rows):
        for method in methods:
            cd = {s: np.mean([r["cd"] for r in rows if (r["target"], r["source"], r["method"]) == (target, s, method)])
                  for s in sources}
            if {"raw", "map", "fused"} <= set(cd):
                closed = (cd["raw"] - cd["fused"]) / (cd["raw"] - cd["map"])
                print(f"{target} {method}: fused closes {100 * closed:.0f} % of the raw -> oracle CD gap")
            if {"raw", "fused"} <= set(cd):
                per = {(r["source"], r["scan"]): r["cd"] for r in rows
                       if (r["target"], r["method"]) == (target, method)}
                wins = sum(per[("fused", i)] < per[("raw", i)] for i in scans)
                print(f"{target} {method}: fused beats raw on CD in {wins}/{len(scans)} scans")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
