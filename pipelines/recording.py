"""Every rerun call of lidpm lives here (rerun-sdk is pinned to 0.41; its API changes between versions).

Conventions (style.md §8.3): application id ``lidpm``; ``world`` is right-handed z-up (KITTI velodyne);
entity paths follow the transform tree, ``world/ego`` carries the lidar pose and ``world/ego/lidar/...`` the
clouds in the lidar frame; maps are static; scans advance a ``scan`` timeline (sequences follow each
other on it, so several sequences fit in one recording).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

APP_ID = "lidpm"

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


class _Target:
    """``with _Target(path_or_stream) as rec``: opens and closes a recording for a path; an open stream (for one
    recording of several stages) is used as it is and left open."""

    def __init__(self, target):
        self.owned = isinstance(target, (str, Path))
        self.rec = open_recording(target) if self.owned else target

    def __enter__(self):
        return self.rec

    def __exit__(self, *exc) -> None:
        if self.owned:
            close_recording(self.rec)


def scan_offsets(store, sequences) -> dict[str, int]:
    """Start of each sequence on the ``scan`` timeline (sequences follow each other)."""
    offsets, k = {}, 0
    for seq in sorted(sequences):
        offsets[seq] = k
        k += store.n_scans(seq)
    return offsets


def _label_colours(labels: np.ndarray | None, n: int) -> np.ndarray | None:
    if labels is None:
        return None
    from lidpm_data.labels import colour_lut

    return colour_lut()[np.asarray(labels, dtype=np.uint32) & 0xFFFF]


def log_points(rec, entity: str, points: np.ndarray, labels: np.ndarray | None = None,
               colour: tuple[int, int, int] | None = None, radius: float = 0.03, static: bool = False) -> None:
    """A cloud coloured by SemanticKITTI label (RGB) or with one colour."""
    import rerun as rr

    pts = np.asarray(points, dtype=np.float32)[:, :3]
    colours = _label_colours(labels, len(pts))
    if colours is None and colour is not None:
        colours = [colour]  # one colour for the whole cloud
    rec.log(entity, rr.Points3D(pts, colors=colours, radii=radius), static=static)


def log_pose(rec, entity: str, pose: np.ndarray) -> None:
    """The lidar pose as the transform of ``entity`` relative to its parent (``world``)."""
    import rerun as rr

    pose = np.asarray(pose, dtype=np.float64)
    rec.log(entity, rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))


def log_trajectory(rec, entity: str, poses: np.ndarray) -> None:
    import rerun as rr

    rec.log(entity, rr.LineStrips3D([np.asarray(poses)[:, :3, 3]], colors=[(255, 200, 0)], radii=0.08),
            static=True)


def record_build(store, path: str | Path, keys: Iterable[tuple[str, int]] | None = None,
                 on_scan: Callable[[str, int], None] | None = None) -> dict[str, int]:
    """Record a built store: per sequence its map and trajectory (static), per scan on the ``scan``
    timeline the pose, the raw scan (label colours), the cropped input, the ground-truth crop, the samples and
    the ground disc. ``keys`` defaults to every sampled scan. Returns {entity kind: rows logged}."""
    keys = sorted(store.scan_keys("sample") if keys is None else keys)
    counts = dict.fromkeys(BUILD_ENTITIES, 0)
    with _Target(path) as rec:
        seen = scan_offsets(store, {s for s, _ in keys})
        for seq in seen:
            pts, labels = store.read_map(seq)
            log_points(rec, BUILD_ENTITIES["map"].format(seq=seq), pts, labels, radius=0.04, static=True)
            log_trajectory(rec, BUILD_ENTITIES["trajectory"].format(seq=seq), store.poses(seq))
            counts["map"] += 1
            counts["trajectory"] += 1
        for seq, i in keys:
            rec.set_time("scan", sequence=seen[seq] + int(i))
            log_pose(rec, BUILD_ENTITIES["ego"], store.pose(seq, i))
            raw, labels = store.read_raw(seq, i)
            log_points(rec, BUILD_ENTITIES["raw"], raw, labels, radius=0.03)
            log_points(rec, BUILD_ENTITIES["input"], store.read_input(seq, i), colour=(230, 230, 230), radius=0.03)
            log_points(rec, BUILD_ENTITIES["gt"], store.read_gt(seq, i), colour=(80, 160, 255), radius=0.03)
            samples = store.read_samples(seq, i)
            log_points(rec, BUILD_ENTITIES["sample_scan"], samples["scan"], colour=(255, 80, 80), radius=0.05)
            log_points(rec, BUILD_ENTITIES["sample_gt"], samples["gt"], colour=(80, 220, 120), radius=0.03)
            log_points(rec, BUILD_ENTITIES["disc"], samples["disc"], colour=(255, 170, 0), radius=0.05)
            for k in ("ego", "raw", "input", "gt", "sample_scan", "sample_gt", "disc"):
                counts[k] += 1
            if on_scan is not None:
                on_scan(seq, i)
    return counts


#: Entity paths written by :func:`record_completion` (in the lidar frame under ``world/ego/lidar``).
COMPLETE_ENTITIES = {
    "ego": "world/ego",
    "condition": "world/ego/lidar/completion/condition",
    "start": "world/ego/lidar/completion/start",
    "diffusion": "world/ego/lidar/completion/diffusion",
    "completed": "world/ego/lidar/completion/completed",
    "fused_observed": "world/ego/lidar/completion/fused/observed",
    "fused_added": "world/ego/lidar/completion/fused/added",
    "unrefined": "world/ego/lidar/completion/unrefined",
    "resampled": "world/ego/lidar/completion/resampled/{sensor}",
}


def record_completion(path: str | Path, inputs, completions, store=None,
                      resampled: dict[str, dict[str, np.ndarray]] | None = None,
                      fused: dict | None = None) -> dict[str, int]:
    """Record a completion run (``path``: an .rrd path or an open stream): per scan on the ``scan`` timeline
    the condition, the start cloud, the completed scene, the fused scene (``fused``: scan key -> (points,
    observed flags); observed and added points as two entities) and each resampled scan; every recorded
    diffusion step on the ``diffusion_step`` timeline. ``resampled`` maps sensor -> {scan name: points} in the
    order of ``completions``. Returns rows per kind."""
    import rerun as rr

    counts = dict.fromkeys(COMPLETE_ENTITIES, 0)
    by_key = {s.key: s for s in inputs}
    offsets = scan_offsets(store, {c.key[0] for c in completions}) if store is not None else {}
    with _Target(path) as rec:
        for k, c in enumerate(completions):
            s = by_key[c.key]
            tick = offsets[c.key[0]] + c.key[1] if store is not None else k  # a store scan keeps its build time
            rec.set_time("scan", sequence=tick)
            rec.log("world/ego/lidar/completion/name", rr.TextDocument(c.name))
            if store is not None:
                log_pose(rec, COMPLETE_ENTITIES["ego"], store.pose(*c.key))
                counts["ego"] += 1
            log_points(rec, COMPLETE_ENTITIES["condition"], s.cond, colour=(255, 80, 80), radius=0.05)
            log_points(rec, COMPLETE_ENTITIES["start"], s.start, colour=(160, 160, 160), radius=0.02)
            log_points(rec, COMPLETE_ENTITIES["completed"], c.points, colour=(80, 200, 255), radius=0.03)
            counts["condition"] += 1
            counts["start"] += 1
            counts["completed"] += 1
            if fused is not None and c.key in fused:
                xyz, observed = fused[c.key]
                log_points(rec, COMPLETE_ENTITIES["fused_observed"], xyz[observed], colour=(230, 230, 230),
                           radius=0.03)
                log_points(rec, COMPLETE_ENTITIES["fused_added"], xyz[~observed], colour=(80, 255, 120),
                           radius=0.03)
                counts["fused_observed"] += 1
                counts["fused_added"] += 1
            if getattr(c, "diffusion_points", None) is not None:  # refined: the diffusion output it started from
                log_points(rec, COMPLETE_ENTITIES["unrefined"], c.diffusion_points, colour=(200, 200, 255),
                           radius=0.03)
                counts["unrefined"] += 1
            for step, (t, x) in enumerate(zip(c.step_ts, c.steps, strict=True)):
                rec.set_time("diffusion_step", sequence=step)
                rec.log(COMPLETE_ENTITIES["diffusion"], rr.Points3D(x, radii=0.02, colors=[(200, 200, 255)]))
                rec.log("world/ego/lidar/completion/diffusion_t", rr.TextDocument(f"t = {t}"))
                counts["diffusion"] += 1
            rec.reset_time()
            rec.set_time("scan", sequence=tick)
            for sensor, clouds in (resampled or {}).items():
                names = list(clouds)
                if k < len(names):
                    log_points(rec, COMPLETE_ENTITIES["resampled"].format(sensor=sensor), clouds[names[k]],
                               colour=(255, 200, 0), radius=0.04)
                    counts["resampled"] += 1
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


def record_generation(path: str | Path, scenes, resampled: dict[str, dict[str, np.ndarray]] | None = None
                      ) -> dict[str, int]:
    """Record a generation run (``path``: an .rrd path or an open stream): per scene on the ``scene`` timeline
    (its index) the layout's start cloud (label colours), the diffusion output it refined (when refined), the
    generated scene and each resampled scan (``resampled``: sensor -> {scene name: points}); every recorded
    diffusion step on the ``diffusion_step`` timeline. Returns rows per kind."""
    import rerun as rr

    counts = dict.fromkeys(GENERATE_ENTITIES, 0)
    with _Target(path) as rec:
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
