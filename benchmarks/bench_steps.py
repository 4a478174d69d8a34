"""Completion quality against cost: solvers and step counts on the fidelity matrix's synthetic worlds.

For every setting (a solver of ``lidpm_model.samplers.SOLVERS`` at 4, 6, 8, 10, 12 and 20 steps from t0 = 300,
DDPM at all t0 steps, and the paper's setting again with another seed to show the noise floor), every evaluated
scan of each world is completed the way ``lidpm-data complete`` does it (``pipelines.complete.complete_batch``:
the bundled tiny diffusion model + the bundled refine-tiny model by default, γ = 6) and scored:

* completion CD (m) and IoU at 0.2 m (dataset-level TP / FP / FN, LiDiff's protocol) of the refined completion
  against its ground truth: the world's static map (every scan's static points, 0.1 m voxels, as LiDiff's
  ``map_from_scans``) cut by ``lidpm_data.metrics.ground_truth_for_scan``; also the CD of the unrefined output;
* resimulation CD (m) per target of ``fidelity_resample.py``: the fused scene (scan + completed points where it
  saw nothing; ``complete --resample``'s default source) z-buffered with the target sensor at the target mount,
  against the exact mesh cast by that sensor there;
* seconds per scan: wall clock and process CPU time of ``complete_batch`` (model loading excluded, refinement
  included), torch on one thread.

Worlds: ``hdl64e`` (targets 64to32, 32up, 64fwd) and ``hdl32e`` (target 32to64), seed 7, 40 scans, scans 4, 8,
..., 32. Completions are cached in ``--work`` per (world, setting, scan), so a killed run resumes where it
stopped (``--cached-only`` scores what the cache holds, e.g. settings run on fewer scans). The paper's setting
runs first (the reference of the last column), then the others cheapest first; each
prints its row when its scans are done::

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python benchmarks/bench_steps.py --json steps.json --plot steps.png
    .venv/bin/python benchmarks/bench_steps.py --worlds hdl64e --scans 8,16 --settings dpm++2m-sde:4,dpm++2m-sde:20
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from fidelity_resample import MOVING, TARGETS, score, world  # noqa: E402

from lidpm_data.drive.fusion import fuse  # noqa: E402
from lidpm_data.formats import kitti  # noqa: E402
from lidpm_data.geometry import dedupe  # noqa: E402
from lidpm_data.metrics import MetricsAccumulator, crop_prediction, ground_truth_for_scan  # noqa: E402
from lidpm_data.sensors import get_sensor  # noqa: E402
from lidpm_data.sensors.resample import ResampleConfig, cast_mesh, resample  # noqa: E402
from lidpm_data.synth import load_truth  # noqa: E402

STEP_COUNTS = (4, 6, 8, 10, 12, 20)
PAPER = "dpm++2m-sde:20"
MAP_VOXEL = 0.1  # LiDiff's map_from_scans voxel (m)


@dataclass(frozen=True)
class Setting:
    """``solver:steps[:seed]``; the solver ``ddpm`` takes t0 steps (its ``steps`` is ignored)."""

    solver: str
    steps: int
    seed: int = 0

    @classmethod
    def parse(cls, text: str) -> Setting:
        parts = text.split(":")
        if parts[0] == "ddpm":
            return cls("ddpm", 0, int(parts[2]) if len(parts) > 2 else 0)
        return cls(parts[0], int(parts[1]), int(parts[2]) if len(parts) > 2 else 0)

    def calls(self, t0: int) -> int:
        """Network calls (each a batched cond + uncond forward) per scan."""
        return t0 if self.solver == "ddpm" else self.steps

    @property
    def name(self) -> str:
        base = "ddpm" if self.solver == "ddpm" else f"{self.solver}:{self.steps}"
        return base + (f":{self.seed}" if self.seed else "")

    def options(self) -> dict:
        if self.solver == "ddpm":
            return {"sampler": "ddpm", "seed": self.seed}
        return {"sampler": "dpm-solver", "solver": self.solver, "steps": self.steps, "seed": self.seed}


def default_settings() -> list[str]:
    from lidpm_model.samplers import SOLVERS

    out = [f"{s}:{n}" for n in STEP_COUNTS for s in SOLVERS]
    return [*out, f"{PAPER}:1", "ddpm"]


class WorldCase:
    """One world: its scans, poses, completion ground truths and the true scan of each target."""

    def __init__(self, root: Path, scans: list[int], targets: list[str], max_range: float):
        self.root = root
        self.velodyne = root / "sequences" / "00" / "velodyne"
        truth = load_truth(root / "sequences" / "00")
        seq = kitti.open_sequence(root, "00")
        static, labels = [], []
        self.scans: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for i in range(len(seq)):
            pts, lab = seq.read(i)
            pose = truth.lidar_poses[i]
            keep = (lab & 0xFFFF) < MOVING
            static.append(pts[keep, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3])
            labels.append(lab[keep])
            if i in scans:
                self.scans[i] = (pts[:, :3], lab)
        world_map = dedupe(np.concatenate(static), np.concatenate(labels) & 0xFFFF, MAP_VOXEL).points
        self.gt = {i: ground_truth_for_scan(world_map, truth.lidar_poses[i], self.scans[i][0]) for i in scans}
        self.true: dict[tuple[str, int], object] = {}
        for target in targets:
            _, dst, offset = TARGETS[target]
            mount = np.eye(4)
            mount[:3, 3] = offset
            for i in scans:
                self.true[target, i] = cast_mesh(truth.vertices, truth.triangles, get_sensor(dst),
                                                 pose=truth.lidar_poses[i] @ mount)
        self.targets = targets
        self.max_range = max_range


def complete_scan(case: WorldCase, i: int, setting: Setting, args, cache: Path) -> dict | None:
    """The refined and unrefined completion of scan ``i`` with ``setting`` and their seconds (cached; None when
    it is not cached and ``--cached-only``)."""
    path = cache / f"{i:06d}.npz"
    if path.is_file():
        z = np.load(path)
        return {k: z[k] for k in z.files}
    if args.cached_only:
        return None
    import torch

    from pipelines.complete import CompleteConfig, complete_batch, completion_model, file_inputs

    cfg = CompleteConfig(checkpoint=args.ckpt, refine=args.refine_ckpt, t0=args.t0, **setting.options())
    inp = file_inputs([case.velodyne / f"{i:06d}.bin"], cfg, cfg.n_cond or completion_model(cfg).card.n_cond)
    with torch.no_grad():
        wall, cpu = time.perf_counter(), time.process_time()
        done = complete_batch(inp, cfg)[0]
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    out = {"refined": done.points, "diffusion": done.diffusion_points if done.diffusion_points is not None
           else done.points, "wall": np.float64(wall), "cpu": np.float64(cpu),
           "refine_wall": np.float64(done.refine_seconds)}
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **out)
    tmp.replace(path)
    return out


def evaluate(case: WorldCase, setting: Setting, args) -> dict | None:
    """The row of one (world, setting): means over the world's scans (those cached, with ``--cached-only``;
    None if there is none)."""
    cache = args.work / "steps" / f"{case.root.name}_{Path(args.ckpt).stem}" / setting.name.replace(":", "_")
    refined, unrefined = MetricsAccumulator(), MetricsAccumulator()
    resim: dict[str, list[float]] = {t: [] for t in case.targets}
    walls, cpus, done = [], [], []
    for i, (pts, lab) in case.scans.items():
        c = complete_scan(case, i, setting, args, cache)
        if c is None:
            continue
        done.append(i)
        walls.append(float(c["wall"]))
        cpus.append(float(c["cpu"]))
        refined.update(crop_prediction(c["refined"]), case.gt[i])
        unrefined.update(crop_prediction(c["diffusion"]), case.gt[i])
        fz = fuse(pts, c["refined"], labels=lab)
        for target in case.targets:
            offset = TARGETS[target][2]
            sensor = case.true[target, i].sensor
            res = resample(fz.xyz, sensor, ResampleConfig(method="zbuffer", mount_offset=offset),
                           secondary=~fz.observed)
            resim[target].append(score(res, case.true[target, i], args.range)["cd"])
    if not done:
        return None
    s, u = refined.summary(), unrefined.summary()
    return {"world": case.root.name, "setting": setting.name, "solver": setting.solver,
            "steps": setting.calls(args.t0), "seed": setting.seed, "scans": done,
            "cd": s["cd"], "cd_std": s["cd_std"], "iou_0.2": s["iou_0.2"], "cd_unrefined": u["cd"],
            "resim_cd": {t: float(np.mean(v)) for t, v in resim.items()},
            "wall": float(np.mean(walls)), "cpu": float(np.mean(cpus)),
            "per_scan_cd": [m.cd for m in refined.scans],
            "per_scan_iou_counts": [[m.counts[0.2].tp, m.counts[0.2].fp, m.counts[0.2].fn] for m in refined.scans],
            "per_scan_resim": {t: v for t, v in resim.items()}}


def relative(row: dict, rows: list[dict]) -> dict[str, float]:
    """The row against the paper setting on the same scans: CD ratio, IoU 0.2 difference, resimulation CD ratio
    (mean of the targets); NaN without the reference."""
    ref = next((p for p in rows if p["world"] == row["world"] and p["setting"] == PAPER), None)
    nan = {"cd": float("nan"), "iou": float("nan"), "resim": float("nan")}
    if ref is None or not set(row["scans"]) <= set(ref["scans"]):
        return nan
    at = [ref["scans"].index(i) for i in row["scans"]]

    def iou(counts: list[list[int]]) -> float:
        tp, fp, fn = np.sum(counts, axis=0)
        return float(tp / (tp + fp + fn + 1e-15))

    resim = [np.mean(row["per_scan_resim"][t]) / np.mean([ref["per_scan_resim"][t][k] for k in at])
             for t in row["per_scan_resim"]]
    return {"cd": float(np.mean(row["per_scan_cd"]) / np.mean([ref["per_scan_cd"][k] for k in at])),
            "iou": iou(row["per_scan_iou_counts"]) - iou([ref["per_scan_iou_counts"][k] for k in at]),
            "resim": float(np.mean(resim))}


def print_table(rows: list[dict]) -> None:
    print("\n| world | setting | network calls | scans | CPU s/scan | s/scan wall | CD (m) | CD / 20-step | IoU 0.2 | "
          "IoU - 20-step | CD unrefined | resim CD (fused, zbuffer) | resim / 20-step |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        rel = relative(r, rows)
        resim = ", ".join(f"{t} {v:.3f}" for t, v in r["resim_cd"].items())
        cells = [r["world"], r["setting"], r["steps"], len(r["scans"]), f"{r['cpu']:.1f}", f"{r['wall']:.1f}",
                 f"{r['cd']:.4f}", f"{rel['cd']:.3f}", f"{r['iou_0.2']:.4f}", f"{rel['iou']:+.4f}",
                 f"{r['cd_unrefined']:.4f}", resim, f"{rel['resim']:.3f}"]
        print("| " + " | ".join(str(c) for c in cells) + " |")
    print("(ratios and differences against the 20-step paper setting on the same scans)")


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    worlds = list(dict.fromkeys(r["world"] for r in rows))
    panels = [("cd", "completion CD / 20-step CD"), ("iou", "completion IoU 0.2 - 20-step IoU"),
              ("resim", "resimulation CD / 20-step")]
    fig, axes = plt.subplots(len(worlds), len(panels), figsize=(5 * len(panels), 3.6 * len(worlds)), squeeze=False)
    def value(r: dict, key: str) -> float:
        return relative(r, rows)[key]

    for w, wname in enumerate(worlds):
        mine = [r for r in rows if r["world"] == wname]
        for p, (key, label) in enumerate(panels):
            ax = axes[w][p]
            for solver in dict.fromkeys(r["solver"] for r in mine):
                sel = sorted((r for r in mine if r["solver"] == solver and r["seed"] == 0), key=lambda r: r["steps"])
                style = dict(marker="*", markersize=12, linestyle="none") if solver == "ddpm" else dict(marker="o")
                ax.plot([r["steps"] for r in sel], [value(r, key) for r in sel], label=solver, **style)
            for r in (r for r in mine if r["seed"] != 0):
                ax.plot([r["steps"]], [value(r, key)], marker="x", color="k", linestyle="none",
                        label=f"{r['setting']} (another seed)")
            ax.set_xscale("log")
            ticks = sorted({r["steps"] for r in mine})
            ax.set_xticks(ticks, [str(t) for t in ticks])
            ax.minorticks_off()
            ax.set_xlabel("network calls per scan (log)")
            ax.set_ylabel(label if key != "resim" else f"{label} (mean of targets)")
            ax.axhline(1.0 if key != "iou" else 0.0, color="grey", linewidth=0.8)
            if key == "cd":
                ax.axhline(1.01, color="grey", linewidth=0.8, linestyle=":")
            ax.set_title(wname)
            ax.grid(alpha=0.3)
        axes[w][0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worlds", default="hdl64e,hdl32e", help="hdl64e (targets 64to32, 32up, 64fwd), hdl32e (32to64)")
    ap.add_argument("--targets", default=",".join(TARGETS), help="resimulation targets (those of the worlds run)")
    ap.add_argument("--settings", default=None, help="comma list of solver:steps[:seed] or ddpm (default: all)")
    ap.add_argument("--scans", default="4,8,12,16,20,24,28,32")
    ap.add_argument("--world-scans", type=int, default=40)
    ap.add_argument("--seed", type=int, default=7, help="world seed")
    ap.add_argument("--t0", type=int, default=300)
    ap.add_argument("--range", type=float, default=48.0, help="resimulation metrics within this range (m)")
    ap.add_argument("--checkpoint", default=None, help="diffusion checkpoint (default: the bundled one)")
    ap.add_argument("--refine", default=None, help="CKPT, bundled or none (default: as `complete`)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--work", type=Path, default=Path("/tmp/lidpm_fidelity"), help="worlds + completions cache")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--plot", type=Path, default=None)
    ap.add_argument("--cached-only", action="store_true", help="score the cached completions only (a setting "
                                                               "with none is left out)")
    ap.add_argument("--report", default=None, help="comma list of --json files of earlier runs (e.g. settings "
                                                   "split over two processes): print their table and plot only")
    args = ap.parse_args()
    if args.report:
        rows = [r for f in args.report.split(",") for r in json.loads(Path(f).read_text())]
        rows.sort(key=lambda r: (r["world"], r["setting"] != PAPER, r["steps"], r["seed"]))
        print_table(rows)
        if args.plot:
            plot(rows, args.plot)
        return
    import torch

    from pipelines.complete import CompleteConfig, completion_model, default_checkpoint, resolve_refine

    torch.set_num_threads(args.threads)
    args.ckpt = args.checkpoint or default_checkpoint()
    args.refine_ckpt = resolve_refine(args.refine, args.checkpoint)
    completion_model(CompleteConfig(checkpoint=args.ckpt, refine=args.refine_ckpt))  # loaded once per process
    import diffusers  # noqa: F401  (its import is not a completion's cost either)

    settings = [Setting.parse(s) for s in (args.settings.split(",") if args.settings else default_settings())]
    settings.sort(key=lambda s: (s.name != PAPER, s.calls(args.t0), s.seed))  # the reference first, then cheapest
    scans = [int(v) for v in args.scans.split(",")]
    wanted = args.targets.split(",")
    args.work.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    for sensor in args.worlds.split(","):
        targets = [t for t in wanted if TARGETS[t][0] == sensor]
        t = time.perf_counter()
        case = WorldCase(world(args.work, sensor, args.world_scans, args.seed), scans, targets, args.range)
        print(f"world {case.root.name}: {len(scans)} scans, targets {', '.join(targets)} "
              f"({time.perf_counter() - t:.0f} s to prepare)", flush=True)
        for setting in settings:
            row = evaluate(case, setting, args)
            if row is None:
                continue
            rows.append(row)
            print(f"{row['world']} {row['setting']:16s} calls {row['steps']:3d} scans {len(row['scans'])} "
                  f"CD {row['cd']:.4f} "
                  f"IoU0.2 {row['iou_0.2']:.4f} resim " + " ".join(f"{k} {v:.3f}" for k, v in row["resim_cd"].items())
                  + f" | {row['wall']:.1f} s wall, {row['cpu']:.1f} CPU s per scan", flush=True)
            if args.json:
                args.json.write_text(json.dumps(rows, indent=1))
    print_table(rows)
    if args.plot:
        plot(rows, args.plot)
        print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
