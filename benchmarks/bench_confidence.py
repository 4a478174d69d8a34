"""Benchmark of the confidence-gated fusion (issue 31): the fused scene against the raw scan on `evaluate`'s metrics.

For one synthetic world (the demo's settings: sequence 00, 12 scans, ``--world-seed``) it builds the store,
completes the chosen scans with the bundled models (20 DPM-Solver steps, γ = 6, refine-tiny; ``--checkpoint`` /
``--refine`` for others) once per seed ``--seed`` and ``--seed`` + 1 (the rule's two samples, drawn exactly as
``complete`` draws them) and caches them under ``--cache``: the diffusion output per scan, seed and diffusion
checkpoint, the refined cloud per refinement checkpoint too (files named by the checkpoints' content digests, so
a rerun scores without completing again, another refiner refines the cached diffusion outputs, and a changed
model never reads a stale cache). Then it scores, with
``lidpm_data.metrics`` under LiDiff's protocol (what ``evaluate`` runs):

- scan: the raw scan within the model's input range 3.5-50 m (``evaluate``'s ``scan`` baseline);
- raw scan (all): every raw point (d < 50 m after the protocol's crop), what the fused scene is built on;
- completion: the refined completion alone;
- fused --keep all: the scan plus every completed point the fusion's near / free-space tests pass;
- fused confident, 1 sample / 2 samples: the same, only the points ``confident_mask`` keeps (``ConfidenceConfig``
  defaults, or ``--surface-radius`` / ``--agree-radius``).

``--grid`` also scores every (surface radius, agreement radius) pair of a small grid with the smallest relative
margin over the scan across the seven target metrics (how the defaults were chosen, on the demo world only).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_confidence.py --world-seed 0 --scans 0,3,6,11
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_confidence.py --world-seed 41 --refine RUN/checkpoints/last.pt
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

TARGETS = ("cd", "jsd_3d", "jsd_bev", "iou_0.5", "iou_0.2", "iou_0.1", "fscore")
LOWER_BETTER = ("cd", "jsd_3d", "jsd_bev")
SHOWN = ("cd", "jsd_3d", "jsd_bev", "iou_0.5", "iou_0.2", "iou_0.1", "precision", "recall", "fscore")


def build_world(root: Path, world_seed: int) -> Path:
    from lidpm_data.store.build_config import BuildConfig
    from lidpm_data.synth import SynthConfig, generate_world
    from pipelines.build import build

    store = root / "store.zarr"
    if not (root / "built").exists():
        world = generate_world(root / "synth", SynthConfig(sequences=["00"], n_scans=12, seed=world_seed))
        build(world, store, config=BuildConfig(), scheduler="synchronous")
        (root / "built").write_text("ok")
    return store


def completions(store_path: Path, root: Path, scans: list[int], seeds: list[int], checkpoint: str | None = None,
                refine: str | None = None) -> dict[tuple[int, int], np.ndarray]:
    """{(scan, seed): refined, post-processed completion} of the diffusion ``checkpoint`` and the refinement
    network ``refine`` (None: the bundled ones); diffusion outputs and refined clouds cached apart."""
    from lidpm_data.store import open_store
    from lidpm_model.checkpoint import file_digest
    from pipelines.complete import (
        CompleteConfig,
        complete_batch,
        completion_model,
        default_checkpoint,
        default_refine_checkpoint,
        refine_clouds,
        store_inputs,
    )

    st = open_store(store_path)
    checkpoint = checkpoint or str(default_checkpoint())
    refine = refine or str(default_refine_checkpoint())
    d_tag, r_tag = file_digest(checkpoint)[:10], file_digest(refine)[:10]
    out = {}
    for seed in seeds:
        cfg = CompleteConfig(checkpoint=checkpoint, refine=refine, seed=seed)
        card = completion_model(cfg).card
        cfg = cfg.model_copy(update={"n_cond": card.n_cond, "steps": card.default_steps,
                                     "confidence": cfg.confidence.model_copy(update={"keep": "all"})})
        for i in scans:
            f_diff = root / f"scan{i:02d}_seed{seed}_diffusion_{d_tag}.npz"
            f = root / f"scan{i:02d}_seed{seed}_{d_tag}_refined_{r_tag}.npz"
            if not f.exists():
                scan = store_inputs(st, [("00", i)], cfg, cfg.n_cond)
                if f_diff.exists():
                    refined = refine_clouds([np.load(f_diff)["points"]], [scan[0].cond], cfg)[0]
                else:
                    c = complete_batch(scan, cfg)[0]
                    np.savez(f_diff, points=c.diffusion_points)
                    refined = c.points
                    print(f"completed scan {i} seed {seed} ({c.seconds:.1f} s)", flush=True)
                np.savez(f, points=refined)
            out[(i, seed)] = np.load(f)["points"]
    return out


def summary(pairs) -> dict[str, float]:
    from lidpm_data import metrics as M

    acc = M.MetricsAccumulator()
    for pred, gt in pairs:
        acc.update(M.crop_prediction(pred), gt)
    s = acc.summary()
    return {k: float(s[k]) for k in SHOWN}


def row(name: str, s: dict, kept: str = "") -> str:
    vals = [f"{s[k]:.4f}" if k in LOWER_BETTER else f"{100 * s[k]:.2f}" if k.startswith("iou") else f"{s[k]:.2f}"
            for k in SHOWN]
    return f"| {name} | " + " | ".join(vals) + f" | {kept} |"


def main() -> None:
    from lidpm_data import metrics as M
    from lidpm_data.drive.confidence import ConfidenceConfig, confident_mask
    from lidpm_data.drive.fusion import fuse
    from lidpm_data.geometry import range_mask
    from lidpm_data.store import open_store

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world-seed", type=int, default=0)
    ap.add_argument("--scans", default="0,3,6,11")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/bench_confidence"))
    ap.add_argument("--surface-radius", type=float, default=None)
    ap.add_argument("--agree-radius", type=float, default=None)
    ap.add_argument("--grid", action="store_true")
    ap.add_argument("--checkpoint", default=None, help="diffusion checkpoint (default: the bundled one)")
    ap.add_argument("--refine", default=None, help="refinement checkpoint (default: the bundled one)")
    args = ap.parse_args()
    root = args.cache / f"world{args.world_seed}"
    root.mkdir(parents=True, exist_ok=True)
    store_path = build_world(root, args.world_seed)
    scans = [int(x) for x in args.scans.split(",")]
    comp = completions(store_path, root, scans, [args.seed, args.seed + 1], args.checkpoint, args.refine)
    st = open_store(store_path)
    map_points = np.asarray(st.read_map("00")[0])
    cases = []
    for i in scans:
        raw = st.read_raw("00", i)[0][:, :3]
        gt = M.ground_truth_for_scan(map_points, st.pose("00", i), raw)
        cases.append((raw, gt, comp[(i, args.seed)], comp[(i, args.seed + 1)]))
    cfg = ConfidenceConfig(**{k: v for k, v in (("surface_radius", args.surface_radius),
                                                 ("agree_radius", args.agree_radius)) if v is not None})

    def gated(c: ConfidenceConfig, samples: int) -> tuple[dict, float]:
        pairs, shares = [], []
        for raw, gt, c0, c1 in cases:
            fz = fuse(raw, c0, confident=confident_mask(c0, raw, [c1][:samples - 1], c))
            pairs.append((fz.xyz, gt))
            shares.append(fz.stats["kept_share"])
        return summary(pairs), float(np.mean(shares))

    print(f"world seed {args.world_seed}, scans {scans}, seeds {args.seed} and {args.seed + 1}; {cfg}")
    print("| what | " + " | ".join(SHOWN) + " | kept |")
    print("|---" * (len(SHOWN) + 2) + "|")
    scan = summary([(raw[range_mask(raw, 3.5, 50.0)], gt) for raw, gt, _, _ in cases])
    print(row("scan (3.5-50 m, evaluate's)", scan))
    print(row("raw scan (all, d<50)", summary([(raw, gt) for raw, gt, _, _ in cases])))
    print(row("completion", summary([(c0, gt) for _, gt, c0, _ in cases])))
    print(row("fused --keep all", summary([(fuse(raw, c0).xyz, gt) for raw, gt, c0, _ in cases])))
    for samples in (1, 2):
        s, share = gated(cfg, samples)
        print(row(f"fused confident, {samples} sample{'s' if samples > 1 else ''}", s, f"{100 * share:.1f} %"),
              flush=True)
    if args.grid:
        print("\n| surface radius | agreement radius | smallest relative margin over the scan | on |")
        print("|---|---|---|---|")
        for a in (0.11, 0.12, 0.13, 0.14, 0.15):
            for b in (0.03, 0.04, 0.05, 0.06):
                s, _ = gated(cfg.model_copy(update={"surface_radius": a, "agree_radius": b}), 2)
                rel = {k: (scan[k] - s[k]) / scan[k] if k in LOWER_BETTER else (s[k] - scan[k]) / scan[k]
                       for k in TARGETS}
                worst = min(rel, key=rel.get)
                print(f"| {a} | {b} | {100 * rel[worst]:+.2f} % | {worst} |", flush=True)


if __name__ == "__main__":
    main()
