"""Resimulation fidelity as a matrix: targets x sources x builds, against the exact new-sensor scan.

A synthetic world is a known mesh, so ray-casting it (static mesh + the moving objects where they are at that
scan's time) with the target sensor at the target mount gives the scan that sensor really would have recorded.
Targets (``--targets``, default all four):

* ``64to32``: HDL-64E world -> HDL-32E, same mount;
* ``32to64``: HDL-32E world -> HDL-64E (upsampling);
* ``32up``: HDL-64E world -> HDL-32E mounted 0.5 m higher;
* ``64fwd``: HDL-64E world -> HDL-64E mounted 1.5 m forward.

Sources per scan (``--sources``):

* ``raw``: the whole scan, every point, as ``lidpm-data resample SCAN`` resimulates it (its defaults: z-buffer,
  interpolated front surface); ``raw-nearest``: the same with the nearest-point rule (the earlier default);
* ``completion``: the model's output alone; ``fused``: :func:`lidpm_data.drive.fusion.fuse` of the scan and the
  completed points the model is confident of (``complete --resample --source fused``: the product's rule,
  :func:`lidpm_data.drive.confidence.confident_mask` with ``--samples`` completions of seeds 0, 1, ...;
  ``--keep all`` fuses every completed point, as before the rule);
* ``scene-nocomp``: the scan's sequence scene without any model (``resample STORE --stage scene``): the scan plus
  the store's map around it (:mod:`pipelines.scenes`); ``scene``: the same plus the completed points where no
  scan of the window saw anything, of those the model is confident of (the default source of ``complete
  --resample`` on a store);
* ``map``: the oracle of earlier sessions: the static points of every scan (labels) cropped to 50 m.

The scene sources are computed for each build of the world's store (``--builds``): ``labels`` (the world as
it is) and ``visibility`` (the same scans, poses and calibration without the labels/ folder: the label-free
map). Completions come from ``pipelines.complete.run_completion`` on the world's scan files (the bundled model
and, as ``complete`` does, the bundled refinement network by default; ``--checkpoint``, ``--refine``), cached in
``--work`` with the worlds and stores.

Metrics within ``--range`` (48 m) of the new sensor: Chamfer distance (mean of both directed mean NN distances),
coverage at 0.1 / 0.2 m (fraction of true points with a resimulated point that close), precision at 0.2 m
(fraction of resimulated points with a true point that close), per-ring point-count error (mean over rings with
>= 50 true points of |count / true - 1|), same-ray agreement (fraction of true (beam, azimuth) cells that the
resimulation also returned with |range error| < 0.2 m). The issue-17 criteria are checked at the end (scene
against the better raw baseline and the fused scene). Run::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/fidelity_resample.py            # the whole matrix
    .venv/bin/python benchmarks/fidelity_resample.py --targets 64to32 --scans 4,8 --sources raw,scene-nocomp
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lidpm_data.drive.confidence import ConfidenceConfig, confident_mask  # noqa: E402
from lidpm_data.drive.fusion import FusionConfig, fuse  # noqa: E402
from lidpm_data.formats import kitti  # noqa: E402
from lidpm_data.metrics import nn_distances  # noqa: E402
from lidpm_data.sensors import get_sensor  # noqa: E402
from lidpm_data.sensors.resample import ResampleConfig, cast_mesh, resample  # noqa: E402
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


def completions(root: Path, work: Path, scans: list[int], args, seed: int = 0) -> dict[int, np.ndarray]:
    """{scan: completion} of the world's scan files, computed once per (world, checkpoint, refinement, options,
    seed). A refined completion refines the cached unrefined one (what ``complete`` does: the post-processed
    diffusion output gets its 6x offsets and is post-processed again), so both share one diffusion run. Seed k
    draws what ``complete --seed 0``'s sample k draws (its confidence rule's other samples)."""
    from lidpm_data.formats.pointio import read_cloud, write_cloud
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
    tag = Path(ckpt).stem + (f"_{args.tag}" if args.tag else "") + (f"_seed{seed}" if seed else "")
    out = work / f"complete_{root.name}_{tag}"
    names = {i: out / "ply" / f"{i:06d}.ply" for i in scans}
    todo = [i for i, p in names.items() if not p.is_file()]
    velodyne = root / "sequences" / "00" / "velodyne"
    options = {"confidence": {"keep": "all"}, **json.loads(args.complete_options)}  # samples: drawn here, per seed
    cfg = CompleteConfig(checkpoint=ckpt, seed=seed, **options)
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


def store_of(root: Path, work: Path, build_mode: str) -> Path:
    """The world's build store (cached): ``labels`` from the tree as it is, ``visibility`` from a copy of the
    tree without its labels (the same scan files, poses and calibration, linked)."""
    from pipelines.build import build

    out = work / f"store_{root.name}_{build_mode}.zarr"
    if (out / ".built").is_file():
        return out
    tree = root
    if build_mode == "visibility":
        tree = work / f"{root.name}_nolabels"
        seq = tree / "sequences" / "00"
        if not seq.is_dir():
            seq.mkdir(parents=True)
            src = root / "sequences" / "00"
            for name in ("velodyne", "synth", "poses.txt", "calib.txt"):
                (seq / name).symlink_to((src / name).resolve())
    t0 = time.perf_counter()
    build(tree, out, scheduler="threads", until="map")
    (out / ".built").write_text("")
    print(f"built {out.name} in {time.perf_counter() - t0:.0f} s", flush=True)
    return out


METRIC_KEYS = ("cd", "cov_0.2", "prec_0.2")


def check_criteria(rows: list[dict], targets: list[str], builds: list[str]) -> list[str]:
    """The done-when lines of issue 17 for the synthetic matrix (zbuffer), PASS / FAIL each."""
    def mean(target, source, key):
        sel = [r[key] for r in rows if r["target"] == target and r["source"] == source and r["method"] == "zbuffer"]
        return float(np.mean(sel)) if sel else None

    out = []
    for target in targets:
        raws = [s for s in ("raw", "raw-nearest") if mean(target, s, "cd") is not None]
        if not raws:
            continue
        best = min(raws, key=lambda s: mean(target, s, "cd"))
        for b in builds:
            name = f"scene[{b}]"
            if mean(target, name, "cd") is None:
                name = f"scene-nocomp[{b}]"
                if mean(target, name, "cd") is None:
                    continue
            cd, cov, prec = (mean(target, name, k) for k in METRIC_KEYS)
            checks = [(f"CD {cd:.3f} < {best} {mean(target, best, 'cd'):.3f}", cd < mean(target, best, "cd")),
                      (f"cov {cov:.3f} > {best} {mean(target, best, 'cov_0.2'):.3f}",
                       cov > mean(target, best, "cov_0.2")),
                      (f"prec {prec:.3f} >= {best} {mean(target, best, 'prec_0.2'):.3f} - 0.02",
                       prec >= mean(target, best, "prec_0.2") - 0.02)]
            if mean(target, "fused", "cd") is not None:
                checks += [(f"CD < fused {mean(target, 'fused', 'cd'):.3f}", cd < mean(target, "fused", "cd")),
                           (f"cov > fused {mean(target, 'fused', 'cov_0.2'):.3f}",
                            cov > mean(target, "fused", "cov_0.2"))]
            if target == "32to64":
                checks.append((f"CD <= 0.6 x {best} ({cd / mean(target, best, 'cd'):.2f} x)",
                               cd <= 0.6 * mean(target, best, "cd")))
            for text, ok in checks:
                out.append(f"{'PASS' if ok else 'FAIL'} {target} {name}: {text}")
    return out


def main() -> None:
    from lidpm_data.store import open_store
    from pipelines.scenes import StoreScenes, scene_ranks

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--targets", default=",".join(TARGETS), help=f"comma list of {', '.join(TARGETS)}")
    ap.add_argument("--methods", default="zbuffer", help="zbuffer, raycast")
    ap.add_argument("--sources", default="raw,raw-nearest,fused,scene-nocomp,scene,map",
                    help="raw, raw-nearest, completion, fused, scene-nocomp, scene, map")
    ap.add_argument("--builds", default="labels,visibility", help="store builds for the scene sources")
    ap.add_argument("--world-scans", type=int, default=40, help="scans of each synthetic sequence")
    ap.add_argument("--scans", default="4,8,12,16,20,24,28,32", help="evaluated scan indices")
    ap.add_argument("--seed", type=int, default=7, help="world seed (no bundled model was trained on 7)")
    ap.add_argument("--truth", choices=("static", "scene"), default="scene",
                    help="the true scan: of the scene with its moving objects at that time (default) or of the "
                         "static mesh alone")
    ap.add_argument("--range", type=float, default=48.0, help="metrics within this range of the new sensor (m)")
    ap.add_argument("--checkpoint", default=None, help="diffusion checkpoint (default: the bundled one)")
    ap.add_argument("--refine", default=None, help="refinement: CKPT, bundled or none (default: as `complete`, "
                                                   "the bundled one with the bundled diffusion model)")
    ap.add_argument("--complete-options", default="{}", help="JSON of extra CompleteConfig fields")
    ap.add_argument("--tag", default="", help="names the cached completions of these options")
    ap.add_argument("--fusion", default="{}", help="JSON of FusionConfig fields")
    ap.add_argument("--keep", choices=("confident", "all"), default="confident",
                    help="completed points fused / added to the scene: the product's confidence rule (default) or all")
    ap.add_argument("--samples", type=int, default=2, help="with --keep confident: completions per scan (seeds 0, 1, "
                                                           "...) the rule compares, as `complete --samples`")
    ap.add_argument("--scene", default="{}", help="JSON of SceneConfig fields")
    ap.add_argument("--work", type=Path, default=Path("/tmp/lidpm_fidelity"), help="worlds, stores, completions")
    ap.add_argument("--json", type=Path, default=None, help="write every per-scan number here")
    args = ap.parse_args()
    from lidpm_data.drive.scene import SceneConfig

    args.work.mkdir(parents=True, exist_ok=True)
    scans = [int(v) for v in args.scans.split(",")]
    methods = args.methods.split(",")
    sources = args.sources.split(",")
    builds = args.builds.split(",")
    scene_sources = [s for s in sources if s in ("scene", "scene-nocomp")]
    fcfg = FusionConfig(**json.loads(args.fusion))
    ccfg = ConfidenceConfig()
    scfg = SceneConfig(**json.loads(args.scene))
    rows: list[dict] = []
    names: list[str] = []
    for target in args.targets.split(","):
        src_sensor, dst_name, offset = TARGETS[target]
        root = world(args.work, src_sensor, args.world_scans, args.seed)
        truth = load_truth(root / "sequences" / "00")
        seq = kitti.open_sequence(root, "00")
        need_comp = {"completion", "fused", "scene"} & set(sources)
        comp = completions(root, args.work, scans, args) if need_comp else {}
        others = [completions(root, args.work, scans, args, seed=k) for k in range(1, args.samples)] \
            if need_comp and args.keep == "confident" else []
        scenes = {b: StoreScenes(open_store(store_of(root, args.work, b)), scfg) for b in builds} \
            if scene_sources else {}
        world_map = None
        if "map" in sources:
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
            srcs: dict[str, tuple] = {"raw": (pts[:, :3], None, {}), "raw-nearest": (pts[:, :3], None,
                                                                                      {"surface": "nearest"})}
            if world_map is not None:
                inv = np.linalg.inv(pose)
                local = world_map @ inv[:3, :3].T + inv[:3, 3]
                srcs["map"] = (local[np.linalg.norm(local, axis=1) < 50.0], None, {})
            if i in comp:
                confident = confident_mask(comp[i], pts[:, :3], [o[i] for o in others], ccfg) \
                    if args.keep == "confident" else np.ones(len(comp[i]), bool)
                fz = fuse(pts[:, :3], comp[i], fcfg, labels=lab, confident=confident)
                srcs["completion"] = (comp[i], None, {})
                srcs["fused"] = (fz.xyz, ~fz.observed, {})
            here = not any(offset)  # the new sensor at the scan's origin: hidden map points left out
            for b, sc_src in scenes.items():
                if "scene-nocomp" in sources:
                    sc = sc_src.scene("00", i, same_origin=here)
                    srcs[f"scene-nocomp[{b}]"] = (sc.xyz, scene_ranks(sc), {})
                if "scene" in sources and i in comp:
                    sc = sc_src.scene("00", i, completion=comp[i][confident], same_origin=here)
                    srcs[f"scene[{b}]"] = (sc.xyz, scene_ranks(sc), {}, sc.stats)
            for name, spec in srcs.items():
                if name.split("[")[0] not in sources:
                    continue
                xyz, secondary, extra = spec[:3]
                names.append(name) if name not in names else None
                for method in methods:
                    t0 = time.perf_counter()
                    res = resample(xyz, sensor, ResampleConfig(method=method, mount_offset=offset, **extra),
                                   secondary=secondary)
                    row = {"target": target, "scan": i, "source": name, "method": method,
                           "seconds": time.perf_counter() - t0, **score(res, true, args.range)}
                    if name == "fused":
                        row.update(fz.stats)
                    if len(spec) > 3:
                        row.update({f"scene_{k}": v for k, v in spec[3].items()})
                    rows.append(row)
                    print(f"{target:7s} scan {i:3d} {name:26s} {method:8s} "
                          + " ".join(f"{k} {row[k]:.3f}" for k in METRICS), flush=True)
    print("\n| target | source | method | CD (m) | cov 0.1 | cov 0.2 | prec 0.2 | ring err | same ray |")
    print("|---|---|---|---|---|---|---|---|---|")
    targets = list(dict.fromkeys(r["target"] for r in rows))
    for target in targets:
        for name in names:
            for method in methods:
                sel = [r for r in rows if (r["target"], r["source"], r["method"]) == (target, name, method)]
                if not sel:
                    continue
                m = {k: float(np.mean([r[k] for r in sel])) for k in METRICS}
                print(f"| {target} | {name} | {method} | {m['cd']:.3f} | {m['cov_0.1']:.3f} | {m['cov_0.2']:.3f} | "
                      f"{m['prec_0.2']:.3f} | {m['ring_err']:.3f} | {m['same_ray']:.3f} |")
    for target in targets:
        per = {(r["source"], r["scan"]): r["cd"] for r in rows if (r["target"], r["method"]) == (target, "zbuffer")}
        for name in names:
            if name.startswith("scene") and ("raw", scans[0]) in per:
                wins = sum(per[(name, i)] < per[("raw", i)] for i in scans if (name, i) in per)
                print(f"{target}: {name} beats raw on CD in {wins}/{len(scans)} scans")
    print()
    for line in check_criteria(rows, targets, builds):
        print(line)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
