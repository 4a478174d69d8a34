"""Time and peak memory of the completion metrics per scan: sparse voxel keys vs LiDiff's dense histograms.

Each measurement runs in a fresh subprocess; after the clouds are made the peak RSS is reset
(``/proc/self/clear_refs``) and the reported memory is the new peak (``VmHWM``) minus the RSS at that point: what
the metric itself adds. Time (wall) and CPU time (all threads of the process) are the best of ``--repeats``
calls; on a shared machine the wall time depends on the load, printed before and after. Clouds are street-like
(ground, walls, poles, clutter within 50 m); the prediction is a noisy resample of the GT plus 10 % outliers.

- ``sparse full``: :func:`lidpm_data.metrics.scan_metrics` — CD, JSD 3D + BEV, IoU at 0.5/0.2/0.1, P/R/F.
- ``sparse hist@0.5``: only the 0.5 m part (JSD 3D + BEV + IoU 0.5) with sparse keys.
- ``dense hist@0.5``: the same 0.5 m part the LiDiff way: 200^3 ``np.histogramdd`` per cloud, clip/sum for BEV,
  dense boolean grids for the IoU. (At 0.2 / 0.1 m the dense grids are 125M / 1000M cells = 1 / 8 GB float64 per
  histogram; not run.)

    .venv/bin/python benchmarks/bench_metrics.py            # 180K/180K, 180K/500K, 500K/500K
    .venv/bin/python benchmarks/bench_metrics.py --quick    # 180K/180K only
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np


def street(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` points of a street-like scene within 50 m."""
    parts = []
    k = n // 2
    r = 50 * np.sqrt(rng.uniform(0.005, 1, k))
    a = rng.uniform(0, 2 * np.pi, k)
    parts.append(np.c_[r * np.cos(a), r * np.sin(a), rng.normal(-1.73, 0.03, k)])  # ground
    k = n // 5
    for y in (9.0, -11.0):  # facades
        parts.append(np.c_[rng.uniform(-48, 48, k // 2), y + rng.normal(0, 0.02, k // 2), rng.uniform(-1.7, 6, k // 2)])
    k = n // 10
    centers = rng.uniform(-40, 40, (40, 2))
    c = centers[rng.integers(0, 40, k)]
    parts.append(np.c_[c + rng.normal(0, 0.1, (k, 2)), rng.uniform(-1.7, 4, k)])  # poles
    rest = n - sum(len(p) for p in parts)
    parts.append(rng.uniform([-45, -45, -1.7], [45, 45, 2.5], (rest, 3)))  # clutter
    return np.concatenate(parts).astype(np.float32)


def make_pair(n_pred: int, n_gt: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    gt = street(rng, n_gt)
    n_in = int(0.9 * n_pred)
    pred = gt[rng.integers(0, n_gt, n_in)] + rng.normal(0, 0.05, (n_in, 3)).astype(np.float32)
    pred = np.concatenate([pred, street(rng, n_pred - n_in) + rng.normal(0, 0.5, (n_pred - n_in, 3))])
    return pred.astype(np.float32), gt


def dense_hist_part(pred: np.ndarray, gt: np.ndarray) -> dict:
    """LiDiff's dense 0.5 m computation of JSD 3D, JSD BEV and the IoU 0.5 counts."""
    from scipy.spatial.distance import jensenshannon

    rng3 = [[-50, 50]] * 3
    hg = np.histogramdd(gt.astype(np.float64), bins=200, range=rng3)[0]
    hp = np.histogramdd(pred.astype(np.float64), bins=200, range=rng3)[0]
    j3 = jensenshannon((hg / hg.sum()).flatten(), (hp / hp.sum()).flatten())
    bg, bp = np.clip(hg, 0, 1).sum(-1), np.clip(hp, 0, 1).sum(-1)
    jb = jensenshannon((bg / bg.sum()).flatten(), (bp / bp.sum()).flatten())
    og, op = hg.astype(bool).astype(int), hp.astype(bool).astype(int)
    tp = int(((og == 1) & (op == 1)).sum())
    fn = int(((og == 1) & (op == 0)).sum())
    fp = int(((og == 0) & (op == 1)).sum())
    return {"jsd_3d": float(j3), "jsd_bev": float(jb), "tp": tp, "fp": fp, "fn": fn}


def sparse_hist_part(pred: np.ndarray, gt: np.ndarray) -> dict:
    from lidpm_data import metrics as M

    hg, hp = M.SparseHistogram.of(gt, 0.5), M.SparseHistogram.of(pred, 0.5)
    c = M.iou_counts_of_keys(hg.keys, hp.keys)
    return {"jsd_3d": M.jsd_of_histograms(hg, hp), "jsd_bev": M.jsd_of_histograms(hg.bev(), hp.bev()),
            "tp": c.tp, "fp": c.fp, "fn": c.fn}


def sparse_full(pred: np.ndarray, gt: np.ndarray) -> dict:
    from lidpm_data import metrics as M

    return M.scan_metrics(pred, gt).metrics()


WAYS = {"sparse full": sparse_full, "sparse hist@0.5": sparse_hist_part, "dense hist@0.5": dense_hist_part}


def child(way: str, n_pred: int, n_gt: int, repeats: int) -> None:
    import gc

    import scipy.integrate  # noqa: F401  (imports stay outside the measured region)
    import scipy.spatial  # noqa: F401
    import scipy.spatial.distance  # noqa: F401

    import lidpm_data.metrics  # noqa: F401

    pred, gt = make_pair(n_pred, n_gt)
    gt[:1000].copy()  # no warm-up call: it would reach the dense way's peak before the measurement
    gc.collect()
    _reset_peak()
    base = _status_kb("VmRSS")
    times, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = WAYS[way](pred, gt)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    peak = _status_kb("VmHWM")
    print(json.dumps({"way": way, "n_pred": n_pred, "n_gt": n_gt, "time_s": min(times), "times": times,
                      "cpu_s": min(cpu), "peak_extra_mb": (peak - base) / 1024, "result": out}))


def _reset_peak() -> None:
    """Reset the peak RSS (VmHWM) of this process (Linux >= 4.0: write 5 to /proc/self/clear_refs)."""
    with open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def measure(way: str, n_pred: int, n_gt: int, repeats: int) -> dict:
    cmd = [sys.executable, __file__, "--child", way, str(n_pred), str(n_gt), str(repeats)]
    res = subprocess.run(cmd, capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": os.path.dirname(os.path.dirname(__file__))})
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--child", nargs=4)
    args = ap.parse_args()
    if args.child:
        way, n_pred, n_gt, rep = args.child
        child(way, int(n_pred), int(n_gt), int(rep))
        return
    sizes = [(180_000, 180_000)] if args.quick else [(180_000, 180_000), (180_000, 500_000), (500_000, 500_000)]
    print(f"cores: {os.cpu_count()}, load average before: {os.getloadavg()[0]:.2f}; best of {args.repeats}")
    print(f"{'pred/gt points':>16} | {'way':<16} | {'time (s)':>8} | {'CPU (s)':>7} | {'peak extra (MB)':>15}")
    for n_pred, n_gt in sizes:
        rows = {w: measure(w, n_pred, n_gt, args.repeats) for w in WAYS}
        for w, r in rows.items():
            print(f"{n_pred // 1000:>7}K/{n_gt // 1000:>4}K | {w:<16} | {r['time_s']:8.3f} | {r['cpu_s']:7.3f} | "
                  f"{r['peak_extra_mb']:15.1f}")
        s, d = rows["sparse hist@0.5"], rows["dense hist@0.5"]
        same = (s["result"]["tp"], s["result"]["fp"], s["result"]["fn"]) == \
               (d["result"]["tp"], d["result"]["fp"], d["result"]["fn"])
        djs = max(abs(s["result"][k] - d["result"][k]) for k in ("jsd_3d", "jsd_bev"))
        print(f"{'':>16}   0.5 m part: dense/sparse time x{d['time_s'] / s['time_s']:.1f}, memory "
              f"x{d['peak_extra_mb'] / max(s['peak_extra_mb'], 0.1):.1f}; IoU counts equal: {same}; "
              f"max |JSD diff| {djs:.1e}")
        f = rows["sparse full"]
        ok = f["time_s"] <= 1.0 and f["peak_extra_mb"] <= 200
        print(f"{'':>16}   full sparse metrics: {f['time_s']:.3f} s, {f['peak_extra_mb']:.0f} MB -> target "
              f"<=1 s and <=200 MB {'met' if ok else 'NOT met'}")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
