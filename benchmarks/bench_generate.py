"""Generated scenes vs their start clouds vs the synthetic world's scans of the same layout type.

A synthetic world (``lidpm-data synth``, seed 7: not the bundled models' seed-11 training world; 75 scans 2 m
apart, HDL-64E; its left turn's reference line of radius 21.75 m puts the road centre on the 20 m radius of
the ``turn`` layout) is built into a store (``lidpm-data build``: GT map crops). Its scans are sorted by what
lies ahead: **straight** (the turn at least 50 m ahead: scans 0-4) and **turn** (the turn starting 9-15 m
ahead: scans 22-25). The world has no junction, so **crossing** scenes are compared with the straight scans.

Per layout, ``--scenes`` scenes come from ``pipelines.generate.run_generation`` (what ``lidpm-data generate``
runs; bundled tiny model + bundled refinement, DPM-Solver 20 steps from t0 = 300, γ = 0, ``--resample hdl64e``).
Clouds compared (all in the sensor frame, within 50 m):

* ``start``: the layout's start cloud (2K unique points; its 10 copies give the same normalized histogram);
* ``diffusion``: the post-processed diffusion output (≈20K points); ``generated``: the refined scene (≈120K);
* ``layout surface, no model``: the baseline without a model: the scene's own street (the lots, poles and cars
  of its start cloud) sampled densely by area and cut to as many points as the generated scene;
* ``world GT`` / ``world scan``: the world's other scenes of the same type (the floor a real scene reaches).

against two references of the same type: the world's **GT scenes** (the map crop around each pose: what LiDPM
is trained to produce) and the world's **scans** (the cropped lidar input, 3.5 < d < 50 m). Metrics: JSD 3D and
BEV (``lidpm_data.metrics``, the paper's 0.5 m histograms), mean over every (cloud, reference) pair; the share
of points within 0.2 m of the ground plane (z = −1.73 m; sidewalks are 0.12 m up); a height histogram. JSD
depends on the point count (a 2K cloud fills fewer 0.5 m cells), so the JSDs are also given with every cloud and
reference subsampled to the same 2,000 random points (mean of 3 draws). Finally the resampled scans
(``--resample hdl64e``) of the generated scenes, of the start clouds and of the dense layout surfaces against the
world's raw HDL-64E scans.

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python benchmarks/bench_generate.py --work /tmp/bench_generate
    .venv/bin/python benchmarks/bench_generate.py --scenes 1 --steps 3 --picture none     # quick look
    .venv/bin/python benchmarks/bench_generate.py --t0 100 --layouts straight --picture none  # another t0
    .venv/bin/python benchmarks/bench_generate.py --denoiser-check   # the model started from a real GT scene
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lidpm_data.metrics import jsd_3d, jsd_bev  # noqa: E402

GROUND_Z = -1.73
HEIGHT_EDGES = (-np.inf, -0.5, -0.2, 0.2, 1.0, 2.0, 4.0, 8.0, np.inf)  # height above the ground plane (m)
HEIGHT_NAMES = ("<-0.5", "-0.5..-0.2", "±0.2", "0.2..1", "1..2", "2..4", "4..8", ">8")
WORLD_TYPE = {"straight": "straight", "turn": "turn", "crossing": "straight"}  # the world has no junction
EQUAL_POINTS = 2000
PICTURE_POINTS = 60_000
QUANTIZE = "FASTOCTREE"


def world(work: Path, progress=print) -> tuple[Path, Path]:
    """The synthetic world and its built store (cached in ``work``)."""
    from lidpm_data.synth import SynthConfig, generate_world
    from pipelines.build import build

    root, store = work / "world", work / "world.zarr"
    if not (root / "sequences" / "00" / "synth" / "config.json").is_file():
        progress("synth world ...")
        generate_world(root, SynthConfig(sequences=["00"], n_scans=75, step_m=2.0, seed=7, turn_radius=21.75))
    if not (store / ".done").is_file():
        progress("build store ...")
        build(root, store)
        (store / ".done").write_text("ok")
    return root, store


def world_types(root: Path) -> dict[str, list[int]]:
    """Scan indices of each layout type, from the world's street: straight = the turn >= 50 m ahead and the
    street's end >= 50 m behind; turn = the turn begins 9-15 m ahead."""
    meta = json.loads((root / "sequences/00/synth/config.json").read_text())
    step, n = meta["config"]["step_m"], meta["config"]["n_scans"]
    s_turn, s_lo = meta["street"]["s_turn"], meta["street"]["s_lo"]
    s = step * np.arange(n)
    return {"straight": np.flatnonzero((s_turn - s >= 50) & (s - s_lo >= 50)).tolist(),
            "turn": np.flatnonzero((s_turn - s >= 9) & (s_turn - s <= 15)).tolist()}


def generated(work: Path, layout: str, args) -> Path:
    """A generation run per layout (cached: rerun when the settings differ)."""
    from pipelines.complete import default_checkpoint, default_refine_checkpoint
    from pipelines.generate import GenerateConfig, run_generation

    out = work / (f"gen_{layout}" if args.t0 == 300 else f"gen_{layout}_t{args.t0}")
    cfg = GenerateConfig(layout=layout, scenes=args.scenes, seed=args.seed, checkpoint=default_checkpoint(),
                         refine=default_refine_checkpoint(), steps=args.steps, t0=args.t0, resample=["hdl64e"])
    doc = out / "generate.json"
    if doc.is_file():
        old = json.loads(doc.read_text())
        if len(old.get("scenes_written", [])) == args.scenes and old["seed"] == args.seed and (
                old["steps"] == (args.steps or 20)) and old["t0"] == args.t0:
            return out
    t = time.perf_counter()
    res = run_generation(cfg, out, scheduler=args.scheduler)
    print(f"generated {layout}: {len(res.scenes)} scenes in {time.perf_counter() - t:.0f} s "
          f"({np.mean([s.seconds for s in res.scenes]):.1f} s/scene)", flush=True)
    return out


def read_ply(path: Path) -> np.ndarray:
    from lidpm_data.formats.pointio import read_cloud

    return read_cloud(path).xyz


def height_stats(clouds: list[np.ndarray]) -> tuple[float, np.ndarray]:
    h = np.concatenate([c[:, 2] for c in clouds]) - GROUND_Z
    hist = np.histogram(h, bins=np.array(HEIGHT_EDGES))[0] / len(h)
    return float(np.mean(np.abs(h) < 0.2)), hist


def jsd_table(clouds: list[np.ndarray], refs: list[np.ndarray], same: bool = False) -> tuple[float, float]:
    """Mean JSD 3D and BEV over every (cloud, reference) pair (``same``: the clouds are the references; pairs
    of one scene with itself are left out)."""
    j3, jb = [], []
    for a, c in enumerate(clouds):
        for b, r in enumerate(refs):
            if same and a == b:
                continue
            j3.append(jsd_3d(c, r))
            jb.append(jsd_bev(c, r))
    return float(np.mean(j3)), float(np.mean(jb))


def subsample(clouds: list[np.ndarray], n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [c[rng.choice(len(c), n, replace=len(c) < n)] for c in clouds]


def equal_count_jsd(clouds, refs, same=False, draws=3) -> tuple[float, float]:
    vals = [jsd_table(subsample(clouds, EQUAL_POINTS, d), subsample(refs, EQUAL_POINTS, 100 + d), same)
            for d in range(draws)]
    return float(np.mean([v[0] for v in vals])), float(np.mean([v[1] for v in vals]))


def dense_layout(out: Path, names: list[str], counts: list[int]) -> list[np.ndarray]:
    """The baseline without a model: each scene's own street (the same lots, poles and cars as its start cloud:
    they are drawn first from the scene's generator) sampled densely by area, cut to ``counts`` random points."""
    from lidpm_data.synth.layouts import layout_points
    from pipelines.generate import GenerateConfig, resolve_layout, scene_seeds

    doc = json.loads((out / "generate.json").read_text())
    cfg = GenerateConfig(**{k: doc[k] for k in GenerateConfig.model_fields})
    layout = resolve_layout(cfg.layout, cfg.params)
    clouds = []
    for name, n in zip(names, counts, strict=True):
        rng, _ = scene_seeds(cfg.seed, int(name))
        xyz, _ = layout_points(layout, cfg.params, 40.0, rng)
        clouds.append(xyz[np.random.default_rng(int(name)).choice(len(xyz), n, replace=len(xyz) < n)])
    return clouds


def resampled_start(start: list[np.ndarray], seed: int) -> list[np.ndarray]:
    from lidpm_data.sensors import get_sensor
    from lidpm_data.sensors.resample import ResampleConfig, resample

    sensor = get_sensor("hdl64e")
    return [resample(s, sensor, ResampleConfig(seed=seed)).xyz for s in start]


def denoiser_check(store, scan: int = 2, ref: int = 0) -> None:
    """The bundled model started from the world's own GT scene (20K random points of scan ``scan``'s crop) rather
    than from a layout: what its denoising does to a scene that already has the real statistics (γ = 0, and γ = 6
    with the scan's 2K condition), JSD against another straight scan's GT scene."""
    import torch

    from lidpm_model.loader import load_model
    from pipelines.complete import default_checkpoint

    torch.set_num_threads(1)
    model = load_model(default_checkpoint())
    gt, other = store.read_gt("00", scan), store.read_gt("00", ref)
    x = gt[np.random.default_rng(0).choice(len(gt), 20000, replace=False)]
    samples = store.read_samples("00", scan)["scan"]
    cond = torch.from_numpy(samples[np.random.default_rng(1).choice(len(samples), 2000, replace=False)])[None]

    def line(what: str, pts: np.ndarray) -> None:
        print(f"| {what} | {jsd_3d(pts, other):.3f} | {jsd_bev(pts, other):.3f} | "
              f"{100 * height_stats([pts])[0]:.1f} % |")

    print(f"\n| denoising the world's GT scene {scan} (20K points) | JSD 3D vs GT {ref} | JSD BEV vs GT {ref} | "
          "within 0.2 m of ground |\n|---|---|---|---|")
    line("the GT scene itself", x)
    for t0 in (100, 300):
        for gamma in (0.0, 6.0):
            out = model.sample(torch.from_numpy(x)[None], None if gamma == 0 else cond, guidance=gamma, t0=t0,
                               generator=[torch.Generator().manual_seed(0)])[0].numpy()
            line(f"bundled model, t0 = {t0}, γ = {gamma:g}", out)


def picture(path: Path, rows: list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray, str]]) -> None:
    """BEV of each layout: start cloud (label colours), generated scene, its HDL-64E resimulation and the world's
    GT scene of the same type (height colours)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lidpm_data.formats.labels import colour_lut
    from lidpm_data.synth.layouts import BUILDING, CAR, PARKING, POLE, ROAD, SIDEWALK, TERRAIN

    lut = colour_lut() / 255.0
    fig, axes = plt.subplots(len(rows), 4, figsize=(16, 4.1 * len(rows)), constrained_layout=True)
    for k, (name, start, labels, gen, world_gt, world_title) in enumerate(rows):
        resim = gen[1]
        panels = [(start, f"{name}: start cloud ({len(start):,} points × 10)", lut[labels]),
                  (gen[0], f"{name}: generated ({len(gen[0]):,} points)", None),
                  (resim, f"{name}: generated, resampled HDL-64E ({len(resim):,})", None),
                  (world_gt, world_title, None)]
        for ax, (pts, title, colours) in zip(axes[k], panels, strict=True):
            if len(pts) > PICTURE_POINTS:  # a lighter file; the density still shows
                keep = np.random.default_rng(k).choice(len(pts), PICTURE_POINTS, replace=False)
                pts = pts[keep]
                colours = None if colours is None else colours[keep]
            if colours is None:
                colours = plt.cm.viridis(np.clip((pts[:, 2] - GROUND_Z) / 6.0, 0, 1))
            size = 4.0 if len(pts) < 5000 else 0.15
            ax.scatter(pts[:, 0], pts[:, 1], c=colours, s=size, linewidths=0)
            ax.plot([0], [0], "r^", ms=6)
            ax.set_xlim(-50, 50)
            ax.set_ylim(-50, 50)
            ax.set_aspect("equal")
            ax.set_title(title, fontsize=9)
            ax.tick_params(labelsize=7)
        names = {ROAD: "road", PARKING: "parking", SIDEWALK: "sidewalk", TERRAIN: "terrain", BUILDING: "façade",
                 CAR: "car", POLE: "pole"}
        axes[k][0].legend(handles=[plt.Line2D([], [], ls="", marker="o", ms=4, color=lut[lab], label=n)
                                   for lab, n in names.items()], fontsize=6, loc="lower left", ncol=2)
    fig.suptitle("lidpm-data generate: BEV, sensor at the red triangle, x forward; colours: layout surfaces "
                 "(start) / height above the road 0-6 m (others)", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, dpi=80)
    plt.close(fig)
    from PIL import Image

    img = Image.open(buf).convert("RGB")
    if QUANTIZE == "none":
        img.save(path, optimize=True)
    else:  # a palette PNG: a quarter of the bytes
        img.quantize(colors=256, method=getattr(Image.Quantize, QUANTIZE)).save(path, optimize=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_generate"))
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--t0", type=int, default=300)
    ap.add_argument("--layouts", default="straight,turn,crossing")
    ap.add_argument("--scheduler", default="auto")
    ap.add_argument("--denoiser-check", action="store_true", help="only: the bundled model started from a GT scene")
    ap.add_argument("--picture", type=Path, default=Path(__file__).resolve().parents[1] / "docs" /
                    "generate_layouts.png")
    args = ap.parse_args()
    from lidpm_data.formats import kitti
    from lidpm_data.store import open_store

    args.work.mkdir(parents=True, exist_ok=True)
    root, store_path = world(args.work)
    store = open_store(store_path)
    if args.denoiser_check:
        denoiser_check(store)
        return
    types = world_types(root)
    print(f"world scans by type: {types}")
    raw_seq = kitti.open_sequence(root, "00")
    refs = {t: {"gt": [store.read_gt("00", i) for i in idx], "scan": [store.read_input("00", i) for i in idx],
                "raw": [raw_seq.read_scan(i)[:, :3] for i in idx]} for t, idx in types.items()}
    rows, pics = [], []
    for layout in args.layouts.split(","):
        out = generated(args.work, layout, args)
        names = sorted(p.stem for p in (out / "ply").glob("*.ply"))[: args.scenes]
        start = [read_ply(out / "start" / f"{n}.ply") for n in names]
        from lidpm_data.formats.pointio import read_cloud

        labels = read_cloud(out / "start" / f"{names[0]}.ply").label
        diff = [read_ply(out / "diffusion" / f"{n}.ply") for n in names]
        gen = [read_ply(out / "ply" / f"{n}.ply") for n in names]
        rs = kitti.open_sequence(out / "resampled_hdl64e", "00")
        gen_rs = [rs.read_scan(rs.scan_ids.index(n))[:, :3] for n in names]
        dense = dense_layout(out, names, [len(g) for g in gen])
        dense_rs = resampled_start(dense, args.seed)
        start_rs = resampled_start(start, args.seed)
        wt = WORLD_TYPE[layout]
        ref = refs[wt]
        kinds = [("start (layout)", start, False), ("diffusion output", diff, False),
                 ("generated (refined)", gen, False), ("layout surface, no model (as many points)", dense, False)]
        for what, clouds, _ in kinds:
            rows.append((layout, wt, what, np.mean([len(c) for c in clouds]), *jsd_table(clouds, ref["gt"]),
                         *jsd_table(clouds, ref["scan"]), *equal_count_jsd(clouds, ref["gt"]),
                         *height_stats(clouds)))
        for what, key in (("world GT scenes (other scans)", "gt"), ("world scans (other scans)", "scan")):
            clouds = ref[key]
            rows.append((layout, wt, what, np.mean([len(c) for c in clouds]),
                         *jsd_table(clouds, ref["gt"], key == "gt"), *jsd_table(clouds, ref["scan"], key == "scan"),
                         *equal_count_jsd(clouds, ref["gt"], key == "gt"), *height_stats(clouds)))
        for what, clouds, same in (("start, resampled HDL-64E", start_rs, False),
                                   ("generated, resampled HDL-64E", gen_rs, False),
                                   ("layout surface, resampled HDL-64E", dense_rs, False),
                                   ("world raw HDL-64E scans (other scans)", ref["raw"], True)):
            rows.append((layout, wt, what, np.mean([len(c) for c in clouds]), np.nan, np.nan,
                         *jsd_table(clouds, ref["raw"], same), np.nan, np.nan, *height_stats(clouds)))
        world_i = types[wt][len(types[wt]) // 2]
        title = (f"world GT scene, scan {world_i} ({wt})" if wt == layout
                 else f"world GT scene, scan {world_i} (no junction in the world: straight)")
        pics.append((layout, start[0], labels, (gen[0], gen_rs[0]), store.read_gt("00", world_i), title))
    if args.picture.name != "none":
        picture(args.picture, pics)
        print(f"picture: {args.picture}")

    print("\n| layout | world type | cloud | points | JSD 3D vs world GT | JSD BEV vs world GT | JSD 3D vs world "
          "scans | JSD BEV vs world scans | JSD 3D / BEV vs GT at 2,000 pts | within 0.2 m of ground |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        layout, wt, what, n, g3, gb, s3, sb, e3, eb, ground, _ = r

        def f(v):
            return "–" if np.isnan(v) else f"{v:.3f}"

        vs_raw = "raw" in what or "resampled" in what
        s_cols = f"{f(s3)} (vs raw) | {f(sb)} (vs raw)" if vs_raw else f"{f(s3)} | {f(sb)}"
        eq = "–" if np.isnan(e3) else f"{e3:.3f} / {eb:.3f}"
        print(f"| {layout} | {wt} | {what} | {n:,.0f} | {f(g3)} | {f(gb)} | {s_cols} | {eq} | {100 * ground:.1f} % |")
    print("\nheight above the ground plane (share of points, %)\n")
    print("| layout | cloud | " + " | ".join(HEIGHT_NAMES) + " |")
    print("|---|---|" + "---|" * len(HEIGHT_NAMES))
    for r in rows:
        print(f"| {r[0]} | {r[2]} | " + " | ".join(f"{100 * v:.1f}" for v in r[-1]) + " |")


if __name__ == "__main__":
    main()
