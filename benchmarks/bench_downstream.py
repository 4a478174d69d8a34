"""Downstream proof: does a dataset made by lidpm train a better segmentation network for the new sensor?

A synthetic world is a labelled mesh, so the same drive can be scanned, at the same poses and times, by the
source sensor (HDL-64E: the world's own scans) and by the target sensor (HDL-32E, same mount, the same range
noise and ray drop), labels from the hit triangles. Training sets, all of the same scans (the same poses) of
the training sequences, their labels carried as lidpm carries them, and the same training budget:

* ``source``: the 64-beam scans as they are;
* ``raw``: each 64-beam scan resimulated alone as a 32-beam scan (``lidpm-data resample TREE --sensor 32beam``);
* ``fused``: the bundled completer's completion of the scan fused with it, resimulated
  (``lidpm-data complete STORE --run NAME --resample 32beam --source fused``: on a store, the one-pass completer
  and the confidence rule, ``complete --resample``'s defaults; ``--model diffusion`` completes with the bundled
  diffusion model instead, as earlier runs did);
* ``scene``: the scan plus the drive's map around it, no model (``lidpm-data resample STORE --stage scene``);
* ``scene-comp``: the same plus the completed points where no scan of the drive saw anything (the default
  source of ``complete --resample`` on a store);
* ``target``: the true 32-beam scans of those poses (the ceiling).

Test set: true 32-beam scans of other sequences (other streets) that no training set saw. The instrument is
the small sparse UNet of :mod:`segnet` (same recipe for every set); the score is the mIoU over the
SemanticKITTI learning classes present in the test set (points within 50 m), mean +- std over the training
seeds, with per-class IoU; and the same scores over the test points inside the source sensor's field of view
(the network still sees the whole scan), which separates what resimulating the pattern changes from what the
source sensor never looked at.

A label-free proxy (what can be measured on a real drive without labels): for every training set, its
distance to the target scans of the same poses in statistics that need no labels — the per-ring point-count
error, the range histogram, the histogram of occupied neighbours per 0.2 m voxel, and the Frechet distance of
the per-voxel features of the ``source``-trained network. On the synthetic world the ranking they give is
compared with the mIoU ranking (how far the proxy can be trusted); on the real drive of ``../shared/data``
(even rings = the dataset, odd rings = the truth, as ``fidelity_realdrive.py``) they are measured for the even
rings as they are, the even rings resimulated alone, and the store's scene resimulated.

Everything is cached in ``--work`` (worlds, store, completions, the training sets, every trained run), so an
interrupted run goes on where it stopped. ``--quick`` is the full mode cut to what fits in 20 minutes on 2 cores:
one training street of the full mode's two (40 scans: a shorter drive's map holds too little of what the target
sensor sees above the source), the full mode's test set (40 scans of two other streets) and its 600 steps of two
scans, one seed, and the sets ``raw``, ``scene`` and ``target``. Run::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_downstream.py --quick --workers 2
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_downstream.py --quick --world-seed 11 --real-frames ''
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_downstream.py --sets source,raw,scene,target \
        --workers 2 --json downstream.json
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_downstream.py --quick --direction 32to64 --workers 2
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_downstream.py --sets raw,fused,scene,target --workers 2 \
        --real-frames '' --mount-offset 0,0,0.5

``--mount-offset X,Y,Z`` (metres, the source sensor's frame) mounts the target sensor elsewhere: every target
scan (training target and test set) is cast from there and every set is resimulated for there
(``--mount-offset`` of ``resample`` / ``complete``), so the new sensor looks into space the source never saw
(over and behind the cars of a taller vehicle): where a completion can matter. The worlds, the store and the
completions are the same-mount run's; the sets, the test set and the trained runs carry the offset in their
names (:func:`mount_tag`); the real drive's proxy is skipped.

``--direction 32to64`` turns the transfer around (the nuScenes -> KITTI direction): the worlds are scanned by an
HDL-32E, the sets are resimulated as HDL-64E scans and tested on true HDL-64E scans of the test streets.

Measured on the 2-core box (``benchmarks/RESULTS.md``): ``--quick --workers 2`` 15 min alone, from nothing (seed 59);
the full mode with ``--sets source,raw,scene,target --workers 2`` 103 min while sharing the box with other runs
(trainings 6-40 min each; a 64-beam ``source`` training costs about twice a 32-beam one). ``fused`` and
``scene-comp`` add the completions of the 20 training poses (the one-pass completer: 70-87 s with ``--workers 2``;
``--model diffusion``: 645 s on one core, 313 s with ``--workers 2``) and their trainings; the five 32-beam sets with
three seeds each took 49 min from nothing (seed 11: data 6 min, 15 trainings 43 min, two at a time).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("OMP_NUM_THREADS", "1")

import segnet  # noqa: E402

SETS = ("source", "raw", "fused", "scene", "scene-comp", "target")
# what fits in 20 minutes on 2 cores: not the completions (about 32 s a scan), nor a 64-beam training (twice a 32-beam)
QUICK_SETS = ("raw", "scene", "target")
#: the transfer directions: (source sensor, target sensor). 64to32: the HDL-64E drive resimulated as an HDL-32E (the
#: SemanticKITTI -> nuScenes direction); 32to64: an HDL-32E drive resimulated as an HDL-64E (nuScenes -> KITTI). The
#: direction is read from the environment too, so that the training processes see the one ``main`` picked.
DIRECTIONS = {"64to32": ("hdl64e", "hdl32e"), "32to64": ("hdl32e", "hdl64e")}
DIRECTION_ENV = "LIDPM_DOWNSTREAM_DIRECTION"
SOURCE_SENSOR, TARGET_SENSOR = DIRECTIONS[os.environ.get(DIRECTION_ENV, "64to32")]
#: the target sensor's origin in the source sensor's frame (``--mount-offset``; the environment carries it to the
#: training processes, which score the field of view from the source's origin)
MOUNT_ENV = "LIDPM_DOWNSTREAM_MOUNT"
MOUNT = tuple(float(v) for v in os.environ[MOUNT_ENV].split(",")) if os.environ.get(MOUNT_ENV) else (0.0, 0.0, 0.0)
RUN = "down"  # the completion run's name in the training store: ``down-`` and the completer (:func:`completer_id`)
#: the sets made of completions: ``--model`` picks their completer (default: ``complete --resample``'s on a store,
#: pipelines.complete.RESAMPLE_DEFAULT_MODEL) and their caches carry its name and settings (:func:`completer_id`)
COMPLETION_SETS = ("fused", "scene-comp")


def completion_config(model: str):
    """The config ``complete`` gives the bundled ``model`` on a store (bundled refinement, confidence rule)."""
    from pipelines.complete import CompleteConfig, default_model_checkpoint, resolve_refine

    return CompleteConfig(checkpoint=default_model_checkpoint(model), model=model, refine=resolve_refine(None, None))


def completer_id(model: str) -> str:
    """``model`` and a digest of its completion settings and of its checkpoints' contents: the name under which
    its completion run, sets and trained runs are cached, so that a changed model, refiner or fusion rule (a new
    bundle, snapping) never reuses the sets of the old one. (A change of code that leaves every setting as it
    was is not seen: use a new ``--work`` then.)"""
    from pipelines.complete import model_digests

    cfg = completion_config(model)
    settings = {k: v for k, v in cfg.model_dump(mode="json").items() if k not in ("checkpoint", "refine")}
    return f"{model}-{short_digest(json.dumps({**settings, **model_digests(cfg)}, sort_keys=True), 6)}"


def set_file(name: str, completer: str) -> str:
    """The cache name of training set ``name`` (or ``test``): a completion set carries its completer
    (:func:`completer_id`); every set but ``source`` (the source's own scans) carries the target's mount
    (:func:`mount_tag`)."""
    base = f"{name}-{completer}" if name in COMPLETION_SETS else name
    return base if name == "source" else base + mount_tag(MOUNT)


def mount_tag(offset: tuple[float, float, float]) -> str:
    """``""`` for the source's own mount (the names every earlier run cached under), else ``_at`` and the offset."""
    if not any(offset):
        return ""
    return "_at" + "_".join(f"{v:g}" for v in offset)


def parse_mount(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(np.isfinite(values)):
        print(f"bench_downstream.py: --mount-offset: expected three numbers X,Y,Z in metres, got {text!r}",
              file=sys.stderr)
        raise SystemExit(2)
    return values  # type: ignore[return-value]


def completion_run_name(completer: str) -> str:
    return f"{RUN}-{completer}"


@dataclass(frozen=True)
class Mode:
    train_seqs: tuple[str, ...]
    test_seqs: tuple[str, ...]
    world_scans: int  # scans of every sequence (1 m apart)
    train_every: int  # training scans: every k-th scan of the training sequences
    test_every: int
    steps: int
    batch: int  # scans per optimizer step
    seeds: int


TRAINING_FIELDS = ("steps", "batch", "seeds")  # what the trained runs are keyed by, not the data they train on

MODES = {
    # the full mode's streets (40 scans: the drive the scene's map is made of), test set and training budget; one
    # training street and one seed
    "quick": Mode(("00",), ("01", "03"), 40, 2, 2, 600, 2, 1),
    "full": Mode(("00", "02"), ("01", "03"), 40, 4, 2, 600, 2, 3),
}


def mode_dir(root: Path, name: str, mode: Mode, world_seed: int, direction: str = "64to32") -> Path:
    """The cache of one mode on one world: named by the mode, the direction (other than the first), the world seed
    and a digest of the mode's data settings (the worlds, store and sets of other streets or scans are never reused;
    the trained runs inside are keyed by the network's recipe and seed)."""
    data = {k: v for k, v in mode.__dict__.items() if k not in TRAINING_FIELDS}  # a new field keys the cache too
    tag = "" if direction == "64to32" else f"_{direction}"
    return root / f"{name}{tag}_w{world_seed}_{short_digest(json.dumps(data, sort_keys=True), 6)}"


def short_digest(text: str, n: int) -> str:
    """The first ``n`` hex digits of the SHA-1 of ``text``: the name of a cache keyed by settings."""
    return hashlib.sha1(text.encode()).hexdigest()[:n]


def log(text: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {text}", flush=True)


# ----------------------------------------------------------------------------- worlds and scans
def world(root: Path, seqs: tuple[str, ...], n_scans: int, seed: int, n_azimuth: int | None = None) -> Path:
    from lidpm_data.synth import SynthConfig, generate_world

    if not all((root / "sequences" / s / "synth" / "config.json").is_file() for s in seqs):
        generate_world(root, SynthConfig(sequences=list(seqs), n_scans=n_scans, seed=seed, sensor=SOURCE_SENSOR,
                                         n_azimuth=n_azimuth))
    return root


def target_scan(truth, i: int, sensor, seed: int, offset: tuple[float, float, float] | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """The scan the target sensor records at scan ``i``'s pose and time, mounted at ``offset`` in the source
    sensor's frame (None: :data:`MOUNT`): the static mesh plus the moving objects where they are then, the
    world's range noise and ray drop; (N, 4) points in its frame and raw labels."""
    from lidpm_data.synth.mesh import LabelledMesh
    from lidpm_data.synth.scanner import scan_mesh

    cfg = truth.config
    v, f, lab, inst = truth.mesh_at(i, with_instances=True)
    seq = int(truth.meta["sequence"])
    mount = np.eye(4)
    mount[:3, 3] = MOUNT if offset is None else offset
    return scan_mesh(LabelledMesh(v, f, lab, inst), sensor, truth.lidar_poses[i] @ mount,
                     np.random.default_rng([seed, seq, 1000 + i]), None, cfg.range_noise, cfg.drop_prob)


def learning(raw_labels: np.ndarray) -> np.ndarray:
    from lidpm_data.formats.labels import learning_lut

    return learning_lut()[np.asarray(raw_labels, np.uint32) & 0xFFFF]


Keys = list[tuple[str, int]]


def save_set(path: Path, scans: list[segnet.Scan]) -> None:
    arrays = {}
    for k, s in enumerate(scans):
        arrays[f"x{k}"] = s.xyz.astype(np.float32)
        arrays[f"l{k}"] = s.labels.astype(np.uint8)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def load_set(path: Path) -> list[segnet.Scan]:
    with np.load(path) as z:
        n = len([k for k in z.files if k.startswith("x")])
        return [segnet.Scan(z[f"x{k}"], z[f"l{k}"].astype(np.int64)) for k in range(n)]


def read_tree(root: Path, keys: Keys) -> list[segnet.Scan]:
    """Scans (by store index = file stem) of a resampled SemanticKITTI tree, learning classes."""
    from lidpm_data.formats import kitti

    out, seqs = [], {}
    for seq, i in keys:
        if seq not in seqs:
            seqs[seq] = kitti.open_sequence(root, seq)
        s = seqs[seq]
        pts, lab = s.read(s.scan_ids.index(f"{i:06d}"))
        out.append(segnet.Scan(pts[:, :3], learning(lab)))
    return out


def resampled(source, plans, keys: Keys, out: Path, workers: int) -> list[segnet.Scan]:
    """Resimulate the plans' scans of ``keys`` as target-sensor scans into ``out`` (as ``lidpm-data resample``
    does) and read them back."""
    from lidpm_data.sensors import get_sensor
    from lidpm_data.sensors.resample import ResampleConfig
    from pipelines.resampling import resample_to_kitti

    want = {(s, f"{i:06d}") for s, i in keys}
    for plan in plans:
        plan.scans = [r for r in plan.scans if (plan.sequence, r.scan_id) in want]
    plans = [p for p in plans if p.scans]
    config = ResampleConfig(mount_offset=MOUNT if any(MOUNT) else None)
    resample_to_kitti(source, plans, out, get_sensor(TARGET_SENSOR), config, overwrite=True,
                      workers=workers)
    return read_tree(out, keys)


def completion_run(store: Path, keys: Keys, workers: int, completer: str) -> str:
    """The bundled completer's (:func:`completer_id`) completions of the training scans (with the bundled
    refinement and the confidence rule, as ``complete`` defaults to), stored as a run with their fused scenes and
    scenes; the run's name."""
    from lidpm_data.store import open_store
    from pipelines.complete import run_completion

    st = open_store(store)
    run = completion_run_name(completer)
    if run in st.run_names() and set(keys) <= set(st.run_keys(run)):
        return run
    model = completer.split("-")[0]
    cfg = completion_config(model)
    t0 = time.perf_counter()
    seqs = sorted({s for s, _ in keys})
    run_completion(store, cfg, run_name=run, sequences=seqs, scans={i for _, i in keys},
                   scheduler="processes" if workers > 1 else "synchronous", workers=workers)
    log(f"completed {len(keys)} scans ({model}) in {time.perf_counter() - t0:.0f} s")
    return run


def training_sets(work: Path, mode: Mode, world_seed: int, names: list[str], workers: int,
                  completer: str = "onepass") -> dict[str, Path]:
    """Every training set (cached as ``work/sets/NAME.npz``) and the test set; {name: path}. ``completer``: the
    completion sets' (:func:`completer_id`)."""
    from lidpm_data.formats import kitti
    from lidpm_data.sensors import get_sensor
    from lidpm_data.synth import load_truth
    from pipelines.build import build
    from pipelines.resampling import plan_inputs

    sets = work / "sets"
    sets.mkdir(parents=True, exist_ok=True)
    paths = {n: sets / f"{set_file(n, completer)}.npz" for n in [*names, "test"]}
    train_root = world(work / "world_train", mode.train_seqs, mode.world_scans, world_seed)
    keys = [(s, i) for s in mode.train_seqs for i in range(0, mode.world_scans, mode.train_every)]
    sensor = get_sensor(TARGET_SENSOR)
    t0 = time.perf_counter()
    if not paths["test"].is_file():  # the test streets: only their meshes and poses are used
        test_root = world(work / "world_test", mode.test_seqs, mode.world_scans, world_seed, n_azimuth=64)
        scans = []
        for s in mode.test_seqs:
            truth = load_truth(test_root / "sequences" / s)
            for i in range(0, mode.world_scans, mode.test_every):
                pts, lab = target_scan(truth, i, sensor, world_seed)
                scans.append(segnet.Scan(pts[:, :3], learning(lab)))
        save_set(paths["test"], scans)
    if "source" in names and not paths["source"].is_file():
        scans = []
        for s, i in keys:
            pts, lab = kitti.open_sequence(train_root, s).read(i)
            scans.append(segnet.Scan(pts[:, :3], learning(lab)))
        save_set(paths["source"], scans)
    if "target" in names and not paths["target"].is_file():
        scans = []
        for s, i in keys:
            pts, lab = target_scan(load_truth(train_root / "sequences" / s), i, sensor, world_seed)
            scans.append(segnet.Scan(pts[:, :3], learning(lab)))
        save_set(paths["target"], scans)
    if "raw" in names and not paths["raw"].is_file():
        save_set(paths["raw"], resampled(train_root, plan_inputs(train_root), keys,
                                         work / f"tree_{set_file('raw', completer)}", workers))
    store = work / "store.zarr"
    if {"fused", "scene", "scene-comp"} & set(names) and not (store / ".built").is_file():
        b0 = time.perf_counter()
        build(train_root, store, scheduler="threads")
        (store / ".built").write_text("")
        log(f"built the training store in {time.perf_counter() - b0:.0f} s")
    if "scene" in names and not paths["scene"].is_file():
        save_set(paths["scene"], resampled(store, plan_inputs(store, stage="scene"), keys,
                                           work / f"tree_{set_file('scene', completer)}", workers))
    for name, source in (("fused", "fused"), ("scene-comp", "scene")):
        if name in names and not paths[name].is_file():
            run = completion_run(store, keys, workers, completer)
            plans = plan_inputs(store, stage=f"run:{run}", source=source)
            save_set(paths[name], resampled(store, plans, keys, work / f"tree_{set_file(name, completer)}", workers))
    log(f"training sets ready ({len(keys)} scans each) in {time.perf_counter() - t0:.0f} s")
    return paths


# ----------------------------------------------------------------------------- training runs
def in_source_fov(xyz: np.ndarray) -> np.ndarray:
    """The points (target frame) whose elevation from the source sensor's origin (``-MOUNT`` in that frame) lies
    inside the source sensor's field of view (its top and bottom beam plus half their outer gap, where
    :meth:`~lidpm_data.sensors.Sensor.nearest_row` finds a row): the part of a target scan the source sensor could
    have seen."""
    from lidpm_data.sensors import get_sensor

    p = np.asarray(xyz, np.float64)[:, :3] + np.asarray(MOUNT)
    return get_sensor(SOURCE_SENSOR).nearest_row(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))) >= 0


def score(net, test: list[segnet.Scan]) -> dict:
    """mIoU and per-class IoU on the whole test scans and on their points inside the source's field of view."""
    out = {}
    preds = [segnet.predict(net, t.xyz) for t in test]
    for tag, masks in (("", None), ("_fov", [in_source_fov(t.xyz) for t in test])):
        conf = segnet.count_confusion(test, preds, net.cfg.n_classes, net.cfg.max_range, masks)
        iou = {str(k): v for k, v in segnet.iou_per_class(conf).items()}
        out |= {f"miou{tag}": float(np.mean(list(iou.values()))), f"iou{tag}": iou, f"confusion{tag}": conf.tolist()}
    return out


def run_job(args: tuple) -> dict:
    """Train on one set with one seed, score on the test set; cached as JSON with the weights beside it (a cached
    run from before the field-of-view score gets it from its weights)."""
    import torch

    name, seed, set_path, test_path, cfg_json, out = args
    out = Path(out)
    torch.set_num_threads(1)
    cfg = segnet.SegNetConfig.model_validate_json(cfg_json)
    if out.is_file():
        res = json.loads(out.read_text())
        if "miou_fov" in res:
            return res
        res |= score(load_net(out.with_suffix(".pt"), cfg), load_set(Path(test_path)))
    else:
        net, info = segnet.train(load_set(Path(set_path)), cfg, seed)
        res = {"set": name, "seed": seed, **score(net, load_set(Path(test_path))),
               "train_seconds": info["seconds"], "final_loss": float(np.mean(info["losses"][-20:]))}
        torch.save(net.state_dict(), out.with_suffix(".pt"))
        log(f"{name:10s} seed {seed}: mIoU {100 * res['miou']:.1f}, in the source's field of view "
            f"{100 * res['miou_fov']:.1f} (train {info['seconds']:.0f} s, loss {res['final_loss']:.3f})")
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(res))
    os.replace(tmp, out)
    return res


def train_all(work: Path, paths: dict[str, Path], names: list[str], seeds: int, cfg: segnet.SegNetConfig,
              workers: int, completer: str = "onepass") -> list[dict]:
    runs = work / f"runs_{cfg_tag(cfg)}"
    runs.mkdir(parents=True, exist_ok=True)
    (runs / "segnet.json").write_text(cfg.model_dump_json(indent=1))
    jobs = [(n, s, str(paths[n]), str(paths["test"]), cfg.model_dump_json(),
             str(runs / f"{set_file(n, completer)}_s{s}.json")) for s in range(seeds) for n in names]
    if workers <= 1:
        return [run_job(j) for j in jobs]
    from pipelines.workers import process_pool

    # the largest sets first (a training's cost grows with its points), so that the last job to start is a short one
    order = sorted(range(len(jobs)), key=lambda k: -paths[jobs[k][0]].stat().st_size)
    with process_pool(workers) as pool:
        done = dict(zip(order, pool.map(run_job, [jobs[k] for k in order]), strict=True))
    return [done[k] for k in range(len(jobs))]


def cfg_tag(cfg: segnet.SegNetConfig) -> str:
    return short_digest(cfg.model_dump_json(), 8)


# ----------------------------------------------------------------------------- label-free statistics
def nearest_rows(xyz: np.ndarray, beams) -> np.ndarray:
    """Row (0 = top) of the target ring whose ray passes nearest to each point (:class:`lidpm_data.drive.rings.Beams`
    cones: a laser's height included)."""
    rho = np.hypot(xyz[:, 0], xyz[:, 1]).astype(np.float64)
    z = xyz[:, 2].astype(np.float64)
    k = beams.n_beams
    count = beams.rows_above(rho, z)
    up, dn = np.clip(count - 1, 0, k - 1), np.clip(count, 0, k - 1)
    zu = rho * beams.tan_e[up] + beams.height[up]
    zd = rho * beams.tan_e[dn] + beams.height[dn]
    return np.where(np.abs(z - zu) <= np.abs(z - zd), up, dn)


RANGE_EDGES = np.arange(0.0, 50.0 + 1e-9, 1.0)


def neighbour_counts(xyz: np.ndarray, voxel: float = 0.2) -> np.ndarray:
    """Occupied 26-neighbours (0..26) of every occupied ``voxel`` cell."""
    keys = np.unique(np.floor(xyz / voxel).astype(np.int64), axis=0)
    packed = (keys[:, 0] + (1 << 20)) * (1 << 42) + (keys[:, 1] + (1 << 20)) * (1 << 21) + (keys[:, 2] + (1 << 20))
    order = np.sort(packed)
    n = np.zeros(len(keys), np.int64)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                if dx == dy == dz == 0:
                    continue
                q = packed + dx * (1 << 42) + dy * (1 << 21) + dz
                pos = np.minimum(np.searchsorted(order, q), len(order) - 1)
                n += order[pos] == q
    return n


def frechet(a: np.ndarray, b: np.ndarray) -> float:
    """Frechet distance between Gaussians fitted to the rows of ``a`` and ``b``."""
    from scipy.linalg import sqrtm

    ma, mb = a.mean(0), b.mean(0)
    eye = 1e-6 * np.eye(a.shape[1])  # dead (ReLU) channels leave the covariances singular
    ca, cb = np.cov(a, rowvar=False) + eye, np.cov(b, rowvar=False) + eye
    root = sqrtm(ca @ cb)
    return float(((ma - mb) ** 2).sum() + np.trace(ca + cb - 2 * np.real(root)))


def voxel_features(net, xyz: np.ndarray) -> np.ndarray:
    """The network's last per-voxel features (the head's input) of one scan within its range."""
    import torch

    pts = torch.as_tensor(xyz[segnet.in_range(xyz, net.cfg.max_range), :3].astype(np.float32))
    feats = {}
    hook = net.head.register_forward_hook(lambda m, i, o: feats.setdefault("x", i[0].detach()))
    with torch.no_grad():
        x, _ = segnet.voxelize([pts], net.cfg.voxel_size, features=[segnet.point_features(pts)])
        net(x)
    hook.remove()
    return feats["x"].numpy()


def labelfree(clouds: list[np.ndarray], truth: list[np.ndarray], beams: list, net, max_range: float = 50.0,
              feature_rows: int = 4000, seed: int = 0) -> dict[str, float]:
    """Label-free distances of ``clouds`` to ``truth`` (the same poses, pairwise): per-ring point-count error
    (mean over rings with >= 50 true points of |count / true - 1|, per scan, averaged), the Jensen-Shannon
    divergence of the pooled range histograms (1 m bins) and of the occupied-neighbour histograms (0.2 m
    voxels), the points ratio, and the Frechet distance of ``net``'s per-voxel features (a random
    ``feature_rows`` voxels per scan)."""
    from scipy.spatial.distance import jensenshannon

    rng = np.random.default_rng(seed)
    ring_err, n_ratio = [], []
    rh = [np.zeros(len(RANGE_EDGES) - 1), np.zeros(len(RANGE_EDGES) - 1)]
    nh = [np.zeros(27), np.zeros(27)]
    fa, fb = [], []
    for c, t, b in zip(clouds, truth, beams, strict=True):
        c = c[segnet.in_range(c, max_range), :3]
        t = t[segnet.in_range(t, max_range), :3]
        tc = np.bincount(nearest_rows(t, b), minlength=b.n_beams)
        cc = np.bincount(nearest_rows(c, b), minlength=b.n_beams)
        ok = tc >= 50
        ring_err.append(float(np.abs(cc[ok] / tc[ok] - 1).mean()))
        n_ratio.append(len(c) / len(t))
        for h, p in zip(rh, (c, t), strict=True):
            h += np.histogram(np.linalg.norm(p, axis=1), RANGE_EDGES)[0]
        for h, p in zip(nh, (c, t), strict=True):
            h += np.bincount(neighbour_counts(p), minlength=27)
        if net is not None:
            for f, p in zip((fa, fb), (c, t), strict=True):
                v = voxel_features(net, p)
                f.append(v[rng.choice(len(v), min(feature_rows, len(v)), replace=False)])
    out = {"ring_err": float(np.mean(ring_err)), "points_ratio": float(np.mean(n_ratio)),
           "range_jsd": float(jensenshannon(rh[0], rh[1])), "neigh_jsd": float(jensenshannon(nh[0], nh[1]))}
    if net is not None:
        out["feature_fd"] = frechet(np.concatenate(fa), np.concatenate(fb))
    return out


PROXIES = ("ring_err", "range_jsd", "neigh_jsd", "feature_fd")


def load_net(path: Path, cfg: segnet.SegNetConfig):
    import torch

    net = segnet.SegNet(cfg)
    net.load_state_dict(torch.load(path, weights_only=True))
    return net.eval()


def synthetic_proxy(paths: dict[str, Path], names: list[str], net) -> dict[str, dict[str, float]]:
    from lidpm_data.drive.rings import Beams
    from lidpm_data.sensors import get_sensor

    target = [s.xyz for s in load_set(paths["target"])]
    beams = [Beams.of_sensor(get_sensor(TARGET_SENSOR))] * len(target)
    return {n: labelfree([s.xyz for s in load_set(paths[n])], target, beams, net) for n in names if n != "target"}


def realdrive_proxy(work: Path, net, frames: list[int]) -> dict[str, dict[str, float]] | None:
    """The proxies on the real drive: even rings = the dataset (built with KISS-ICP poses), odd rings = the
    truth and the target sensor (their own cones); sources as in ``fidelity_realdrive.py``."""
    import glob

    from fidelity_realdrive import DRIVE, split_drive

    from lidpm_data.drive.rings import recover_rings
    from lidpm_data.sensors.resample import ResampleConfig, resample
    from lidpm_data.store import open_store
    from pipelines.build import build
    from pipelines.scenes import StoreScenes, scene_ranks

    files = sorted(glob.glob(str(DRIVE / "*.pcd")))
    if not files:
        log(f"no real drive in {DRIVE}: label-free proxy on real data skipped")
        return None
    work.mkdir(parents=True, exist_ok=True)
    folder, odd = split_drive(files, work)
    store = work / "store.zarr"
    if not (store / ".built").is_file():
        t0 = time.perf_counter()
        build(folder, store, poses="kiss-icp", until="map", scheduler="threads")
        (store / ".built").write_text("")
        log(f"built the real drive's store in {time.perf_counter() - t0:.0f} s")
    st = open_store(store)
    scenes = StoreScenes(st)
    clouds: dict[str, list[np.ndarray]] = {"source": [], "raw": [], "scene": []}
    truth, beams = [], []
    for i in frames:
        rings = recover_rings(odd[i])
        sensor = rings.beams.as_sensor("odd rings")
        even = st.read_raw("00", i)[0][:, :3]
        sc = scenes.scene("00", i, same_origin=True)
        clouds["source"].append(even)
        clouds["raw"].append(resample(even, sensor, ResampleConfig()).xyz)
        clouds["scene"].append(resample(sc.xyz, sensor, ResampleConfig(), secondary=scene_ranks(sc)).xyz)
        truth.append(odd[i])
        beams.append(rings.beams)
    return {n: labelfree(c, truth, beams, net) for n, c in clouds.items()}


def spearman(a: list[float], b: list[float]) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


# ----------------------------------------------------------------------------- report
def summarize(runs: list[dict], names: list[str]) -> dict:
    """mean, std, per seed and per class of the mIoU, for the whole test scans and (``*_fov``) for their points
    inside the source sensor's field of view."""
    from lidpm_data.formats.labels import label_table

    table = label_table()
    names_of = {int(c): table["labels"][str(raw)]["name"] for c, raw in table["learning_inv"].items()}
    out = {}
    for tag in ("", "_fov"):
        part = {"miou": {}, "miou_std": {}, "per_class": {}, "seeds": {}}
        for n in names:
            sel = [r for r in runs if r["set"] == n]
            m = [100 * r[f"miou{tag}"] for r in sel]
            part["miou"][n] = float(np.mean(m))
            part["miou_std"][n] = float(np.std(m))
            part["seeds"][n] = m
            classes = sorted({int(k) for r in sel for k in r[f"iou{tag}"]})
            part["per_class"][n] = {names_of.get(c, str(c)): float(np.mean([100 * r[f"iou{tag}"].get(str(c), 0.0)
                                                                              for r in sel])) for c in classes}
        out |= {f"{k}{tag}": v for k, v in part.items()}
    return out


def fov_share(test_path: Path, max_range: float) -> float:
    """The fraction of the test scans' labelled points within ``max_range`` that lie outside the source's field
    of view."""
    test = load_set(test_path)
    keep = [segnet.in_range(t.xyz, max_range) & (t.labels != segnet.IGNORE) for t in test]
    inside = sum(int((k & in_source_fov(t.xyz)).sum()) for k, t in zip(keep, test, strict=True))
    return 1.0 - inside / sum(int(k.sum()) for k in keep)


def print_report(summary: dict, names: list[str], proxy: dict | None, real: dict | None,
                 outside: float | None = None) -> list[str]:
    lines = ["| training set | mIoU (mean ± std) | per seed | in the source's field of view | per seed |",
             "|---|---|---|---|---|"]
    for n in names:
        seeds, seeds_fov = (", ".join(f"{v:.1f}" for v in summary[k][n]) for k in ("seeds", "seeds_fov"))
        lines.append(f"| {n} | {summary['miou'][n]:.1f} ± {summary['miou_std'][n]:.1f} | {seeds} | "
                     f"{summary['miou_fov'][n]:.1f} ± {summary['miou_std_fov'][n]:.1f} | {seeds_fov} |")
    if outside is not None:
        lines.append(f"({100 * outside:.1f} % of the test scans' labelled points in range lie above or below the "
                     f"{SOURCE_SENSOR}'s field of view.)")
    for tag, title in (("", "class"), ("_fov", "class, in the source's field of view")):
        per = summary[f"per_class{tag}"]
        lines += ["", f"| {title} | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
        for c in per[names[0]]:
            lines.append(f"| {c} | " + " | ".join(f"{per[n].get(c, float('nan')):.1f}" for n in names) + " |")
    if proxy:
        keys = [k for k in PROXIES if k in next(iter(proxy.values()))]
        lines += ["", "| training set vs target (same poses) | " + " | ".join(keys) + " | points ratio | mIoU |",
                  "|---|" + "---|" * (len(keys) + 2)]
        for n, v in proxy.items():
            lines.append(f"| {n} | " + " | ".join(f"{v[k]:.4f}" for k in keys)
                         + f" | {v['points_ratio']:.2f} | {summary['miou'][n]:.1f} |")
        sets = list(proxy)
        lines.append("")
        for k in keys if len(sets) >= 3 else []:  # a rank correlation of two sets says nothing
            rho = spearman([proxy[n][k] for n in sets], [summary["miou"][n] for n in sets])
            lines.append(f"Spearman(proxy {k}, mIoU) over {len(sets)} sets: {rho:+.2f} (-1 = the proxy ranks "
                         f"the sets exactly as mIoU does)")
    if real:
        keys = [k for k in PROXIES if k in next(iter(real.values()))]
        lines += ["", "| real drive: source vs odd-ring truth | " + " | ".join(keys) + " | points ratio |",
                  "|---|" + "---|" * (len(keys) + 1)]
        for n, v in real.items():
            lines.append(f"| {n} | " + " | ".join(f"{v[k]:.4f}" for k in keys) + f" | {v['points_ratio']:.2f} |")
    return lines


def spread(a: list[float], b: list[float]) -> str:
    """The standard error of the difference of two sets' mean mIoU over their training seeds (per-seed mIoU
    ``a`` and ``b``; sample standard deviations), as text; empty with fewer than two seeds."""
    sa, sb = np.asarray(a, float), np.asarray(b, float)
    if min(len(sa), len(sb)) < 2:
        return ""
    se = float(np.sqrt(sa.var(ddof=1) / len(sa) + sb.var(ddof=1) / len(sb)))
    return f", standard error {se:.1f} over the seeds"


def criteria(summary: dict) -> list[str]:
    """The issue's criteria on the whole test scans, then the same comparisons on their points inside the source
    sensor's field of view (what resimulation can change: no source set holds what the source never looked at)."""
    out = []
    for tag, where in (("", ""), ("_fov", " [in the source's field of view]")):
        m, seeds = summary[f"miou{tag}"], summary[f"seeds{tag}"]
        if "target" in m and "source" in m:
            out.append(f"{'PASS' if m['target'] > m['source'] else 'FAIL'} target {m['target']:.1f} > source "
                       f"{m['source']:.1f} (the sensor gap is real on this world){where}")
        if {"scene", "raw"} <= set(m):
            se = spread(seeds["scene"], seeds["raw"])
            out.append(f"{'PASS' if m['scene'] >= m['raw'] + 2 else 'FAIL'} scene {m['scene']:.1f} >= raw "
                       f"{m['raw']:.1f} + 2 (difference {m['scene'] - m['raw']:+.1f}{se}){where}")
        if {"scene", "target"} <= set(m):
            out.append(f"{'PASS' if m['scene'] >= 0.85 * m['target'] else 'FAIL'} scene {m['scene']:.1f} >= 85 % "
                       f"of target {m['target']:.1f} ({100 * m['scene'] / m['target']:.0f} %){where}")
        ranked = sorted((n for n in ("raw", "scene", "target") if n in m), key=lambda n: -m[n])
        out.append(f"ranking of raw, scene, target: {' > '.join(ranked)}{where}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="one training street of 40 scans (20 training scans), the "
                                                         "full mode's test set, 600 steps of two scans, one seed")
    ap.add_argument("--world-seed", type=int, default=7, help="seed of the synthetic worlds (no bundled model was "
                                                               "trained on 7)")
    ap.add_argument("--sets", default=None, help=f"comma list of {', '.join(SETS)} (default: all; --quick: "
                                                  f"{','.join(QUICK_SETS)}, no completions)")
    ap.add_argument("--seeds", type=int, default=None, help="training seeds (default 3, --quick 1)")
    ap.add_argument("--steps", type=int, default=None, help="optimizer steps per training (default 600)")
    ap.add_argument("--workers", type=int, default=1, help="processes (trainings, completions, resampling)")
    ap.add_argument("--real-frames", default="2,5,8,11,14,17", help="real-drive frames of the label-free proxy "
                                                                   "('' = skip the real drive)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/lidpm_down"), help="cache of everything")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--model", choices=("onepass", "diffusion"), default=None,
                    help="the completer of the fused and scene-comp sets (default: complete --resample's on a store)")
    ap.add_argument("--direction", choices=sorted(DIRECTIONS), default="64to32",
                    help="64to32: HDL-64E drive -> HDL-32E sets (default); 32to64: HDL-32E drive -> HDL-64E sets "
                         "(the real-drive proxy, a 64-beam drive, is skipped)")
    ap.add_argument("--mount-offset", default=None, metavar="X,Y,Z",
                    help="the target sensor's origin in the source sensor's frame (m; default: the same mount)")
    args = ap.parse_args()
    global MOUNT
    if args.mount_offset is not None:
        MOUNT = parse_mount(args.mount_offset)
        os.environ[MOUNT_ENV] = ",".join(repr(v) for v in MOUNT)  # the training processes read it at import
        args.real_frames = ""  # the real drive's odd rings share the even rings' origin
    if args.model is None:
        from pipelines.complete import RESAMPLE_DEFAULT_MODEL

        args.model = RESAMPLE_DEFAULT_MODEL
    global SOURCE_SENSOR, TARGET_SENSOR
    os.environ[DIRECTION_ENV] = args.direction  # the training processes read it at import
    SOURCE_SENSOR, TARGET_SENSOR = DIRECTIONS[args.direction]
    if args.direction != "64to32":
        args.real_frames = ""
    t_start = time.perf_counter()
    mode_name = "quick" if args.quick else "full"
    mode = MODES[mode_name]
    names = [n for n in (args.sets or ",".join(QUICK_SETS if args.quick else SETS)).split(",") if n]
    bad = [n for n in names if n not in SETS]
    if bad:
        print(f"bench_downstream.py: --sets: unknown training sets {', '.join(bad)}; valid: {', '.join(SETS)}",
              file=sys.stderr)
        raise SystemExit(2)
    seeds = args.seeds or mode.seeds
    cfg = segnet.SegNetConfig(steps=args.steps or mode.steps, batch=mode.batch)
    work = mode_dir(args.work, mode_name, mode, args.world_seed, args.direction)
    log(f"{SOURCE_SENSOR} -> {TARGET_SENSOR}, {mode_name} mode, world seed {args.world_seed}, "
        f"sets {', '.join(names)}, {seeds} seed(s), completions by {completer_id(args.model)}, target mount {MOUNT}, "
        f"{cfg.steps} steps; work {work}")
    completer = completer_id(args.model)
    paths = training_sets(work, mode, args.world_seed, names, args.workers, completer)
    t_data = time.perf_counter() - t_start
    runs = train_all(work, paths, names, seeds, cfg, args.workers, completer)
    t_train = time.perf_counter() - t_start - t_data
    summary = summarize(runs, names)
    net = None
    if "source" in names:
        net = load_net(work / f"runs_{cfg_tag(cfg)}" / "source_s0.pt", cfg)
    proxy = synthetic_proxy(paths, names, net) if "target" in names else None
    frames = [int(v) for v in args.real_frames.split(",") if v.strip()]
    real = realdrive_proxy(args.work / "realdrive", net, frames) if frames else None
    seconds = time.perf_counter() - t_start
    lines = print_report(summary, names, proxy, real, fov_share(paths["test"], cfg.max_range))
    lines += ["", *criteria(summary),
              f"time: {seconds:.0f} s in all (data {t_data:.0f} s, training and tests {t_train:.0f} s, proxies "
              f"{seconds - t_data - t_train:.0f} s), load average {os.getloadavg()[0]:.1f}"]
    print("\n" + "\n".join(lines))
    if args.json:
        doc = {**summary, "runs": [{k: v for k, v in r.items() if not k.startswith("confusion")} for r in runs],
               "labelfree": proxy, "realdrive": real, "mode": mode_name, "world_seed": args.world_seed,
               "direction": args.direction, "completion_model": args.model, "completer": completer,
               "mount_offset": list(MOUNT),
               "source_sensor": SOURCE_SENSOR, "target_sensor": TARGET_SENSOR,
               "segnet": cfg.model_dump(), "mode_settings": mode.__dict__, "seconds": seconds,
               "seconds_data": t_data, "seconds_training": t_train, "report": lines}
        args.json.write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
