"""GPU benchmark in one command: the CUDA tests, then what a completion costs on this card.

Sections, in this order, each printed as it finishes, each guarded (an error or an out-of-memory is recorded and
the next section runs), the JSON (``--json``) rewritten after every section so a run stopped by ``timeout``
keeps what it measured:

1. ``tests``: ``pytest -m cuda tests/test_cuda.py`` (the CUDA paths against the CPU ones), pass / fail counts.
2. ``layers``: the paper network's sparse layers on the coordinate sets of a real guided step (180K points of
   the scan's start cloud noised to t = 299): 3x3x3 submanifold layers at every stride and width the network
   uses, the stride-2 down / up layers, kernel-map build times; achieved GFLOP/s against a dense matmul of the
   same shape (``paper_size.layer_rows``).
3. ``step``: one guided DPM-Solver++ step of the paper network (32.7 M parameters, untrained: speed does not
   depend on the weights) at 18K condition / 180K points, cond + uncond in one batched forward, and as two
   forwards; peak GPU memory.
4. ``complete``: a whole completion of a real ~120K-point scan with the paper networks (preprocessing, 20
   guided steps, refinement by LiDiff's refinement network, 180K -> 1.08M points), through
   ``pipelines.complete.complete_batch`` (the code ``lidpm-data complete`` runs); peak GPU memory.
5. ``throughput``: the bundled tiny model + refine-tiny (2K / 20K points, 20 steps): scans per second with
   batches of 1, 2, 4, ... (``--batches``) scans per forward, peak memory per batch.

The scan: LiDiff's test scan ``000123.ply`` (125,773 points) from ``../shared/data`` or ``--scan`` (.npy or a
cloud file), else a synthetic HDL-64E scan. ``--device cpu --quick`` runs everything with the tiny preset at
small sizes (the test ``tests/test_bench_gpu.py`` does). On a device machine (``scripts/gpu_carry.sh`` prepares
the packages its image lacks and the scan; RESULTS.md, "GPU", has the whole command)::

    PYTHONUNBUFFERED=1 timeout 540 python3 benchmarks/bench_gpu.py --scan .gpu/000123.npy --json $OUT/bench_gpu.json
    .venv/bin/python benchmarks/bench_gpu.py --device cpu --quick --json /tmp/bench_gpu.json
"""

from __future__ import annotations

import argparse
import json
import platform
import re
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from paper_size import (  # noqa: E402
    load_scan,
    paper_checkpoint,
    paper_refine_checkpoint,
    print_layer_rows,
    step_input,
    sync,
    timed,
)

ROOT = Path(__file__).resolve().parents[1]
QUICK_SCAN_POINTS = 20_000
SECTIONS = ("tests", "layers", "step", "complete", "throughput")
# (preset, condition points, steps, repeats, tiny condition points, batches) of the full run and of --quick
SIZES = {False: {"preset": "paper", "n_cond": 18_000, "steps": 20, "repeats": 3, "tiny_cond": 2_000,
                 "batches": "1,2,4,8,16"},
         True: {"preset": "tiny", "n_cond": 300, "steps": 2, "repeats": 1, "tiny_cond": 200, "batches": "1,2"}}


def device_info(device: torch.device) -> dict:
    info = {"device": str(device), "torch": torch.__version__, "python": platform.python_version(),
            "threads": torch.get_num_threads()}
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        info.update(name=torch.cuda.get_device_name(device), cuda=torch.version.cuda,
                    capability=f"{p.major}.{p.minor}", memory_gib=round(p.total_memory / 2**30, 1),
                    multiprocessors=p.multi_processor_count)
    else:
        name = platform.processor()
        cpuinfo = Path("/proc/cpuinfo")
        if cpuinfo.is_file():
            found = re.search(r"model name\s*:\s*(.+)", cpuinfo.read_text())
            name = found.group(1).strip() if found else name
        info["name"] = name or "cpu"
    return info


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def peak_gib(device: torch.device) -> float | None:
    """Peak GPU memory allocated since :func:`reset_peak` (None on CPU)."""
    if device.type != "cuda":
        return None
    return round(torch.cuda.max_memory_allocated(device) / 2**30, 3)


# ----------------------------------------------------------------------------- sections
def section_tests(args, device: torch.device, scan: np.ndarray) -> dict:
    cmd = [sys.executable, "-m", "pytest", "-q", "-m", "cuda", "-p", "no:cacheprovider",
           str(ROOT / "tests" / "test_cuda.py")]
    t = time.perf_counter()
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=args.tests_timeout)
    tail = (done.stdout + done.stderr).strip().splitlines()
    counts = {k: int(v) for v, k in re.findall(r"(\d+) (passed|failed|skipped|error|errors)", tail[-1] if tail else "")}
    for line in tail[-15:]:
        print("  " + line)
    return {"exit": done.returncode, "counts": counts, "seconds": time.perf_counter() - t,
            "summary": tail[-1] if tail else ""}


def section_layers(args, device: torch.device, scan: np.ndarray) -> dict:
    from paper_size import layer_rows

    _, x_t = step_input(scan, args.n_cond, device)
    reset_peak(device)
    from lidpm_model.network import PRESETS

    rows = layer_rows(x_t, device, args.repeats, PRESETS[args.preset].cr)
    print_layer_rows(rows)
    return {"points": int(x_t.shape[1]), "rows": rows, "peak_gib": peak_gib(device)}


def section_step(args, device: torch.device, scan: np.ndarray) -> dict:
    from lidpm_model.network import LiDPMNet

    cond_pts, x_t = step_input(scan, args.n_cond, device)
    torch.manual_seed(0)
    net = LiDPMNet(args.preset).to(device).eval()
    reset_peak(device)
    with torch.no_grad():
        t = time.perf_counter()
        cond = net.encode_condition(cond_pts)
        sync(device)
        encode = time.perf_counter() - t
        batched = timed(lambda: net.predict_eps(x_t, 299, cond, guidance=6.0), device, args.repeats)
        peak = peak_gib(device)
        two = timed(lambda: (net.predict_eps(x_t, 299, cond), net.predict_eps(x_t, 299, cond.null)), device,
                    args.repeats)
    out = {"points": int(x_t.shape[1]), "cond_points": int(cond_pts.shape[1]), "encode_s": encode,
           "guided_step_s": batched, "two_passes_s": two, "peak_gib": peak}
    print(f"  {args.preset} guided step at {out['points']:,} points ({out['cond_points']:,} condition): "
          f"{batched:.3f} s batched, {two:.3f} s as two forwards; condition encoding {encode:.3f} s; peak {peak} GiB",
          flush=True)
    return out


def section_complete(args, device: torch.device, scan: np.ndarray) -> dict:
    from pipelines.complete import CompleteConfig, ScanInput, complete_batch, prepare_points, scan_seed

    with tempfile.TemporaryDirectory() as tmp:
        cfg = CompleteConfig(checkpoint=paper_checkpoint(Path(tmp), preset=args.preset),
                             refine=paper_refine_checkpoint(Path(tmp), args.preset), device=str(device),
                             n_cond=args.n_cond, steps=args.steps)
        t = time.perf_counter()
        cond, start = prepare_points(scan, cfg, args.n_cond, np.random.default_rng(0))
        pre = time.perf_counter() - t
        item = ScanInput(("bench", 0), "bench", cond, start, scan_seed(0, "bench"))
        complete_batch([item], cfg.model_copy(update={"steps": 1, "refine": None}))  # load + warm up, untimed
        reset_peak(device)
        marks: list[float] = []
        t = time.perf_counter()
        done = complete_batch([item], cfg, on_step=lambda i, n: (sync(device), marks.append(time.perf_counter())))[0]
        sync(device)
        total = time.perf_counter() - t
    steps = np.diff([t, *marks])
    out = {"scan_points": len(scan), "points": len(start), "steps": args.steps, "preprocess_s": pre,
           "diffusion_s": float(marks[-1] - t), "step_mean_s": float(steps.mean()), "refine_s": done.refine_seconds,
           "complete_batch_s": total, "scan_s": pre + total, "output_points": len(done.points),
           "diffusion_points": len(done.diffusion_points), "peak_gib": peak_gib(device)}
    print(f"  completion of a {len(scan):,}-point scan ({len(start):,} points, {args.steps} steps + refinement -> "
          f"{out['output_points']:,} points): {out['scan_s']:.2f} s = preprocessing {pre:.2f} s (CPU) + "
          f"{out['diffusion_s']:.2f} s diffusion ({out['step_mean_s']:.3f} s/step) + refinement "
          f"{out['refine_s']:.2f} s + rest; peak {out['peak_gib']} GiB", flush=True)
    return out


def section_throughput(args, device: torch.device, scan: np.ndarray) -> dict:
    from pipelines.complete import (
        CompleteConfig,
        ScanInput,
        complete_batch,
        default_checkpoint,
        prepare_points,
        resolve_refine,
    )

    cfg = CompleteConfig(checkpoint=default_checkpoint(), refine=resolve_refine(None, None), device=str(device),
                         n_cond=args.tiny_cond, steps=args.steps)
    cond, start = prepare_points(scan, cfg, args.tiny_cond, np.random.default_rng(0))
    batches = [int(b) for b in args.batches.split(",")]
    items = [ScanInput(("bench", k), f"s{k}", cond, start, 1000 + k) for k in range(max(batches))]
    complete_batch(items[:1], cfg.model_copy(update={"steps": 1}))  # load + warm up, untimed
    rows = []
    for b in batches:
        reset_peak(device)
        try:
            t = time.perf_counter()
            complete_batch(items[:b], cfg.model_copy(update={"batch_size": b}))
            sync(device)
            dt = time.perf_counter() - t
        except torch.cuda.OutOfMemoryError as exc:
            rows.append({"batch": b, "error": f"out of memory: {str(exc).splitlines()[0]}"})
            print(f"  batch {b}: out of memory", flush=True)
            break
        rows.append({"batch": b, "seconds": dt, "scans_per_s": b / dt, "peak_gib": peak_gib(device)})
        print(f"  tiny + refine-tiny, {args.steps} steps, batch {b}: {dt:.2f} s = {b / dt:.2f} scans/s, "
              f"peak {rows[-1]['peak_gib']} GiB", flush=True)
    return {"cond_points": args.tiny_cond, "points": len(start), "steps": args.steps, "rows": rows}


RUNNERS = {"tests": section_tests, "layers": section_layers, "step": section_step, "complete": section_complete,
           "throughput": section_throughput}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke run; what the test runs on CPU)")
    ap.add_argument("--sections", default=",".join(SECTIONS), help=f"comma list of {', '.join(SECTIONS)}")
    ap.add_argument("--scan", type=Path, default=None, help="scan file (.npy or a cloud file); default 000123.ply")
    ap.add_argument("--json", type=Path, default=Path("bench_gpu.json"))
    ap.add_argument("--preset", default=None, help="network of the layers / step / complete sections (default "
                                                   "paper; --quick: tiny)")
    ap.add_argument("--n-cond", type=int, default=None, help="condition points of those sections (points = 10x)")
    ap.add_argument("--steps", type=int, default=None, help="steps of the completions")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--batches", default=None, help="tiny throughput batch sizes, e.g. 1,2,4,8,16")
    ap.add_argument("--tiny-cond", type=int, default=None)
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    ap.add_argument("--tests-timeout", type=float, default=300.0, help="seconds for the CUDA tests")
    args = ap.parse_args(argv)
    for key, value in SIZES[args.quick].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit(f"--device {args.device}: CUDA is not available here (use --device cpu --quick)")
    results: dict = {"info": device_info(device), "quick": args.quick, "command": sys.argv if argv is None else argv}
    info = results["info"]
    print(f"bench_gpu on {info['name']} ({info['device']}, torch {info['torch']}"
          + (f", CUDA {info['cuda']}, {info['memory_gib']} GiB" if device.type == "cuda" else "") + ")", flush=True)
    scan, source = load_scan(args.scan)
    if args.quick:  # a smaller scan: its farthest-point samples are the preprocessing's cost
        scan = scan[np.random.default_rng(0).permutation(len(scan))[:QUICK_SCAN_POINTS]]
    results["scan"] = {"source": source, "points": len(scan)}
    print(f"scan: {source}, {len(scan):,} points", flush=True)
    t_all = time.perf_counter()
    for name in args.sections.split(","):
        print(f"\n== {name}", flush=True)
        t, c = time.perf_counter(), time.process_time()
        try:
            results[name] = RUNNERS[name](args, device, scan)
        except Exception as exc:  # each section is guarded: the next one still runs
            results[name] = {"error": f"{type(exc).__name__}: {exc}"}
            print(f"  {name} failed: {type(exc).__name__}: {exc}", flush=True)
            traceback.print_exc(limit=4)
        results[name].update(section_s=time.perf_counter() - t, section_cpu_s=time.process_time() - c)
        results["seconds"] = time.perf_counter() - t_all
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1, default=float))
    print(f"\nall sections in {results['seconds']:.0f} s -> {args.json}", flush=True)
    return results


if __name__ == "__main__":
    main()
