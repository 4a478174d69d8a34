"""Where a guided step's CPU time goes, and the sparse layers against a dense matmul on the same core.

1. ``profile``: one guided DPM-Solver step of the paper network (cond + uncond in one batched forward) at the
   paper size (18K condition / 180K points of a real scan's start cloud noised to t = 299; ``--n-cond`` scales
   it), under ``torch.profiler``. Every aten op's self time goes to a stage: the op's innermost enclosing stage
   (kernel maps = the coordinate sets, stride and submanifold maps; voxelization; the nearest-condition match;
   instance norms; the per-voxel condition gates), else its kind (GEMMs = mm / addmm / linear, gathers =
   index_select / index, scatters = index_add / index_copy, elementwise = the rest). The step's time outside any op
   (Python, the KD-tree in the match is inside its stage) is the remainder. Then the step's GEMMs by weight
   shape: their achieved GFLOP/s against a dense matmul of the same shape on this core.
2. ``layers``: ``paper_size.layer_rows`` on the same coordinate sets: per stride and width, the submanifold layer's
   GFLOP/s against a dense ``[pairs, C] @ [C, C]`` of the same FLOPs (the roofline of a gather-GEMM-scatter).
3. ``compare``: this code as ``complete`` runs it against ``lidpm_model`` of ``--base`` (a git revision, default
   ``main``, loaded as another package) with glibc's default malloc: each in its own process (``--worker``),
   alternately, ``--compare-repeats`` processes each; the same untrained paper weights and input, the CPU time of
   each process's last of ``--worker-steps`` guided steps (a completion's steady state), the outputs compared;
   then the stride-2 layers of both codes in one process (``layer_rows``), as ratios before / after.

Run with one thread on a core other jobs leave alone as far as possible (the shares are what matter on a shared
machine; the absolute seconds move with the load)::

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python benchmarks/bench_profile.py --json /tmp/profile.json
    .venv/bin/python benchmarks/bench_profile.py --n-cond 3000 --sections profile   # a sixth of the size
    .venv/bin/python benchmarks/bench_profile.py --sections compare --base main --compare-repeats 2
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from paper_size import layer_rows, load_scan, print_layer_rows, step_input  # noqa: E402

STAGES = ("kernel maps", "voxelize", "nearest match", "norms", "gates")
GEMM_OPS = {"aten::mm", "aten::addmm", "aten::bmm", "aten::matmul", "aten::linear"}
GATHER_OPS = {"aten::index_select", "aten::index", "aten::gather", "aten::take"}
SCATTER_OPS = {"aten::index_add_", "aten::index_add", "aten::index_copy", "aten::index_copy_", "aten::index_put_",
               "aten::scatter_add_"}
PREFIX = "stage: "


def _wrap(owner, name: str, stage: str) -> None:
    """Run ``owner.name`` inside ``record_function(stage)`` (only the outermost call opens the range)."""
    fn = getattr(owner, name)
    depth = {"n": 0}

    @functools.wraps(fn)
    def wrapped(*a, **k):
        if depth["n"]:
            return fn(*a, **k)
        depth["n"] += 1
        try:
            with torch.profiler.record_function(PREFIX + stage):
                return fn(*a, **k)
        finally:
            depth["n"] -= 1

    setattr(owner, name, wrapped)


@contextlib.contextmanager
def staged():
    """Name the stages of a forward pass for the profiler (the functions are restored afterwards)."""
    import lidpm_model.network as network
    import lidpm_model.norm as norm
    import lidpm_model.sparse as sparse

    targets = [(sparse.CoordinateManager, "submanifold_map", "kernel maps"),
               (sparse.CoordinateManager, "down_map", "kernel maps"),
               (sparse.ReplicatedManager, "submanifold_map", "kernel maps"),
               (sparse.ReplicatedManager, "down_map", "kernel maps"),
               (sparse.ReplicatedManager, "coords", "kernel maps"),
               (network, "voxelize", "voxelize"), (network, "replicate", "voxelize"),
               (network, "nearest_rows", "nearest match"), (norm, "instance_norm", "norms"),
               (network.NoisePredictor, "_gate", "gates")]
    saved = [(o, n, getattr(o, n)) for o, n, _ in targets]
    try:
        for o, n, stage in targets:
            _wrap(o, n, stage)
        yield
    finally:
        for o, n, fn in saved:
            setattr(o, n, fn)


def stage_of(event) -> str:
    """The stage of a profiled op: its innermost enclosing stage range, else its kind."""
    parent = event.cpu_parent
    while parent is not None:
        if parent.name.startswith(PREFIX):
            return parent.name[len(PREFIX):]
        parent = parent.cpu_parent
    if event.name in GEMM_OPS:
        return "GEMMs"
    if event.name in GATHER_OPS:
        return "gathers"
    if event.name in SCATTER_OPS:
        return "scatters"
    return "elementwise + other ops"


def profile_step(scan, n_cond: int, preset: str = "paper", warmup: int = 1, default_malloc: bool = False) -> dict:
    """The profile of one guided step after ``warmup`` unprofiled ones, with glibc's malloc set up as
    ``complete`` sets it (:func:`lidpm_model.cpu_memory.keep_freed_memory`) unless ``default_malloc``."""
    from lidpm_model.cpu_memory import keep_freed_memory
    from lidpm_model.network import LiDPMNet

    kept = False if default_malloc else keep_freed_memory()
    device = torch.device("cpu")
    cond_pts, x_t = step_input(scan, n_cond, device)
    torch.manual_seed(0)
    net = LiDPMNet(preset).eval()
    with torch.no_grad():
        cond = net.encode_condition(cond_pts)
        for _ in range(warmup):
            net.predict_eps(x_t, 299, cond, guidance=6.0)
        with staged(), torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], record_shapes=True,
                                              with_flops=True) as prof:
            wall, cpu = time.perf_counter(), time.process_time()
            net.predict_eps(x_t, 299, cond, guidance=6.0)
            wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    per: dict[str, float] = defaultdict(float)
    ops: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    for ev in prof.events():  # self times: a stage range's own (Python, scipy) goes to it, an op's to its stage
        sec = ev.self_cpu_time_total / 1e6
        if ev.name.startswith(PREFIX):
            per[ev.name[len(PREFIX):]] += sec
            continue
        stage = stage_of(ev)
        per[stage] += sec
        ops[stage][ev.name] += sec
    per["outside ops (Python)"] = max(0.0, wall - sum(per.values()))
    gemm: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0, 0])  # "K x N" -> seconds, FLOPs, calls
    for ev in prof.events():
        if ev.name == "aten::mm" and len(ev.input_shapes) >= 2 and len(ev.input_shapes[1]) == 2:  # also out=
            row = gemm["{} x {}".format(*ev.input_shapes[1])]
            row[0] += ev.self_cpu_time_total / 1e6
            row[1] += ev.flops
            row[2] += 1
    top = {s: sorted(v.items(), key=lambda kv: -kv[1])[:4] for s, v in ops.items()}
    return {"points": int(x_t.shape[1]), "cond_points": int(cond_pts.shape[1]), "wall_s": wall, "cpu_s": cpu,
            "warmup": warmup, "keep_freed_memory": kept,
            "stages": dict(sorted(per.items(), key=lambda kv: -kv[1])), "top_ops": top,
            "gemm_by_shape": dict(sorted(gemm.items(), key=lambda kv: -kv[1][0]))}


def print_gemms(p: dict, device: torch.device) -> None:
    """The step's GEMMs by weight shape (K x N): achieved GFLOP/s against a dense matmul of the same K, N and
    as many rows as all the calls together (at most 2M) on this core. The profiler's times are wall-clock, so
    on a shared machine they are scaled by the step's CPU / wall time before the comparison with the dense
    product's CPU time."""
    from paper_size import timed

    busy = p["cpu_s"] / p["wall_s"]
    print(f"| GEMM K x N | calls | GFLOP | seconds (profiled x {busy:.2f}) | GFLOP/s | dense [rows, K] @ [K, N] "
          "GFLOP/s | ratio |")
    print("|---|---|---|---|---|---|---|")
    for shape, (sec, flops, calls) in list(p["gemm_by_shape"].items())[:8]:
        k, n = (int(v) for v in shape.split(" x "))
        rows = max(1, min(int(flops / (2 * k * n)), 2_000_000))
        a, w = torch.randn(rows, k), torch.randn(k, n)
        dense = 2.0 * rows * k * n / timed(lambda a=a, w=w: a @ w, device, 2) / 1e9
        rate = flops / (sec * busy) / 1e9
        print(f"| {shape} | {calls} | {flops / 1e9:.0f} | {sec * busy:.1f} | {rate:.1f} | {dense:.1f} | "
              f"{rate / dense:.2f} |", flush=True)


def print_profile(p: dict) -> None:
    print(f"guided step at {p['points']:,} points ({p['cond_points']:,} condition): {p['wall_s']:.1f} s wall, "
          f"{p['cpu_s']:.1f} CPU s (profiled; after {p['warmup']} unprofiled; freed memory kept: "
          f"{p['keep_freed_memory']})")
    print("| stage | seconds | share | largest ops |")
    print("|---|---|---|---|")
    for stage, sec in p["stages"].items():
        top = ", ".join(f"{n.removeprefix('aten::')} {s:.1f}" for n, s in p["top_ops"].get(stage, [])[:3])
        print(f"| {stage} | {sec:.1f} | {100 * sec / p['wall_s']:.1f} % | {top} |", flush=True)


def load_revision(rev: str):
    """``lidpm_model`` as it is at git revision ``rev``, imported as the package ``lidpm_model_base`` (the package
    imports nothing of this repository but itself, relatively, so a renamed copy runs beside the current one)."""
    root = Path(__file__).resolve().parents[1]
    tmp = Path(tempfile.mkdtemp(prefix="lidpm_base_"))
    tar = subprocess.run(["git", "archive", rev, "lidpm_model"], cwd=root, check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tmp)], input=tar, check=True)
    (tmp / "lidpm_model").rename(tmp / "lidpm_model_base")
    sys.path.insert(0, str(tmp))
    return importlib.import_module("lidpm_model_base")


VARIANTS = ("before", "after", "after-default-malloc")


def step_worker(args) -> None:
    """One variant of ``compare`` in its own process: the code of ``--base`` with glibc's default malloc
    (``before``), this code as ``complete`` runs it (``after``: :func:`lidpm_model.cpu_memory.keep_freed_memory`
    applied), or this code with the default malloc (``after-default-malloc``, the code changes alone). Times
    ``--worker-steps`` guided steps on the same weights and input, saves the last ε̂."""
    if args.worker.startswith("after"):
        from lidpm_model.cpu_memory import keep_freed_memory

        if args.worker == "after":
            keep_freed_memory()
        from lidpm_model.network import LiDPMNet
    else:
        load_revision(args.base)
        LiDPMNet = importlib.import_module("lidpm_model_base.network").LiDPMNet  # noqa: N806
    scan, _ = load_scan(args.scan)
    cond_pts, x_t = step_input(scan, args.n_cond, torch.device("cpu"))
    torch.manual_seed(0)
    net = LiDPMNet(args.preset).eval()
    cpu = []
    with torch.no_grad():
        cond = net.encode_condition(cond_pts)
        for _ in range(args.worker_steps):
            t = time.process_time()
            eps = net.predict_eps(x_t, 299, cond, guidance=6.0)
            cpu.append(time.process_time() - t)
    torch.save(eps, args.worker_out)
    status = Path("/proc/self/status").read_text()
    peak = next((int(line.split()[1]) / 2**20 for line in status.splitlines() if line.startswith("VmHWM")), None)
    print(json.dumps({"cpu_s": cpu, "peak_rss_gib": peak}))


def compare(scan_arg, n_cond: int, rev: str, repeats: int, steps: int, preset: str = "paper",
            variants: tuple[str, ...] = VARIANTS[:2]) -> dict:
    """``step_worker`` of each variant, in alternating order (before, after, after, before, ...), and the
    stride-2 layers of both codes in this process (default malloc: the FLOPs alone)."""
    runs: dict[str, list[dict]] = {v: [] for v in variants}
    eps = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            for name in (variants if r % 2 == 0 else variants[::-1]):
                out = Path(tmp) / f"{name}.pt"
                cmd = [sys.executable, __file__, "--worker", name, "--base", rev, "--n-cond", str(n_cond),
                       "--worker-steps", str(steps), "--worker-out", str(out), "--threads", "1", "--preset", preset]
                if scan_arg is not None:
                    cmd += ["--scan", str(scan_arg)]
                done = subprocess.run(cmd, capture_output=True, text=True, check=True)
                runs[name].append(json.loads(done.stdout.strip().splitlines()[-1]))
                eps[name] = torch.load(out)
                print(f"  {name}: guided steps " + ", ".join(f"{c:.1f}" for c in runs[name][-1]["cpu_s"])
                      + f" CPU s, peak RSS {runs[name][-1]['peak_rss_gib']:.2f} GiB", flush=True)
    last = {k: statistics.median(r["cpu_s"][-1] for r in v) for k, v in runs.items()}
    base = load_revision(rev)
    scan, _ = load_scan(scan_arg)
    _, x_t = step_input(scan, n_cond, torch.device("cpu"))
    cpu = torch.device("cpu")
    cr = importlib.import_module("lidpm_model.network").PRESETS[preset].cr
    layers = {"before": layer_rows(x_t, cpu, 2, cr, pkg=base, kinds=("down", "up")),
              "after": layer_rows(x_t, cpu, 2, cr, kinds=("down", "up"))}
    return {"base": rev, "preset": preset, "points": int(x_t.shape[1]), "runs": runs, "last_s": last,
            "before_s": last["before"], "after_s": last["after"], "ratio": last["before"] / last["after"],
            "max_abs_diff": float((eps["after"] - eps["before"]).abs().max()),
            "max_abs_eps": float(eps["before"].abs().max()), "layers": layers}


def print_compare(c: dict) -> None:
    n = len(c["runs"]["after"])
    print(f"{c['preset']} guided step at {c['points']:,} points, CPU s of a process's last step (median of {n} "
          f"processes): before ({c['base']}) {c['before_s']:.2f}, after {c['after_s']:.2f} -> {c['ratio']:.2f}x; "
          f"outputs differ by {c['max_abs_diff']:.2e} at most (|eps| <= {c['max_abs_eps']:.2f})")
    for name, sec in c["last_s"].items():
        if name not in ("before", "after"):
            print(f"  {name}: {sec:.2f} CPU s -> before / {name} {c['before_s'] / sec:.2f}x")
    print("| layer | stride | before | after | before / after |")
    print("|---|---|---|---|---|")
    for b, a in zip(c["layers"]["before"], c["layers"]["after"], strict=True):
        print(f"| {a['layer']} | {a['stride']} | {1e3 * b['seconds']:.1f} ms | {1e3 * a['seconds']:.1f} ms | "
              f"{b['seconds'] / a['seconds']:.2f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sections", default="profile,layers")
    ap.add_argument("--n-cond", type=int, default=18_000, help="condition points (points = 10x); 18000 = paper")
    ap.add_argument("--preset", default="paper", help="network preset of the profile and compare sections")
    ap.add_argument("--scan", type=Path, default=None)
    ap.add_argument("--repeats", type=int, default=3, help="layer timing repeats (median)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--warmup", type=int, default=1, help="unprofiled guided steps before the profiled one")
    ap.add_argument("--default-malloc", action="store_true", help="profile without keep_freed_memory")
    ap.add_argument("--base", default="main", help="git revision of the 'before' code (compare)")
    ap.add_argument("--compare-repeats", type=int, default=2, help="processes of each variant (compare)")
    ap.add_argument("--worker-steps", type=int, default=2, help="guided steps per process (the last is compared)")
    ap.add_argument("--variants", default="before,after", help=f"compare: of {', '.join(VARIANTS)}")
    ap.add_argument("--worker", choices=VARIANTS, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--worker-out", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.worker:
        return step_worker(args)
    scan, source = load_scan(args.scan)
    print(f"scan {source} ({len(scan):,} points), torch threads {torch.get_num_threads()}", flush=True)
    out: dict = {"scan": source, "n_cond": args.n_cond}
    sections = args.sections.split(",")
    if "layers" in sections:
        _, x_t = step_input(scan, args.n_cond, torch.device("cpu"))
        out["layers"] = layer_rows(x_t, torch.device("cpu"), args.repeats)
        print_layer_rows(out["layers"])
        if args.json:
            args.json.write_text(json.dumps(out, indent=1))
    if "profile" in sections:
        out["profile"] = profile_step(scan, args.n_cond, args.preset, args.warmup, args.default_malloc)
        print_profile(out["profile"])
        print_gemms(out["profile"], torch.device("cpu"))
        if args.json:
            args.json.write_text(json.dumps(out, indent=1))
    if "compare" in sections:
        out["compare"] = compare(args.scan, args.n_cond, args.base, args.compare_repeats, args.worker_steps,
                                 args.preset, tuple(args.variants.split(",")))
        print_compare(out["compare"])
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
