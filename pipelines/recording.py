"""Every rerun call of lidpm lives here (rerun-sdk is pinned to 0.41; its API changes between versions).

Conventions (style.md §8.3): application id ``lidpm``; ``world`` is right-handed z-up (KITTI velodyne);
entity paths follow the transform tree, ``world/ego`` carries the lidar pose and ``world/ego/lidar/...`` the
clouds in the lidar frame; maps are static; scans advance a ``scan`` timeline (sequences follow each
other on it, so several sequences fit in one recording).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lidpm_data.errors import DataError

APP_ID = "lidpm"


#: Default of ``--rerun-steps``: every 4th recorded diffusion step and the last.
DEFAULT_STEP_EVERY = 4
#: Grid (m) the positions of a compact recording are rounded to (at most 3.9 mm off, under the lidar's noise).
#: Rerun stores positions as float32 only (a float16 array is cast); values on a 1/128 m grid have zero low
#: mantissa bits, which the recording's LZ4 compression packs to about 60 % of the exact values.
POSITION_STEP = 1 / 128
#: Most diffusion snapshots a completion keeps for a recording (DDPM's 300 steps: evenly spaced).
MAX_SNAPSHOTS = 20


@dataclass(frozen=True)
class Detail:
    """How much a recording keeps. The default (``compact``): every ``every``-th diffusion snapshot and the
    last, positions on the :data:`POSITION_STEP` grid, each cloud logged once (no copy of a cloud another
    entity already shows on the same tick: the fused scene's observed part is the raw scan, the ground-truth
    crop is part of the static map). ``full`` (``--rerun-steps all``): every snapshot, exact positions and
    every entity, as recordings were before."""

    every: int = DEFAULT_STEP_EVERY
    full: bool = False

    @classmethod
    def parse(cls, text: str | int | None) -> Detail:
        """``--rerun-steps``: ``all`` (the full recording), ``decimated`` (the default) or N (every N-th
        snapshot and the last, compact otherwise)."""
        if text is None or str(text).strip().lower() in ("", "decimated"):
            return cls()
        t = str(text).strip().lower()
        if t == "all":
            return cls(every=1, full=True)
        if t.isdigit() and int(t) >= 1:
            return cls(every=int(t))
        raise DataError(None, f"--rerun-steps {text!r}: use all, decimated or a step interval N >= 1")

    def snapshots(self, n_steps: int) -> set[int]:
        """Indices (0-based) of the sampler steps whose x_t a completion keeps: up to :data:`MAX_SNAPSHOTS`
        evenly spaced steps, then every ``every``-th of them and the last."""
        if n_steps <= 0:
            return set()
        picked = np.unique(np.linspace(0, n_steps - 1, min(MAX_SNAPSHOTS, n_steps)).round().astype(int)).tolist()
        return set(picked[::self.every]) | {picked[-1]}

    def positions(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) float32 positions as logged (rounded to the grid unless ``full``)."""
        pts = np.asarray(points, dtype=np.float32)[:, :3]
        if self.full:
            return pts
        return (np.round(pts / POSITION_STEP) * POSITION_STEP).astype(np.float32)


COMPACT = Detail()
FULL = Detail(every=1, full=True)


class Recording:
    """An .rrd recording (a path, opened on first use and closed by :meth:`close`, or an open stream, left
    open) with its :class:`Detail`; pass it as ``rerun=`` to :func:`pipelines.complete.run_completion` or to
    the ``record_*`` functions. It remembers which (entity, scan tick) it has logged, so one cloud is not
    logged twice on a tick."""

    def __init__(self, target, detail: Detail = COMPACT):
        self.detail = detail
        self.path = Path(target) if isinstance(target, (str, Path)) else None
        self._stream = None if self.path is not None else target
        self.logged: set[tuple[str, int]] = set()

    @property
    def stream(self):
        if self._stream is None:
            self._stream = open_recording(self.path)
        return self._stream

    def close(self) -> None:
        """Flush and close a recording this object opened (a stream it was given stays open)."""
        if self.path is not None and self._stream is not None:
            close_recording(self._stream)
            self._stream = None

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def detail_of(target, default: Detail = COMPACT) -> Detail:
    """The :class:`Detail` of a ``rerun=`` argument (a :class:`Recording`'s own, else ``default``)."""
    return target.detail if isinstance(target, Recording) else default


def open_recording(path: str | Path, app_id: str = APP_ID):
    """A recording stream saving to ``path`` (.rrd), with the static world frame already logged."""
    import rerun as rr

    rec = rr.RecordingStream(app_id)
    rec.save(str(path))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    return rec


def close_recording(rec) -> None:
    rec.flush()
    rec.disconnect()


@contextlib.contextmanager
def _target(target, default: Detail) -> Iterator[Recording]:
    """``with _target(rerun, default) as r``: a :class:`Recording` for a path (closed at the end), an open
    stream (left open) or a :class:`Recording` (used as it is)."""
    if isinstance(target, Recording):
        yield target
        return
    with Recording(target, default) as r:
        yield r


def scan_offsets(store, sequences) -> dict[str, int]:
    """Start of each sequence on the ``scan`` timeline (sequences follow each other)."""
    offsets, k = {}, 0
    for seq in sorted(sequences):
        offsets[seq] = k
        k += store.n_scans(seq)
    return offsets


def _label_colours(labels: np.ndarray | None) -> np.ndarray | None:
    if labels is None:
        return None
    from lidpm_data.formats.labels import colour_lut

    return colour_lut()[np.asarray(labels, dtype=np.uint32) & 0xFFFF]


def log_points(rec, entity: str, points: np.ndarray, labels: np.ndarray | None = None,
               colour: tuple[int, int, int] | None = None, radius: float = 0.03, static: bool = False,
               detail: Detail = FULL) -> None:
    """A cloud coloured by SemanticKITTI label (RGB) or with one colour (positions as ``detail`` logs them)."""
    import rerun as rr

    colours = _label_colours(labels)
    if colours is None and colour is not None:
        colours = [colour]  # one colour for the whole cloud
    rec.log(entity, rr.Points3D(detail.positions(points), colors=colours, radii=radius), static=static)


def log_pose(rec, entity: str, pose: np.ndarray) -> None:
    """The lidar pose as the transform of ``entity`` relative to its parent (``world``)."""
    import rerun as rr

    pose = np.asarray(pose, dtype=np.float64)
    rec.log(entity, rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))


def log_trajectory(rec, entity: str, poses: np.ndarray) -> None:
    import rerun as rr

    rec.log(entity, rr.LineStrips3D([np.asarray(poses)[:, :3, 3]], colors=[(255, 200, 0)], radii=0.08),
            static=True)


#: Entity paths written by :func:`record_build`.
BUILD_ENTITIES = {
    "map": "world/map/{seq}",
    "trajectory": "world/trajectory/{seq}",
    "ego": "world/ego",
    "raw": "world/ego/lidar/raw",
    "input": "world/ego/lidar/input",
    "gt": "world/ego/lidar/gt",
    "sample_scan": "world/ego/lidar/sample/scan",
    "sample_gt": "world/ego/lidar/sample/gt",
    "disc": "world/ego/lidar/sample/disc",
}
#: Entity paths written by :func:`record_completion` (in the lidar frame under ``world/ego/lidar``).
COMPLETE_ENTITIES = {
    "ego": "world/ego",
    "condition": "world/ego/lidar/completion/condition",
    "start": "world/ego/lidar/completion/start",
    "diffusion": "world/ego/lidar/completion/diffusion",
    "completed": "world/ego/lidar/completion/completed",
    "fused_observed": "world/ego/lidar/completion/fused/observed",
    "fused_added": "world/ego/lidar/completion/fused/added",
    "scene_observed": "world/ego/lidar/completion/scene/observed",
    "scene_map": "world/ego/lidar/completion/scene/map",
    "scene_completed": "world/ego/lidar/completion/scene/completed",
    "unrefined": "world/ego/lidar/completion/unrefined",
    "resampled": "world/ego/lidar/completion/resampled/{sensor}",
}
#: How each kind of cloud is drawn: (colour or None for label colours, radius in m).
STYLES: dict[str, tuple[tuple[int, int, int] | None, float]] = {
    "map": (None, 0.04), "raw": (None, 0.03), "input": ((230, 230, 230), 0.03), "gt": ((80, 160, 255), 0.03),
    "sample_scan": ((255, 80, 80), 0.05), "sample_gt": ((80, 220, 120), 0.03), "disc": ((255, 170, 0), 0.05),
    "condition": ((255, 80, 80), 0.05), "start": ((160, 160, 160), 0.02), "diffusion": ((200, 200, 255), 0.02),
    "completed": ((80, 200, 255), 0.03), "fused_observed": ((230, 230, 230), 0.03),
    "fused_added": ((80, 255, 120), 0.03), "scene_observed": ((230, 230, 230), 0.03),
    "scene_map": ((255, 140, 60), 0.03), "scene_completed": ((80, 255, 120), 0.03),
    "unrefined": ((200, 200, 255), 0.03), "resampled": ((255, 200, 0), 0.04),
}
#: What a compact recording leaves out: copies of clouds it already holds (the cropped input is part of the
#: raw scan, the ground-truth crop and its sample are parts of the static map).
COMPACT_SKIPS = {"input", "gt", "sample_gt"}


def _log_kind(r: Recording, kinds: dict[str, str], kind: str, points: np.ndarray, counts: dict[str, int],
              labels: np.ndarray | None = None, static: bool = False, tick: int | None = None, **fmt) -> None:
    """Log one cloud of ``kind`` (entity ``kinds[kind]`` formatted with ``fmt``, drawn as :data:`STYLES`
    says), count it, and note (entity, tick) as logged."""
    colour, radius = STYLES[kind]
    entity = kinds[kind].format(**fmt)
    log_points(r.stream, entity, points, labels, colour=colour, radius=radius, static=static, detail=r.detail)
    counts[kind] = counts.get(kind, 0) + 1
    if tick is not None:
        r.logged.add((entity, tick))


def record_build(store, path, keys: Iterable[tuple[str, int]] | None = None,
                 on_scan: Callable[[str, int], None] | None = None) -> dict[str, int]:
    """Record a built store (``path``: an .rrd path, an open stream or a :class:`Recording`; a path or a stream
    gets the full detail): per sequence its map and trajectory (static), per scan on the ``scan`` timeline
    the pose, the raw scan (label colours), the cropped input, the ground-truth crop, the samples and the
    ground disc (a compact :class:`Recording` leaves out :data:`COMPACT_SKIPS`). ``keys`` defaults to every
    sampled scan. Returns {entity kind: rows logged}."""
    keys = sorted(store.scan_keys("sample") if keys is None else keys)
    counts = dict.fromkeys(BUILD_ENTITIES, 0)
    with _target(path, FULL) as r:
        skip = set() if r.detail.full else COMPACT_SKIPS
        seen = scan_offsets(store, {s for s, _ in keys})
        for seq in seen:
            pts, labels = store.read_map(seq)
            _log_kind(r, BUILD_ENTITIES, "map", pts, counts, labels, static=True, seq=seq)
            log_trajectory(r.stream, BUILD_ENTITIES["trajectory"].format(seq=seq), store.poses(seq))
            counts["trajectory"] += 1
        for seq, i in keys:
            tick = seen[seq] + int(i)
            r.stream.set_time("scan", sequence=tick)
            log_pose(r.stream, BUILD_ENTITIES["ego"], store.pose(seq, i))
            counts["ego"] += 1
            raw, labels = store.read_raw(seq, i)
            _log_kind(r, BUILD_ENTITIES, "raw", raw, counts, labels, tick=tick)
            if "input" not in skip:
                _log_kind(r, BUILD_ENTITIES, "input", store.read_input(seq, i), counts, tick=tick)
            if "gt" not in skip:
                _log_kind(r, BUILD_ENTITIES, "gt", store.read_gt(seq, i), counts, tick=tick)
            samples = store.read_samples(seq, i)
            for kind, part in (("sample_scan", "scan"), ("sample_gt", "gt"), ("disc", "disc")):
                if kind not in skip:
                    _log_kind(r, BUILD_ENTITIES, kind, samples[part], counts, tick=tick)
            if on_scan is not None:
                on_scan(seq, i)
    return counts


def record_completion(path, inputs, completions, store=None,
                      resampled: dict[str, dict[str, np.ndarray]] | None = None,
                      fused: dict | None = None, scenes: dict | None = None) -> dict[str, int]:
    """Record a completion run (``path``: an .rrd path, an open stream or a :class:`Recording`; a path or a
    stream gets the compact detail): per scan on the ``scan`` timeline the condition, the start cloud, the
    completed scene, the unrefined diffusion output of a refined scan, the fused scene (``fused``: scan key
    -> (points, observed flags); observed and added points as two entities, the observed part left out of a
    compact recording that shows the raw scan on the same tick), the sequence scene (``scenes``: scan key ->
    (points, provenance: 0 the scan, 1 the drive's map, 2 completed); one entity per part; a compact recording
    leaves out the map part, a piece of the static map it holds, and the scan's part beside the raw scan) and
    each resampled scan; the diffusion snapshots a completion kept (:meth:`Detail.snapshots`) on the
    ``diffusion_step`` timeline. ``resampled``
    maps sensor -> {scan name: points} in the order of ``completions``. Returns rows per kind."""
    import rerun as rr

    counts = dict.fromkeys(COMPLETE_ENTITIES, 0)
    by_key = {s.key: s for s in inputs}
    offsets = scan_offsets(store, {c.key[0] for c in completions}) if store is not None else {}
    with _target(path, COMPACT) as r:
        rec = r.stream
        for k, c in enumerate(completions):
            s = by_key[c.key]
            tick = offsets[c.key[0]] + c.key[1] if store is not None else k  # a store scan keeps its build time
            rec.set_time("scan", sequence=tick)
            rec.log("world/ego/lidar/completion/name", rr.TextDocument(c.name))
            if store is not None:
                log_pose(rec, COMPLETE_ENTITIES["ego"], store.pose(*c.key))
                counts["ego"] += 1
            _log_kind(r, COMPLETE_ENTITIES, "condition", s.cond, counts, tick=tick)
            _log_kind(r, COMPLETE_ENTITIES, "start", s.start, counts, tick=tick)
            _log_kind(r, COMPLETE_ENTITIES, "completed", c.points, counts, tick=tick)
            if fused is not None and c.key in fused:
                xyz, observed = fused[c.key]
                if r.detail.full or (BUILD_ENTITIES["raw"], tick) not in r.logged:
                    _log_kind(r, COMPLETE_ENTITIES, "fused_observed", xyz[observed], counts, tick=tick)
                _log_kind(r, COMPLETE_ENTITIES, "fused_added", xyz[~observed], counts, tick=tick)
            if scenes is not None and c.key in scenes:
                xyz, source = scenes[c.key]
                for part, kind in enumerate(("scene_observed", "scene_map", "scene_completed")):
                    if not r.detail.full and (part == 1 or (part == 0 and (BUILD_ENTITIES["raw"], tick) in r.logged)):
                        continue  # compact: the map part is a piece of the static map, the scan's part the raw scan
                    _log_kind(r, COMPLETE_ENTITIES, kind, xyz[source == part], counts, tick=tick)
            if getattr(c, "diffusion_points", None) is not None:  # refined: the diffusion output it started from
                _log_kind(r, COMPLETE_ENTITIES, "unrefined", c.diffusion_points, counts, tick=tick)
            for step, (t, x) in enumerate(zip(c.step_ts, c.steps, strict=True)):
                rec.set_time("diffusion_step", sequence=step)
                _log_kind(r, COMPLETE_ENTITIES, "diffusion", x, counts)
                rec.log("world/ego/lidar/completion/diffusion_t", rr.TextDocument(f"t = {t}"))
            rec.reset_time()
            rec.set_time("scan", sequence=tick)
            for sensor, clouds in (resampled or {}).items():
                names = list(clouds)
                if k < len(names):
                    _log_kind(r, COMPLETE_ENTITIES, "resampled", clouds[names[k]], counts, tick=tick, sensor=sensor)
    return counts


#: Entity paths written during training (timeline ``train_step``).
TRAIN_ENTITIES = {
    "loss": "train/loss",
    "mse": "train/mse",
    "reg": "train/reg",
    "lr": "train/lr",
    "x_t": "train/sample/x_t",
    "x0_hat": "train/sample/x0_hat",
    "gt": "train/sample/gt",
    "scan": "train/sample/scan",
    "t": "train/sample/t",
    "refine_input": "train/refine/input",
    "refine_output": "train/refine/refined",
    "refine_target": "train/refine/target",
}


def log_train_step(rec, step: int, loss: float, mse: float, reg: float | None, lr: float) -> None:
    """Loss curves of one optimizer step on the ``train_step`` timeline."""
    import rerun as rr

    rec.set_time("train_step", sequence=step)
    rec.log(TRAIN_ENTITIES["loss"], rr.Scalars(loss))
    rec.log(TRAIN_ENTITIES["mse"], rr.Scalars(mse))
    if reg is not None:
        rec.log(TRAIN_ENTITIES["reg"], rr.Scalars(reg))
    rec.log(TRAIN_ENTITIES["lr"], rr.Scalars(lr))


def log_refine_preview(rec, step: int, preview: dict) -> None:
    """A refinement training sample: jittered input, the network's 6x output and the deduplicated target."""
    rec.set_time("train_step", sequence=step)
    log_points(rec, TRAIN_ENTITIES["refine_input"], preview["input"], colour=(160, 160, 160), radius=0.02)
    log_points(rec, TRAIN_ENTITIES["refine_output"], preview["refined"], colour=(80, 200, 255), radius=0.015)
    log_points(rec, TRAIN_ENTITIES["refine_target"], preview["target"], colour=(80, 255, 120), radius=0.02)


def log_train_preview(rec, step: int, preview: dict) -> None:
    """A training sample: noisy input x_t, the clean cloud implied by ε̂, the target and the condition."""
    import rerun as rr

    rec.set_time("train_step", sequence=step)
    log_points(rec, TRAIN_ENTITIES["x_t"], preview["x_t"], colour=(160, 160, 160), radius=0.02)
    log_points(rec, TRAIN_ENTITIES["x0_hat"], preview["x0_hat"], colour=(80, 200, 255), radius=0.03)
    log_points(rec, TRAIN_ENTITIES["gt"], preview["gt"], colour=(80, 255, 120), radius=0.02)
    log_points(rec, TRAIN_ENTITIES["scan"], preview["scan"], colour=(255, 80, 80), radius=0.05)
    rec.log(TRAIN_ENTITIES["t"], rr.TextDocument(f"t = {preview['t']}"))


#: Entity paths written by :func:`record_generation` (the sensor frame, under ``world/ego/lidar/generation``).
GENERATE_ENTITIES = {
    "name": "world/ego/lidar/generation/name",
    "start": "world/ego/lidar/generation/start",
    "diffusion": "world/ego/lidar/generation/diffusion",
    "diffusion_t": "world/ego/lidar/generation/diffusion_t",
    "unrefined": "world/ego/lidar/generation/unrefined",
    "scene": "world/ego/lidar/generation/scene",
    "resampled": "world/ego/lidar/generation/resampled/{sensor}",
}


def record_generation(path, scenes, resampled: dict[str, dict[str, np.ndarray]] | None = None
                      ) -> dict[str, int]:
    """Record a generation run (``path``: an .rrd path, an open stream or a :class:`Recording`; in full
    detail unless a :class:`Recording` says otherwise): per scene on the ``scene`` timeline
    (its index) the layout's start cloud (label colours), the diffusion output it refined (when refined), the
    generated scene and each resampled scan (``resampled``: sensor -> {scene name: points}); every recorded
    diffusion step on the ``diffusion_step`` timeline. Returns rows per kind."""
    import rerun as rr

    counts = dict.fromkeys(GENERATE_ENTITIES, 0)
    with _target(path, FULL) as r:
        rec = r.stream
        for s in scenes:
            rec.set_time("scene", sequence=s.index)
            rec.log(GENERATE_ENTITIES["name"], rr.TextDocument(f"scene {s.name} (seed {s.seed})"))
            log_points(rec, GENERATE_ENTITIES["start"], s.start, s.start_labels, radius=0.06)
            log_points(rec, GENERATE_ENTITIES["scene"], s.points, colour=(80, 200, 255), radius=0.03)
            counts["name"] += 1
            counts["start"] += 1
            counts["scene"] += 1
            if s.refined:
                log_points(rec, GENERATE_ENTITIES["unrefined"], s.diffusion, colour=(200, 200, 255), radius=0.03)
                counts["unrefined"] += 1
            for step, (t, x) in enumerate(zip(s.step_ts, s.steps, strict=True)):
                rec.set_time("diffusion_step", sequence=step)
                rec.log(GENERATE_ENTITIES["diffusion"], rr.Points3D(x, radii=0.02, colors=[(200, 200, 255)]))
                rec.log(GENERATE_ENTITIES["diffusion_t"], rr.TextDocument(f"t = {t}"))
                counts["diffusion"] += 1
                counts["diffusion_t"] += 1
            rec.reset_time()
            rec.set_time("scene", sequence=s.index)
            for sensor, clouds in (resampled or {}).items():
                if s.name in clouds:
                    log_points(rec, GENERATE_ENTITIES["resampled"].format(sensor=sensor), clouds[s.name],
                               colour=(255, 200, 0), radius=0.04)
                    counts["resampled"] += 1
    return counts
