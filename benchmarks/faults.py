"""Fault measurements for ``benchmarks/RESULTS.md``: what is left after ``kill -9`` of a command with process
workers, what a second concurrent writer does to a store, what a stalled object store does to a build, and
what the point-cloud readers make of damaged files.

    python benchmarks/faults.py [--repo PATH]        # PATH: another checkout to measure (a baseline)
    python benchmarks/faults.py --only stall,fuzz --stall 40

For each case it prints one line: the case, the measured outcome, and the seconds it took. The commands run
from ``--repo`` (default: this checkout) on a 16-scan tiny synthetic world in a temporary folder.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil
import yaml

HERE = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(HERE / "tests"))


def _text(p: Path) -> str:
    try:
        return p.read_text()
    except OSError:
        return ""


def _done(p: Path) -> bool:
    return p.is_file() and '"done"' in p.read_text()


def _wait(cond, proc, timeout=300.0) -> None:
    t0 = time.time()
    while not cond():
        if proc.poll() is not None or time.time() - t0 > timeout:
            raise RuntimeError(f"command ended or timed out first: {proc.stderr.read().decode()[-1500:]}")
        time.sleep(0.01)


def orphans_after_kill(cmd: list[str], marker, env: dict, watch: float = 10.0) -> str:
    proc = subprocess.Popen(cmd, env=env, cwd=env["PYTHONPATH"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _wait(marker, proc)
    kids = psutil.Process(proc.pid).children(recursive=True)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    t0 = time.time()
    alive = kids
    while alive and time.time() - t0 < watch:
        alive = [p for p in alive if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
        time.sleep(0.05)
    gone = time.time() - t0
    rss = sum(p.memory_info().rss for p in alive if p.is_running()) / 2**20 if alive else 0.0
    for p in alive:
        p.kill()
    if alive:
        return f"{len(alive)} of {len(kids)} processes still alive after {watch:.0f} s ({rss:.0f} MB RSS)"
    return f"all {len(kids)} child processes gone {gone:.2f} s after the kill"


def concurrent_builds(root: Path, cfg: Path, store: Path, ref: Path, env: dict, n: int = 2) -> str:
    cmd = [sys.executable, "-m", "pipelines", "build", str(root), str(store), "-c", str(cfg), "--scheduler",
           "synchronous"]
    procs = [subprocess.Popen(cmd, env=env, cwd=env["PYTHONPATH"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
             for _ in range(n)]
    outs = [(p.wait(), p.stderr.read().decode()) for p in procs]
    codes = [c for c, _ in outs]
    lines = [e.strip().splitlines()[-1] if e.strip() else "" for _, e in outs]
    refused = [ln for c, ln in zip(codes, lines, strict=True) if c != 0]
    from _buildtools import assert_same_store

    try:
        assert_same_store(ref, store)
        same = "store equal to a clean build"
    except Exception as exc:  # noqa: BLE001 - report what differs
        same = f"store NOT equal to a clean build ({type(exc).__name__}: {str(exc).splitlines()[0][:80]})"
    return f"exit codes {codes}; {same}; refused with: {refused[0][:160] if refused else '-'}"


def stalled_s3_build(root: Path, cfg: Path, ref: Path, env: dict, tmp: Path, stall: float) -> str:
    """Build into the local S3 server with the default client settings, stop the server (SIGSTOP) for
    ``stall`` seconds once 3 scans are cropped, resume it; the outcome, and whether a rerun equals ``ref``."""
    import json

    from _buildtools import assert_same_store
    from _s3tools import moto_process, s3_env

    with moto_process(tmp) as (endpoint, server):
        import s3fs

        fs = s3fs.S3FileSystem(endpoint_url=endpoint, skip_instance_cache=True, key=s3_env()["AWS_ACCESS_KEY_ID"],
                               secret=s3_env()["AWS_SECRET_ACCESS_KEY"])
        fs.mkdir("bench")
        cmd = [sys.executable, "-m", "pipelines", "build", str(root), "s3://bench/st.zarr", "-c", str(cfg),
               "--scheduler", "synchronous", "--storage-options", json.dumps({"endpoint_url": endpoint})]
        run_env = {**env, **s3_env(), "LIDPM_RECORD_FLUSH_SECONDS": "0"}
        proc = subprocess.Popen(cmd, env=run_env, cwd=env["PYTHONPATH"], stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE)

        def crops() -> int:
            fs.invalidate_cache()
            try:
                return len(json.loads(fs.cat_file("bench/st.zarr/sequences/00/records/crop/zarr.json")
                                      )["attributes"]["scans"])
            except (OSError, ValueError, KeyError):
                return 0

        _wait(lambda: crops() >= 3, proc)
        os.kill(server.pid, signal.SIGSTOP)
        t0 = time.time()
        try:
            proc.wait(timeout=stall)
        except subprocess.TimeoutExpired:
            pass
        finally:
            os.kill(server.pid, signal.SIGCONT)
        code = proc.wait(timeout=900)
        took = time.time() - t0
        err = proc.stderr.read().decode().strip()
        what = "finished" if code == 0 else f"exit {code}: {err.splitlines()[-1][:200] if err else '(no message)'}"
        tb = "traceback" if "Traceback" in err else "no traceback"
        rerun = subprocess.run(cmd, env=run_env, cwd=env["PYTHONPATH"], capture_output=True, text=True)
        local = tmp / "copy.zarr"
        fs.invalidate_cache()
        fs.get("bench/st.zarr/", str(local) + "/", recursive=True)
        try:
            assert_same_store(ref, local, sources=False)
            same = "rerun store equal to a local build"
        except Exception as exc:  # noqa: BLE001 - report what differs
            same = f"rerun store NOT equal to a local build ({type(exc).__name__})"
        return (f"{what} ({took:.0f} s after the stop; {tb}); rerun exit {rerun.returncode}"
                f"{' (nothing to do)' if 'nothing to do' in rerun.stdout else ''}; {same}")


_FUZZ_CHILD = """
import collections, json, sys, warnings
sys.path[:0] = [sys.argv[1], sys.argv[2]]
import numpy as np
from pathlib import Path
from _fuzz import FORMATS, base_files, fd_output, mutate, reference_xyz
from lidpm_data.formats import kitti
from lidpm_data.errors import DataError
from lidpm_data.formats.pointio import read_cloud
tmp, n = Path(sys.argv[3]), int(sys.argv[4])
rng = np.random.default_rng(0)
counts = collections.Counter()
for fmt, base in base_files(tmp / "base", rng).items():
    data0 = base.read_bytes()
    for k in range(n):
        data, _ = mutate(data0, rng)
        path = tmp / f"{fmt}-{k}{FORMATS[fmt]}"
        path.write_bytes(data)
        with warnings.catch_warnings(record=True) as caught, fd_output() as out:
            warnings.simplefilter("always")
            try:
                got = kitti.read_label(path) if fmt == "label" else read_cloud(path)
                counts["accepted"] += 1
                if fmt.startswith(("ply", "pcd")):
                    status, ref = reference_xyz(data)
                    if status == "invalid" or (status == "ok" and not np.array_equal(ref, got.xyz)):
                        counts["accepted with points other than the file's"] += 1
            except DataError as exc:
                counts["refused in one line" if "\\n" not in str(exc) else "refused in several lines"] += 1
            except Exception as exc:
                counts["other exception: " + type(exc).__name__] += 1
        if out[0].strip():
            counts["printed to the terminal"] += 1
        if caught:
            counts["warned"] += 1
print(json.dumps(counts))
"""


def fuzz_readers(repo: Path, env: dict, tmp: Path, per_format: int) -> str:
    """The mutated files of ``tests/_fuzz.py`` (seed 0) read by ``repo``'s readers: counts of outcomes."""
    res = subprocess.run([sys.executable, "-c", _FUZZ_CHILD, str(repo.resolve()), str(HERE / "tests"), str(tmp),
                          str(per_format)], env=env, capture_output=True, text=True, timeout=1800)
    if res.returncode != 0:
        return f"the reader run failed: {res.stderr.strip().splitlines()[-1] if res.stderr.strip() else res.returncode}"
    import json

    counts = json.loads(res.stdout.strip().splitlines()[-1])
    files = sum(v for k, v in counts.items() if k == "accepted" or k.startswith(("refused", "other")))
    return f"{files} files: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1]))


def kill_cases(root: Path, cfg: Path, tmp: Path, env: dict, repo: Path) -> None:
    """``kill -9`` of build and complete with process workers: what is left behind."""
    t0 = time.time()
    out = tmp / "k.zarr"
    build = [sys.executable, "-m", "pipelines", "build", str(root), str(out), "-c", str(cfg), "--scheduler",
             "processes", "--workers", "2"]
    print("kill -9 build (processes, 2 workers) mid-crop/sample:",
          orphans_after_kill(build, lambda: '"000002"' in _text(out / "sequences/00/records/sample/zarr.json"),
                             env),
          f"[{time.time() - t0:.0f} s]", flush=True)
    subprocess.run(build[:-4] + ["--scheduler", "synchronous"], env=env, capture_output=True, check=True,
                   cwd=repo)
    t0 = time.time()
    comp = [sys.executable, "-m", "pipelines", "complete", str(out), "--run", "k", "--scans", "0-3", "--steps",
            "2", "--scheduler", "processes", "--workers", "2"]
    print("kill -9 complete (processes, 2 workers) after its first scan:",
          orphans_after_kill(comp, lambda: any(_done(p) for p in (out / "runs/k/00").glob("*/zarr.json")), env),
          f"[{time.time() - t0:.0f} s]", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repo", type=Path, default=HERE)
    ap.add_argument("--trials", type=int, default=3, help="concurrent-build trials")
    ap.add_argument("--only", default="kill,concurrent,stall,fuzz", help="cases to run (comma-separated)")
    ap.add_argument("--stall", type=float, default=40.0, help="seconds the S3 server stays stopped")
    ap.add_argument("--fuzz-per-format", type=int, default=50)
    args = ap.parse_args()
    from _buildtools import SMALL, tiny_world

    only = set(args.only.split(","))
    env = {**os.environ, "PYTHONPATH": str(args.repo.resolve()), "OMP_NUM_THREADS": "1", "COLUMNS": "200"}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        root = tiny_world(tmp / "data", n_scans=16, n_points=6000)
        cfg = tmp / "b.yaml"
        cfg.write_text(yaml.safe_dump(SMALL))
        ref = tmp / "ref.zarr"
        subprocess.run([sys.executable, "-m", "pipelines", "build", str(root), str(ref), "-c", str(cfg),
                        "--scheduler", "synchronous"], env=env, capture_output=True, check=True, cwd=args.repo)
        if "fuzz" in only:
            t0 = time.time()
            (tmp / "fuzz").mkdir()
            print("damaged point-cloud files read in-process (8 formats, seed 0):",
                  fuzz_readers(args.repo, env, tmp / "fuzz", args.fuzz_per_format), f"[{time.time() - t0:.0f} s]",
                  flush=True)
        if "stall" in only:
            t0 = time.time()
            (tmp / "s3").mkdir()
            print(f"S3 server stopped {args.stall:.0f} s in the middle of a build (default client settings):",
                  stalled_s3_build(root, cfg, ref, env, tmp / "s3", args.stall), f"[{time.time() - t0:.0f} s]",
                  flush=True)
        if "kill" in only:
            kill_cases(root, cfg, tmp, env, args.repo)
        for trial in range(args.trials if "concurrent" in only else 0):
            t0 = time.time()
            print(f"two concurrent builds on a new store, trial {trial}:",
                  concurrent_builds(root, cfg, tmp / f"c{trial}.zarr", ref, env), f"[{time.time() - t0:.0f} s]",
                  flush=True)


if __name__ == "__main__":
    main()
