"""Fault measurements for ``benchmarks/RESULTS.md``: what is left after ``kill -9`` of a command with process
workers, and what a second concurrent writer does to a store.

    python benchmarks/faults.py [--repo PATH]        # PATH: another checkout to measure (a baseline)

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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repo", type=Path, default=HERE)
    ap.add_argument("--trials", type=int, default=3, help="concurrent-build trials")
    args = ap.parse_args()
    from _buildtools import SMALL, tiny_world

    env = {**os.environ, "PYTHONPATH": str(args.repo.resolve()), "OMP_NUM_THREADS": "1", "COLUMNS": "200"}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        root = tiny_world(tmp / "data", n_scans=16, n_points=6000)
        cfg = tmp / "b.yaml"
        cfg.write_text(yaml.safe_dump(SMALL))
        t0 = time.time()
        out = tmp / "k.zarr"
        build = [sys.executable, "-m", "pipelines", "build", str(root), str(out), "-c", str(cfg), "--scheduler",
                 "processes", "--workers", "2"]
        print("kill -9 build (processes, 2 workers) mid-crop/sample:",
              orphans_after_kill(build, lambda: '"000002"' in _text(out / "sequences/00/records/sample/zarr.json"),
                                 env),
              f"[{time.time() - t0:.0f} s]", flush=True)
        subprocess.run(build[:-4] + ["--scheduler", "synchronous"], env=env, capture_output=True, check=True,
                       cwd=args.repo)
        t0 = time.time()
        comp = [sys.executable, "-m", "pipelines", "complete", str(out), "--run", "k", "--scans", "0-3", "--steps",
                "2", "--scheduler", "processes", "--workers", "2"]
        print("kill -9 complete (processes, 2 workers) after its first scan:",
              orphans_after_kill(comp, lambda: any(_done(p) for p in (out / "runs/k/00").glob("*/zarr.json")), env),
              f"[{time.time() - t0:.0f} s]", flush=True)
        ref = tmp / "ref.zarr"
        subprocess.run([*build[:4], str(root), str(ref), "-c", str(cfg), "--scheduler", "synchronous"], env=env,
                       capture_output=True, check=True, cwd=args.repo)
        for trial in range(args.trials):
            t0 = time.time()
            print(f"two concurrent builds on a new store, trial {trial}:",
                  concurrent_builds(root, cfg, tmp / f"c{trial}.zarr", ref, env), f"[{time.time() - t0:.0f} s]",
                  flush=True)


if __name__ == "__main__":
    main()
