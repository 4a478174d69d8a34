"""Speed of scene resimulation without a model (``lidpm-data resample STORE --stage scene``) on full-density scans.

Builds (once, cached in ``--work``) a store of a synthetic HDL-64E drive at the sensor's full 2048 columns
(~120K points a scan), then times, in one run and on the same machine, the resimulation of ``--scans`` scans
into an HDL-32E KITTI tree through the command's own code path (``plan_inputs`` + ``resample_to_kitti``):

* the scene source (the scan plus the drive's map around it) with 1 and with ``--workers`` processes;
* the raw scan alone (``resample`` of the scan files), the baseline a user has without any map.

First, on one scene, the CPU time of each cut, old way against new way: the z-buffer in its numpy formulation
against the compiled kernels, the scan's ring recovery against reading the rings the build kept, the map's
visibility from the scan as numpy masks over a binary row search against the slope table and one compiled pass,
and the scan's range image by ``np.minimum.at`` against its kernel. Then scans/s of each run and its steady rate
(from the times the scans' results came back: the scans after the first quarter over the time they took, without
the workers' start-up, the compiled kernels' loading and the map's first read), and their ratios. Run::

    .venv/bin/python benchmarks/bench_scene.py                      # 40-scan world, 32 scans timed
    .venv/bin/python benchmarks/bench_scene.py --scans 40 --workers 2
    .venv/bin/python benchmarks/bench_scene.py --scans 40 --workers 2 --repeat 3   # the spread in one run
    .venv/bin/python benchmarks/bench_scene.py --store STORE --raw SCANS --scans 22  # a store of a real drive
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

os.environ.setdefault("OMP_NUM_THREADS", "1")


def main() -> None:
    from lidpm_data.sensors import get_sensor
    from lidpm_data.sensors.resample import ResampleConfig
    from lidpm_data.synth import SynthConfig, generate_world
    from pipelines.build import build
    from pipelines.resampling import plan_inputs, resample_to_kitti

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world-scans", type=int, default=40)
    ap.add_argument("--scans", type=int, default=32, help="scans timed (the first ones of the drive)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--work", type=Path, default=Path("/tmp/lidpm_bench_scene"))
    ap.add_argument("--repeat", type=int, default=1, help="run the four timings this many times (the last is "
                    "summarised, every repeat's scene rate is listed)")
    ap.add_argument("--store", type=Path, default=None, help="time this built store instead of the synthetic "
                    "drive's (e.g. the real drive's); with --raw, the scan folder it was built from")
    ap.add_argument("--raw", type=Path, default=None, help="the scans --store was built from (the raw baseline)")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    if args.store is not None:
        if args.raw is None:
            ap.error("--store needs --raw, the scans it was built from")
        world, store = args.raw, args.store
    else:
        world = args.work / f"world_s{args.seed}_n{args.world_scans}"
        if not (world / "sequences/00/synth/config.json").is_file():
            generate_world(world, SynthConfig(n_scans=args.world_scans, seed=args.seed, sensor="hdl64e"))
        store = args.work / f"store_s{args.seed}_n{args.world_scans}.zarr"
        if not (store / ".built").is_file():
            build(world, store, until="map", scheduler="threads")
            (store / ".built").write_text("")
    sensor = get_sensor("hdl32e")
    cfg = ResampleConfig()
    rates = {}

    def run(name: str, source, stage: str | None, workers: int) -> None:
        """One run over ``--scans`` scans: its rate, and the steady rate from the time each scan's result came
        back (the scans after the first quarter over the time they took: what a long dataset sees once the
        workers are up and the map is read)."""
        plans = plan_inputs(source, stage=stage)
        for plan in plans:
            plan.scans = plan.scans[: args.scans]
        n = sum(len(p.scans) for p in plans)
        out = args.work / f"out_{name}"
        shutil.rmtree(out, ignore_errors=True)
        stamps: list[float] = []
        t0 = time.perf_counter()
        resample_to_kitti(source, plans, out, sensor, cfg, workers=workers,
                          progress=lambda *_: stamps.append(time.perf_counter()))
        dt = time.perf_counter() - t0
        first = max(1, n // 4)
        steady = (n - first) / max(stamps[-1] - stamps[first - 1], 1e-9)
        rates[name] = steady
        print(f"{name:22s} {n} scans in {dt:6.1f} s = {n / dt:5.2f} scans/s (first scan after "
              f"{stamps[0] - t0:4.1f} s); steady {steady:5.2f} scans/s", flush=True)

    speed = [machine_ms()]
    if args.store is None:  # the one-scene cuts are timed on the synthetic drive (a store may lack kept rings)
        parts(store, sensor)
    many = f"scene, {args.workers} processes"
    repeats = []
    for k in range(args.repeat):  # the whole set again: the machine's speed drifts between runs
        if k:
            print(f"-- repeat {k + 1} of {args.repeat}", flush=True)
        run("raw scans, 1 process", world, None, 1)
        run(f"raw scans, {args.workers} processes", world, None, args.workers)
        run("scene, 1 process", store, "scene", 1)
        run(many, store, "scene", args.workers)
        repeats.append(rates[many])
    if args.repeat > 1:
        print(f"scene with {args.workers} processes, steady, per repeat: "
              + ", ".join(f"{v:.2f}" for v in repeats) + " scans/s", flush=True)
    load = os.getloadavg()[0]
    speed.append(machine_ms())
    print(f"machine speed reference (numpy sort of 2M floats): {speed[0]:.1f} ms at the start, {speed[1]:.1f} ms at "
          "the end")
    print(f"\nsteady rates: scene with {args.workers} processes {rates[many]:.2f} scans/s (target 10); "
          f"{rates[many] / rates['scene, 1 process']:.2f} x one process; "
          f"{rates[many] / rates[f'raw scans, {args.workers} processes']:.2f} x the raw scans' rate; "
          f"load average {load:.1f}")


def machine_ms() -> float:
    """A fixed piece of work (numpy sorting 2M floats, best of 5) in ms: this shared machine's speed drifts by
    tens of percent over minutes, so each run prints it at its start and end."""
    import numpy as np

    a = np.random.default_rng(0).random(2_000_000)
    best = float("inf")
    for _ in range(5):
        t = time.perf_counter()
        np.sort(a)
        best = min(best, time.perf_counter() - t)
    return 1000 * best


def parts(store: Path, sensor) -> None:
    """CPU ms of the costs this benchmark was cut on, old way against new way, on one scene (min of 5): the
    z-buffer in its numpy formulation (``tests/_zbuffer_numpy.py``) against the compiled kernels; the scan's ring
    recovery against reading the rings the build kept; the map's visibility as numpy masks over a binary row
    search (``tests/_rangeimage_numpy.py``) against the slope table and one compiled pass; the scan's range image
    by ``np.minimum.at`` against its kernel."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    import numpy as np
    from _rangeimage_numpy import unanswered_or_hidden
    from _zbuffer_numpy import zbuffer_numpy

    from lidpm_data.drive.rangeimage import RangeImage, columns
    from lidpm_data.drive.rings import recover_rings
    from lidpm_data.sensors.resample import zbuffer
    from lidpm_data.store import open_store
    from pipelines.scenes import StoreScenes, scene_ranks

    st = open_store(store)
    seq = st.sequences[0]
    scenes = StoreScenes(st)
    sc = scenes.scene(seq, 5, same_origin=True)
    ranks = scene_ranks(sc)
    xyz = st.read_raw(seq, 5)[0][:, :3]

    def cpu_ms(f) -> float:
        f()
        best = float("inf")
        for _ in range(5):
            t = time.process_time()
            f()
            best = min(best, time.process_time() - t)
        return 1000 * best

    rows = [("z-buffer of the scene", lambda: zbuffer_numpy(sc.xyz, sensor, secondary=ranks),
             lambda: zbuffer(sc.xyz, sensor, secondary=ranks)),
            ("the scan's rings", lambda: recover_rings(xyz), lambda: st.read_rings(seq, 5))]
    # the map's visibility from the scan (the scene's largest cost after the z-buffer) and the scan's range image
    pose = st.poses(seq)[5]
    own = scenes.view(seq, 5)
    rings = st.read_rings(seq, 5)
    near, local = scenes.map_rows_near(seq, pose)

    def masks_binary_search():
        p = local.astype(np.float32)
        unanswered, hidden = unanswered_or_hidden(own.image, p, 0.5, binary_search=True)
        drop = unanswered | hidden
        return near[~drop], p[~drop]

    def image_minimum_at():
        rho = np.hypot(xyz[:, 0].astype(np.float64), xyz[:, 1].astype(np.float64))
        ok = (rings.row >= 0) & (rho > 1.0)
        w = rings.beams.n_azimuth
        img = np.full(rings.beams.n_beams * w, np.inf, np.float32)
        np.minimum.at(img, rings.row[ok].astype(np.int64) * w + columns(xyz[ok], w), rho[ok].astype(np.float32))
        return img

    def visible():
        kept, pts = own.image.visible(local, 0.5)
        return near[kept], pts

    a, b = masks_binary_search(), visible()
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True)), "the two map visibility paths differ"
    rows += [("the map's visibility", masks_binary_search, visible),
             ("the scan's range image", image_minimum_at, lambda: RangeImage.from_points(xyz, rings))]
    print(f"one scene: {len(sc.xyz)} points ({sc.counts()}); the map around the scan {len(local)} points")
    for name, old, new in rows:
        a, b = cpu_ms(old), cpu_ms(new)
        print(f"{name:22s} before {a:6.1f} CPU ms, now {b:6.1f} CPU ms: {a / b:5.1f} x", flush=True)


if __name__ == "__main__":
    main()
