"""A diffusion checkpoint's completions scored on the worlds the bundle is judged on: one stage of a fine-tune.

Worlds (each built once under ``--work`` and reused):

* ``demo``: the demo's world (``lidpm-data demo``: synthetic sequence 00, 12 scans, seed 0), its completed scans
  0, 6, 11, against the ground truth;
* ``seed5``: a second synthetic world (seed 5) no model was tuned on, the same scans (``seedN``: any seed's);
* ``sfnd``: the real SFND drive (``../shared/data/SFND_Lidar_Obstacle_Detection``, 22 KITTI HDL-64E scans, no
  poses, no labels) built label-free (``lidpm-data build DRIVE STORE --poses kiss-icp``, all 22 scans), its
  held-out scans 16-21 against the drive's label-free map (the store's ground truth). A fine-tune may train on
  scans 0-15 only (its training store is built from those scans alone, so their map never saw 16-21).

Each world: ``complete`` with the checkpoint and the refinement network (``--refine``, default the bundled one;
DPM-Solver, 20 steps, γ = 6, one sample per seed of ``--seeds``, default 0), then ``evaluate`` of the completion
(the refined cloud) and, with ``--baselines``, of the raw scan. ``--scans all`` scores every scan of the synthetic
worlds (12) and the drive's six held-out ones: two checkpoints compared on the same scans and seeds give paired
differences whose spread says what a margin is worth. ``--diffusion-from TAG`` scores a refinement checkpoint
alone: the diffusion outputs of the stored run ``TAG`` (same worlds, scans and seeds, completed before) are refined
again with ``--refine`` (:func:`refine_stored`, the same network call and post-processing as ``complete``; the
bundled refiner on a bundled run reproduces its stored cloud exactly), so a refiner costs a second a scan instead of
a sampling run. ``--fused`` also scores the fused scene that ``complete`` builds from the first two seeds' completions
(the first gated by the second: the confidence rule's two samples, as ``complete --seed S`` draws them for S, S + 1)
against the raw scan, on the same ground truth (:func:`fused_rows`). One JSON line per world and seed (and with
``--fused`` one per world, ``"stage": "fused"``) goes to stdout and to ``--results`` (appended). Run::

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python benchmarks/bench_finetune.py --checkpoint bundled --tag bundled
    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python benchmarks/bench_finetune.py --tag s500 \\
        --checkpoint RUN/checkpoints/step_0000500.pt --worlds demo,sfnd,seed5
    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python benchmarks/bench_finetune.py --tag s500 \
        --checkpoint RUN/checkpoints/step_0000500.pt --worlds demo,sfnd,seed5 --scans all --seeds 0,1
    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python benchmarks/bench_finetune.py --tag r1000 --diffusion-from bundled \
        --refine REFINE_RUN/checkpoints/step_0001000.pt --worlds demo,sfnd,seed5 --scans all --seeds 0,1
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_finetune.py --tag fz --diffusion-from bundled --refine bundled \
        --worlds sfnd,demo --scans all --seeds 0,1 --fused
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DRIVE = Path(__file__).resolve().parents[2] / "shared/data/SFND_Lidar_Obstacle_Detection/src/sensors/data/pcd/data_1"
#: world -> (how it is made, the scans scored)
WORLDS = {"demo": ({"seed": 0}, [0, 6, 11]), "seed5": ({"seed": 5}, [0, 6, 11]),
          "sfnd": ({"drive": DRIVE}, list(range(16, 22)))}
#: ``--scans all``: every scan of each world that may be scored (the drive's held-out ones only)
ALL_SCANS = {"demo": list(range(12)), "seed5": list(range(12)), "sfnd": list(range(16, 22))}


def world_spec(name: str) -> tuple[dict, list[int], list[int]]:
    """How world ``name`` is made, its default scans and all its scans: one of :data:`WORLDS`, or ``seedN``, the
    demo's kind of world with seed N (a world no model has seen, for a final check)."""
    if name in WORLDS:
        return (*WORLDS[name], ALL_SCANS[name])
    if name.startswith("seed") and name[4:].isdigit():
        return {"seed": int(name[4:])}, [0, 6, 11], list(range(12))
    raise SystemExit(f"--worlds: unknown world {name!r} (demo, sfnd, seedN)")
SHOWN = ("cd", "jsd_3d", "jsd_bev", "iou_0.5", "iou_0.2", "iou_0.1", "precision", "recall", "fscore")


def world_store(name: str, work: Path) -> Path:
    """The world's store under ``work`` (built when missing)."""
    from lidpm_data.synth import SynthConfig, generate_world
    from pipelines.build import build

    how = world_spec(name)[0]
    store = work / f"{name}.zarr"
    if (store / "zarr.json").is_file() or (store / ".zgroup").is_file() or store.is_dir():
        return store
    if "drive" in how:
        if not Path(how["drive"]).is_dir():
            raise SystemExit(f"{how['drive']}: the SFND drive is not there")
        build(how["drive"], store, poses="kiss-icp")
    else:  # the demo's world: one sequence, 12 scans, the synth defaults
        world = generate_world(work / f"{name}_world", SynthConfig(sequences=["00"], n_scans=12, seed=how["seed"]))
        build(world, store)
    return store


def refine_stored(store_path: Path, source: str, run: str, refine: str, scans: list[int]) -> float:
    """Run ``run`` of the store: the diffusion outputs of run ``source`` (its scans among ``scans``) refined with
    the checkpoint ``refine`` as ``complete`` refines (:func:`pipelines.complete.refine_clouds`: one network call,
    then the post-processing against the scan's condition). Returns the seconds it took."""
    from lidpm_data.store import open_store
    from pipelines.complete import CompleteConfig, model_digests, refine_clouds, store_inputs

    t = time.perf_counter()
    store = open_store(store_path, mode="a")
    stored = store.run_config(source)
    if stored.get("refine") is None:
        raise SystemExit(f"--diffusion-from {source}: that run of {store_path} was not refined")
    cfg = CompleteConfig(**{k: v for k, v in stored.items() if k in CompleteConfig.model_fields}).model_copy(
        update={"refine": refine})
    keys = [k for k in store.run_keys(source) if k[1] in set(scans)]
    if {i for _, i in keys} != set(scans):
        raise SystemExit(f"--diffusion-from {source}: {store_path} lacks scans "
                         f"{sorted(set(scans) - {i for _, i in keys})} of that run")
    store.create_run(run, {**stored, "run": run, "refine": refine, "models": model_digests(cfg),
                           "diffusion_from": source})
    for s in store_inputs(store, keys, cfg, cfg.n_cond):
        diffused = store.read_run(source, *s.key, stage="diffusion")
        refined = refine_clouds([diffused], [s.cond], cfg)[0]
        store.write_run(run, *s.key, refined, dict(store.run_attrs(source, *s.key)), diffusion=diffused)
    return time.perf_counter() - t


def fused_rows(store_path: Path, runs: tuple[str, str], scans: list[int]) -> dict:
    """The fused scenes of run ``runs[0]``'s completions gated by run ``runs[1]``'s (``fuse`` with
    ``confident_mask``'s defaults, as ``complete`` fuses) and the raw scan within 3.5-50 m (``evaluate``'s ``scan``
    baseline), scored against each scan's ground truth under LiDiff's protocol: {fused, scan: summary, per_scan}."""
    import numpy as np

    from lidpm_data import metrics as M
    from lidpm_data.drive.confidence import ConfidenceConfig, confident_mask
    from lidpm_data.drive.fusion import fuse
    from lidpm_data.geometry import range_mask
    from lidpm_data.store import open_store

    st = open_store(store_path)
    acc = {"fused": M.MetricsAccumulator(), "scan": M.MetricsAccumulator()}
    per_scan, kept = {}, []
    seq = st.run_keys(runs[0])[0][0]
    map_points = np.asarray(st.read_map(seq)[0])  # the drive's map, read once for every scan's ground truth
    for i in scans:
        raw = st.read_raw(seq, i)[0][:, :3]
        gt = M.ground_truth_for_scan(map_points, st.pose(seq, i), raw)
        c0, c1 = (st.read_run(r, seq, i) for r in runs)
        fz = fuse(raw, c0, confident=confident_mask(c0, raw, [c1], ConfidenceConfig()))
        kept.append(fz.stats["kept_share"])
        one = M.MetricsAccumulator()
        for a in (acc["fused"], one):
            a.update(M.crop_prediction(fz.xyz), gt)
        acc["scan"].update(M.crop_prediction(raw[range_mask(raw, 3.5, 50.0)]), gt)
        scores = one.summary()
        per_scan[str(i)] = {k: round(float(scores[k]), 4) for k in ("cd", "iou_0.2")}
    out = {k: {m: round(float(a.summary()[m]), 4) for m in SHOWN} for k, a in acc.items()}
    return {**out, "kept_share": round(float(np.mean(kept)), 4), "per_scan": per_scan}


def main() -> None:
    from lidpm_data.drive.confidence import ConfidenceConfig
    from pipelines.complete import CompleteConfig, default_checkpoint, default_refine_checkpoint, run_completion
    from pipelines.report import MODEL, evaluate_store

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="bundled", help="diffusion checkpoint ('bundled': the bundled one)")
    ap.add_argument("--refine", default="bundled", help="refinement checkpoint ('bundled', or 'none')")
    ap.add_argument("--tag", required=True, help="the run's name in each store and in the results")
    ap.add_argument("--worlds", default="demo,sfnd", help="comma-separated: demo, sfnd, seed5 (seedN: any seed)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/lidpm_bench_finetune"), help="the worlds' stores")
    ap.add_argument("--results", type=Path, default=None, help="append the JSON lines here")
    ap.add_argument("--baselines", action="store_true", help="also score the raw scan")
    ap.add_argument("--seeds", default="0", help="comma-separated sampling seeds, one completion each")
    ap.add_argument("--diffusion-from", default=None, metavar="TAG",
                    help="refine the stored diffusion outputs of run TAG with --refine (no sampling)")
    ap.add_argument("--fused", action="store_true", help="also score the fused scene of the first two seeds "
                                                         "against the raw scan")
    ap.add_argument("--scans", default="default", choices=("default", "all"),
                    help="default: the worlds' three (six) scans; all: every scan a world may be scored on")
    args = ap.parse_args()
    seeds = [int(x) for x in args.seeds.split(",")]

    ckpt = default_checkpoint() if args.checkpoint == "bundled" else Path(args.checkpoint)
    refine = {"bundled": str(default_refine_checkpoint()), "none": None}.get(args.refine, args.refine)
    if args.fused and len(seeds) < 2:
        ap.error("--fused gates the first seed's completion by the second's: give --seeds with two seeds")
    if args.diffusion_from is not None and refine is None:
        ap.error("--diffusion-from refines a stored run again: give a --refine checkpoint (or bundled)")
    args.work.mkdir(parents=True, exist_ok=True)
    for name in args.worlds.split(","):
        store = world_store(name, args.work)
        _, default, every = world_spec(name)
        scans = default if args.scans == "default" else every
        for seed in seeds:
            run = args.tag if seed == 0 else f"{args.tag}-seed{seed}"  # seed 0 keeps the run name it always had
            if args.diffusion_from is not None:
                source = args.diffusion_from if seed == 0 else f"{args.diffusion_from}-seed{seed}"
                seconds = refine_stored(store, source, run, refine, scans)
            else:
                cfg = CompleteConfig(checkpoint=str(ckpt), refine=refine, seed=seed,
                                     confidence=ConfidenceConfig(samples=1))
                t = time.perf_counter()
                run_completion(store, cfg, run_name=run, scans=set(scans), scheduler="synchronous", force=True)
                seconds = time.perf_counter() - t
            ev = evaluate_store(store, run, ["scan"] if args.baselines else [], max_images=0)
            row = {"tag": args.tag, "world": name, "seed": seed, "refine": refine,
                   "checkpoint": str(ckpt) if args.diffusion_from is None else f"run {args.diffusion_from}",
                   "scans": scans, "complete_s": round(seconds, 1)}
            for method, values in ev.summary().items():
                row[method] = {k: round(float(values[k]), 4) for k in SHOWN if k in values}
            # per scan, for paired differences between checkpoints
            row["per_scan"] = {str(r.index): {k: round(v, 4) for k, v in r.results[MODEL].metrics().items()
                                              if k in ("cd", "iou_0.2")} for r in ev.records}
            emit(row, args.results)
        if args.fused:
            runs = tuple(args.tag if sd == 0 else f"{args.tag}-seed{sd}" for sd in seeds[:2])
            emit({"tag": args.tag, "world": name, "stage": "fused", "seeds": seeds[:2], "refine": refine,
                  "scans": scans, **fused_rows(store, runs, scans)}, args.results)


def emit(row: dict, results: Path | None) -> None:
    """One JSON line to stdout and, when given, appended to ``results``."""
    line = json.dumps(row)
    print(line, flush=True)
    if results is not None:
        with open(results, "a") as f:
            f.write(line + "\n")


if __name__ == "__main__":
    main()
