"""Scale benchmark: what a store costs per scan as the number of scans grows, locally and on S3.

1. A synthetic one-sequence dataset of ``--scans`` low-resolution scans (``--points`` each; a car driving
   loops of ``--loop`` scans around a walled block, so the map stays bounded) is built into a local store
   (``--scheduler auto``, ``--workers`` cores): build scans/s per stage, the peak RSS of the build's
   processes at each quarter of each stage (it must stay flat as scans accumulate), objects and bytes per
   scan, the time to open the store and read one sample, and ``info``'s own time (open + summary).
2. The local S3 server (moto's server mode on 127.0.0.1): the local store is uploaded, and ``info``, open +
   read one sample are timed on it; ``--s3-build-scans`` scans of the dataset are uploaded and built from S3
   into S3 (threads: the tasks wait on requests), for build scans/s per stage on object storage.
3. ``--full-density`` scans of the synthetic HDL-64E world (~124K points per scan, generated once into
   ``$LIDPM_CACHE``) are built locally at the paper's sample sizes for the per-scan CPU time and bytes of
   each stage, and extrapolated to SemanticKITTI sequences 00-10 (23,201 scans): core-hours, objects, bytes.

    .venv/bin/python benchmarks/bench_scale.py                          # 10,000 scans, S3, 100 full-density
    .venv/bin/python benchmarks/bench_scale.py --scans 2000 --s3-build-scans 100 --full-density 50
    .venv/bin/python benchmarks/bench_scale.py --skip-s3 --full-density 0
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve()
ROOT = HERE.parents[1]
SRC = Path(os.environ.get("BENCH_SRC", ROOT))  # the code under test (--baseline-src: an older lidpm)
sys.path.insert(0, str(SRC))
sys.path.insert(0, str(ROOT / "tests"))

#: SemanticKITTI sequences 00-10 (the ones with labels): scans per sequence.
KITTI_00_10 = {"00": 4541, "01": 1101, "02": 4661, "03": 801, "04": 271, "05": 2761, "06": 1101, "07": 1101,
               "08": 4071, "09": 1591, "10": 1201}
#: Low-resolution sample sizes (a tenth of the paper's) for the count-bound runs.
LOW = {"n_scan": 1800, "n_gt": 18000, "n_disc": 100}


# ----------------------------------------------------------------------------- data
def make_world(root: Path, n_scans: int, n_points: int, loop: int, seed: int = 0) -> Path:
    """A labelled SemanticKITTI tree: ground (40), walls (50) and parked cars (10) of a 120 m block, a car
    driving loops around it (``loop`` scans per lap), each scan a random ``n_points`` of the world within
    50 m plus a few moving (252) points."""
    from lidpm_data.formats import kitti

    if (root / "sequences/00/poses.txt").is_file() and \
            len(list((root / "sequences/00/velodyne").glob("*.bin"))) == n_scans:
        return root
    rng = np.random.default_rng(seed)
    g = np.c_[rng.uniform(-60, 60, (40000, 2)), np.full(40000, -1.73)]
    t = rng.uniform(0, 2 * np.pi, 20000)
    walls = np.c_[45 * np.cos(t), 45 * np.sin(t), rng.uniform(-1.7, 5, 20000)]
    cars = np.c_[rng.uniform(-30, 30, (3000, 2)), rng.uniform(-1.7, -0.3, 3000)]
    world = np.r_[g, walls, cars]
    lab = np.r_[np.full(len(g), 40), np.full(len(walls), 50), np.full(len(cars), 10)].astype(np.uint32)
    seq = root / "sequences" / "00"
    poses = []
    for i in range(n_scans):
        a = 2 * np.pi * (i % loop) / loop
        p = np.eye(4)
        p[:3, :3] = [[np.cos(a + np.pi / 2), -np.sin(a + np.pi / 2), 0], [np.sin(a + np.pi / 2),
                                                                        np.cos(a + np.pi / 2), 0], [0, 0, 1]]
        p[:3, 3] = [30 * np.cos(a), 30 * np.sin(a), 0]
        poses.append(p)
        near = np.flatnonzero(np.linalg.norm(world[:, :2] - p[:2, 3], axis=1) < 50)
        pick = rng.choice(near, size=min(n_points - 20, len(near)), replace=False)
        mov = np.c_[rng.uniform(-2, 2, (20, 2)) + p[:2, 3] + 8, rng.uniform(-1.7, -0.3, 20)]
        pts_w = np.r_[world[pick], mov]
        lab_i = np.r_[lab[pick], np.full(20, 252, np.uint32)]
        inv = np.linalg.inv(p)
        local = pts_w @ inv[:3, :3].T + inv[:3, 3]
        kitti.write_bin(seq / "velodyne" / f"{i:06d}.bin", np.c_[local, rng.random(len(local))])
        kitti.write_label(seq / "labels" / f"{i:06d}.label", lab_i)
    kitti.write_calib(seq / "calib.txt", {"P0": kitti.KITTI_P0, "Tr": kitti.KITTI_TR})
    kitti.write_poses(seq / "poses.txt", kitti.camera_poses(np.stack(poses), kitti.KITTI_TR))
    return root


# ----------------------------------------------------------------------------- child: one build, RSS sampled
def _tree_rss_mb(pid: int) -> float:
    import psutil

    try:
        p = psutil.Process(pid)
        procs = [p, *p.children(recursive=True)]
    except psutil.NoSuchProcess:
        return 0.0
    total = 0
    for q in procs:
        try:
            total += q.memory_info().rss
        except psutil.NoSuchProcess:
            pass
    return total / 2 ** 20


def child_build(args) -> dict:
    from lidpm_data.store.build_config import BuildConfig
    from pipelines.build import build

    cfg = BuildConfig(**json.loads(args.config))
    opts = json.loads(args.storage_options) if args.storage_options else None
    import psutil

    peak = {"now": 0.0, "driver": 0.0}
    me = psutil.Process(os.getpid())
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            peak["now"] = max(peak["now"], _tree_rss_mb(os.getpid()))
            peak["driver"] = max(peak["driver"], me.memory_info().rss / 2 ** 20)
            time.sleep(0.2)

    threading.Thread(target=sample, daemon=True).start()
    quarters: dict[str, list] = {}
    done: dict[str, int] = {}

    def progress(stage: str, adv: int, total: int) -> None:
        done[stage] = done.get(stage, 0) + adv
        q = quarters.setdefault(stage, [])
        if total and done[stage] >= (len(q) + 1) * total / 4:
            # the peak so far (driver + workers, and the driver alone), at each quarter of the stage
            q.append([done[stage], round(peak["now"], 1), round(peak["driver"], 1)])

    t0 = time.perf_counter()
    kw = {"storage_options": opts} if opts else {}
    res = build(args.dataset, args.store, config=cfg, scheduler=args.scheduler, workers=args.workers,
                progress=progress, **kw)
    wall = time.perf_counter() - t0
    stop.set()
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    rc = resource.getrusage(resource.RUSAGE_CHILDREN)
    return {"wall": wall, "cpu": ru.ru_utime + ru.ru_stime + rc.ru_utime + rc.ru_stime,
            "stages": {r.stage: {"computed": r.computed, "seconds": r.seconds, "fused": r.fused}
                       for r in res.reports}, "rss_quarters": quarters, "peak_rss_mb": peak["now"]}


def child_stage_cpu(args) -> dict:
    """CPU seconds of each stage alone (synchronous, one process): the per-scan cost on one core."""
    import resource

    from lidpm_data.store.build_config import BuildConfig
    from pipelines.build import build

    cfg = BuildConfig(**json.loads(args.config))
    out = {}
    for stage in ("raw", "map", "sample"):
        a = resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.perf_counter()
        build(args.dataset, args.store, config=cfg, scheduler="synchronous", until=stage)
        b = resource.getrusage(resource.RUSAGE_SELF)
        out[stage if stage != "sample" else "crop+sample"] = {
            "cpu": (b.ru_utime + b.ru_stime) - (a.ru_utime + a.ru_stime), "wall": time.perf_counter() - t0}
    return out


def child_open(args) -> dict:
    """Time to open the store and read one sample, and ``info``'s own work (open + summary + listings)."""
    import numcodecs  # noqa: F401  (imports are not what is timed)
    import zarr  # noqa: F401

    from lidpm_data.formats import kitti  # noqa: F401
    from lidpm_data.store import open_store

    opts = json.loads(args.storage_options) if args.storage_options else None
    t0 = time.perf_counter()
    open_store(args.store, storage_options=opts)
    t_cold = time.perf_counter() - t0  # the first in a process: the filesystem client is set up
    t0 = time.perf_counter()
    st = open_store(args.store, storage_options=opts)
    t_open = time.perf_counter() - t0
    seq = st.sequences[0]
    t1 = time.perf_counter()
    s = st.read_samples(seq, st.n_scans(seq) // 2)
    t_read = time.perf_counter() - t1
    t2 = time.perf_counter()
    st2 = open_store(args.store, storage_options=opts)
    rows = st2.summary()
    st2.run_names()
    st2.resampled_names()
    t_info = time.perf_counter() - t2
    return {"open_first": t_cold, "open": t_open, "read_sample": t_read, "info": t_info, "scans": rows[0]["n_scans"],
            "sample_done": rows[0]["sample"], "points": int(sum(len(v) for v in s.values()))}


def child_run(args) -> dict:
    """Write a completion run ``bench`` of ``--run-scans`` scans (small clouds: what is measured is the run's
    bookkeeping, one records object per sequence, not its points) into the local store."""
    from lidpm_data.store import open_store

    st = open_store(args.store, mode="a")
    seq = st.sequences[0]
    n = min(args.run_scans, st.n_scans(seq))
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    st.create_run("bench", {"bench_scale": True, "points": 64})
    for i in range(n):
        st.write_run("bench", seq, i, rng.normal(size=(64, 3)).astype(np.float32), {"seconds": 0.0}, flush=False)
    st.flush_records()
    return {"run_scans": n, "seconds": time.perf_counter() - t0}


def _child(mode: str, src: Path = ROOT, **kw) -> dict:
    cmd = [sys.executable, str(HERE), "--child", mode]
    for k, v in kw.items():
        if v is not None:
            cmd += [f"--{k.replace('_', '-')}", str(v)]
    env = {**os.environ, "PYTHONPATH": str(src), "BENCH_SRC": str(src), "OMP_NUM_THREADS": "1"}
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if res.returncode != 0:
        raise RuntimeError(f"child {mode} failed:\n{res.stderr[-4000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------- report helpers
def store_objects(store: Path, n_scans: int) -> dict:
    files = [p for p in store.rglob("*") if p.is_file()]
    per_stage = {st: [p for p in files if len(p.relative_to(store).parts) > 2
                      and p.relative_to(store).parts[2] == st and "/c/" in str(p)] for st in ("raw", "crop", "sample")}
    scan_objs = sum(len(v) for v in per_stage.values())
    return {"objects": len(files), "objects_per_scan_raw_crop_sample": scan_objs / n_scans,
            "other_objects": len(files) - scan_objs, "bytes": sum(p.stat().st_size for p in files),
            "bytes_per_scan": {st: sum(p.stat().st_size for p in v) / n_scans for st, v in per_stage.items()}}


def _is_row(rel: Path) -> bool:
    """A scan's own object (a raw/crop/sample chunk, a run's cloud): what ``info`` never reads."""
    parts = rel.parts
    if len(parts) > 4 and parts[0] == "runs":  # runs/NAME/SEQ/SCAN/...; the run's records are runs/NAME/SEQ/zarr.json
        return True
    return len(parts) > 4 and parts[0] == "sequences" and parts[2] in ("raw", "crop", "sample") and parts[4] == "c"


def _requests(log: Path) -> int:
    """HTTP requests moto's server has logged so far (one line each)."""
    try:
        return sum(1 for line in log.read_text(errors="replace").splitlines() if '" 20' in line or '" 30' in line
                   or '" 40' in line)
    except OSError:
        return 0


def rss_growth(quarters: dict) -> dict:
    """KB of peak RSS per scan from the first to the last quarter of each stage (what the driver accumulates
    per scan while a stage runs)."""
    out = {}
    for stage, q in quarters.items():
        if len(q) >= 2 and q[-1][0] > q[0][0]:
            per = [round((q[-1][c] - q[0][c]) * 1024 / (q[-1][0] - q[0][0]), 3) for c in range(1, len(q[0]))]
            out[stage] = dict(zip(("all", "driver"), per, strict=False))
    return out


def rates(build_out: dict, n_scans: int) -> dict:
    """Scans per second of each stage (the map: the scans it aggregated over its time)."""
    out = {}
    for st, r in build_out["stages"].items():
        if r["computed"] and r["seconds"] > 0:
            out[st] = (n_scans if st == "map" else r["computed"]) / r["seconds"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=10000)
    ap.add_argument("--points", type=int, default=1000, help="points per low-resolution scan")
    ap.add_argument("--loop", type=int, default=400, help="scans per lap of the block")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--s3-build-scans", type=int, default=500)
    ap.add_argument("--skip-s3", action="store_true")
    ap.add_argument("--reuse-store", action="store_true", help="keep a store an earlier run built in --work "
                    "(for the S3 part alone)")
    ap.add_argument("--s3-metadata-only", action="store_true",
                    help="upload every object but the scans' rows (what info reads; the upload of 4 objects per "
                         "scan to moto is the slow part)")
    ap.add_argument("--run-scans", type=int, default=None,
                    help="scans of a completion run written into the store before the S3 part (default: --scans; "
                         "0: none): what info reads of a large run")
    ap.add_argument("--full-density", type=int, default=100, help="full-density scans for per-scan costs (0: skip)")
    ap.add_argument("--work", type=Path, default=None, help="work folder (default $LIDPM_CACHE/bench-scale)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument("--info-baseline-src", type=Path, default=None,
                    help="another lidpm source tree whose info command is timed on the same S3 store, in turn with "
                         "this one's")
    ap.add_argument("--baseline-src", type=Path, default=None,
                    help="an older lidpm source tree (e.g. `git archive 528889b lidpm_data pipelines`, format 1) "
                         "built on the same dataset in the same run: objects, bytes and scans/s side by side")
    # child modes
    ap.add_argument("--child", default=None)
    ap.add_argument("--dataset")
    ap.add_argument("--store")
    ap.add_argument("--config")
    ap.add_argument("--scheduler", default="auto")
    ap.add_argument("--storage-options", default=None)
    args = ap.parse_args()
    if args.child:
        fn = {"build": child_build, "open": child_open, "stage_cpu": child_stage_cpu, "run": child_run}[args.child]
        print(json.dumps(fn(args)))
        return

    from pipelines.build import cache_dir

    work = args.work or cache_dir() / "bench-scale"
    work.mkdir(parents=True, exist_ok=True)
    results: dict = {"scans": args.scans, "points": args.points}
    import shutil

    # ------------------------------------------------------------------ 1. local, count-bound
    t0 = time.perf_counter()
    data = make_world(work / f"world-{args.scans}-{args.points}", args.scans, args.points, args.loop)
    print(f"dataset: {args.scans} scans x {args.points} points ({time.perf_counter() - t0:.0f} s)", flush=True)
    store = work / f"store-{args.scans}.zarr"
    cfg = json.dumps(LOW)
    if args.reuse_store and (store / "zarr.json").is_file():  # an earlier run's build (its numbers are there)
        results["local_build"] = {"reused": str(store), "rates": {}, "rss_quarters": {}}
    else:
        shutil.rmtree(store, ignore_errors=True)
        b = _child("build", dataset=data, store=store, config=cfg, scheduler="auto", workers=args.workers)
        results["local_build"] = {**b, "rates": rates(b, args.scans), "rss_kb_per_scan": rss_growth(b["rss_quarters"])}
    n_run = args.scans if args.run_scans is None else args.run_scans
    if n_run and not (store / "runs/bench/zarr.json").is_file():
        results["local_run"] = _child("run", store=store, run_scans=n_run)
        print("run written:", results["local_run"], flush=True)
    results["local_objects"] = store_objects(store, args.scans)
    results["local_open"] = _child("open", store=store)
    print(json.dumps({k: results[k] for k in ("local_objects", "local_open")}, indent=1), flush=True)
    print("local build scans/s:", {k: round(v, 1) for k, v in results["local_build"]["rates"].items()},
          "peak RSS by quarter:", results["local_build"]["rss_quarters"],
          "growth KB/scan:", results["local_build"].get("rss_kb_per_scan"), flush=True)

    def save() -> None:  # after each part: a later failure keeps what was measured
        if args.json:
            args.json.write_text(json.dumps(results, indent=1))

    save()
    if args.baseline_src is not None:
        old = work / f"baseline-{args.scans}.zarr"
        shutil.rmtree(old, ignore_errors=True)
        b = _child("build", src=args.baseline_src, dataset=data, store=old, config=cfg, scheduler="auto",
                   workers=args.workers)
        files = [p for p in old.rglob("*") if p.is_file()]
        results["baseline"] = {**b, "rates": rates(b, args.scans), "objects": len(files),
                               "objects_per_scan": len(files) / args.scans,
                               "bytes_per_scan": sum(p.stat().st_size for p in files) / args.scans}
        new = results["local_build"]["rates"]
        print("baseline (format 1) scans/s:", {k: round(v, 1) for k, v in results["baseline"]["rates"].items()},
              f"objects/scan {results['baseline']['objects_per_scan']:.1f} vs "
              f"{results['local_objects']['objects'] / args.scans:.2f};",
              "ratios new/old:", {k: round(new[k] / v, 2) for k, v in results["baseline"]["rates"].items() if k in new},
              flush=True)
        save()

    # ------------------------------------------------------------------ 2. S3 (moto on 127.0.0.1)
    if not args.skip_s3:
        from _s3tools import moto_server, s3_env

        os.environ.update(s3_env())
        with moto_server(work) as endpoint:
            import s3fs

            opts = json.dumps({"endpoint_url": endpoint})
            fs = s3fs.S3FileSystem(endpoint_url=endpoint)
            fs.mkdir("bench")
            t0 = time.perf_counter()
            if args.s3_metadata_only:  # every object but the scans' rows (the sample read keeps its own)
                mid = f"c/{args.scans // 2}/"
                files = [p for p in store.rglob("*") if p.is_file()]
                keep = [p for p in files if not _is_row(p.relative_to(store)) or mid in str(p.relative_to(store))]
                fs.put([str(p) for p in keep], [f"bench/store.zarr/{p.relative_to(store)}" for p in keep])
                results["s3_left_out_rows"] = len(files) - len(keep)
            else:
                fs.put(str(store) + "/", "bench/store.zarr/", recursive=True)
            results["s3_upload_s"] = time.perf_counter() - t0
            results["s3_objects"] = len(fs.find("bench/store.zarr"))
            moto_log = work / "moto.log"
            before = _requests(moto_log)
            results["s3_open"] = _child("open", store="s3://bench/store.zarr", storage_options=opts)
            results["s3_open_requests"] = _requests(moto_log) - before  # open x3, one sample, info's summary
            save()
            print("S3:", results["s3_objects"], "objects;", json.dumps(results["s3_open"]), flush=True)
            cli = subprocess.run([sys.executable, "-m", "pipelines", "info", "s3://bench/store.zarr", "--no-config",
                                  "--storage-options", opts], capture_output=True, text=True,
                                 env={**os.environ, "PYTHONPATH": str(ROOT)})
            trees = [("", ROOT)] + ([("baseline_", args.info_baseline_src)] if args.info_baseline_src else [])
            walls: dict[str, list[float]] = {name: [] for name, _ in trees}
            for _ in range(3):  # a fresh interpreter each time: imports, the S3 client, then info itself
                for name, tree in trees:  # this tree and the baseline's in turn: the machine's drift hits both
                    t0, before = time.perf_counter(), _requests(moto_log)
                    cli = subprocess.run([sys.executable, "-m", "pipelines", "info", "s3://bench/store.zarr",
                                          "--no-config", "--storage-options", opts], capture_output=True,
                                         text=True, env={**os.environ, "PYTHONPATH": str(tree)})
                    walls[name].append(time.perf_counter() - t0)
                    results[f"s3_info_cli_{name}requests"] = _requests(moto_log) - before
                    assert cli.returncode == 0, cli.stderr
            for name, _ in trees:
                results[f"s3_info_cli_{name}s"] = sorted(walls[name])[1]  # the median of three
                results[f"s3_info_cli_{name}runs_s"] = walls[name]
            if args.info_baseline_src:
                print(f"info command on S3 with {args.info_baseline_src}: {walls['baseline_']} s (median "
                      f"{results['s3_info_cli_baseline_s']:.2f} s), {results['s3_info_cli_baseline_requests']} "
                      f"requests; this tree / baseline: "
                      f"{results['s3_info_cli_s'] / results['s3_info_cli_baseline_s']:.2f}", flush=True)
            walls = walls[""]
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", "pass"], env={**os.environ, "PYTHONPATH": str(ROOT)}, check=True)
            results["python_start_s"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", "import pipelines.cli, pipelines.commands.info, lidpm_data.store, "
                            "s3fs"], env={**os.environ, "PYTHONPATH": str(ROOT)}, check=True)
            results["info_imports_s"] = time.perf_counter() - t0
            print(f"info command on S3: {walls} s (median {results['s3_info_cli_s']:.2f} s), "
                  f"{results['s3_info_cli_requests']} requests; python start {results['python_start_s']:.2f} s, "
                  f"with info's imports {results['info_imports_s']:.2f} s", flush=True)
            assert cli.returncode == 0, cli.stderr
            if args.s3_build_scans:
                m = args.s3_build_scans
                sub = make_world(work / f"world-{m}-{args.points}", m, args.points, args.loop)
                fs.put(str(sub) + "/", f"bench/ds{m}/", recursive=True)
                b = _child("build", dataset=f"s3://bench/ds{m}", store=f"s3://bench/built{m}.zarr", config=cfg,
                           scheduler="threads", workers=8, storage_options=opts)
                results["s3_build"] = {**b, "rates": rates(b, m), "scans": m,
                                       "objects": len(fs.find(f"bench/built{m}.zarr"))}
                print("S3 build scans/s:", {k: round(v, 1) for k, v in results["s3_build"]["rates"].items()},
                      flush=True)

    # ------------------------------------------------------------------ 3. full density, extrapolated
    if args.full_density:
        from pipelines.build import synthetic_dataset

        k = args.full_density
        world = synthetic_dataset({"sequences": ["00"], "n_scans": k, "seed": 0})
        fstore = work / f"full-{k}.zarr"
        shutil.rmtree(fstore, ignore_errors=True)
        cpu = _child("stage_cpu", dataset=world, store=fstore, config=json.dumps({}))
        objs = store_objects(fstore, k)
        results["full_density"] = {"scans": k, "cpu": cpu, "objects": objs}
        n = sum(KITTI_00_10.values())
        map_bytes = sum(p.stat().st_size for p in (fstore / "sequences/00/map").rglob("*") if p.is_file()) / k
        rows = []
        for st in ("raw", "map", "crop+sample"):
            rows.append([st, cpu[st]["cpu"] / k, cpu[st]["cpu"] / k * n / 3600])
        results["kitti_00_10"] = {
            "scans": n, "core_hours": {r[0]: r[2] for r in rows}, "cpu_s_per_scan": {r[0]: r[1] for r in rows},
            "objects": 4 * n + objs["other_objects"] * len(KITTI_00_10),
            "bytes": {**{st: v * n for st, v in objs["bytes_per_scan"].items()}, "map": map_bytes * n}}
        print(json.dumps(results["kitti_00_10"], indent=1), flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    print(json.dumps(results))


if __name__ == "__main__":
    main()
