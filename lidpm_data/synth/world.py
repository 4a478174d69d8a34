"""Generate synthetic SemanticKITTI sequences and read back their exact ground truth.

Per sequence ``out/sequences/SS/``: ``velodyne/``, ``labels/``, ``poses.txt`` (camera convention with
KITTI's ``Tr``), ``calib.txt`` and ``synth/``::

    synth/config.json        the SynthConfig, the sensor and the derived street parameters
    synth/mesh.ply           static world mesh, float64 vertices, world frame (= lidar frame of scan 0)
    synth/face_labels.npy    (F,) uint16 raw semantic id per face of mesh.ply
    synth/face_instances.npy (F,) uint16 instance id per face (parked cars; 0 elsewhere)
    synth/tracks.json        moving objects: label, instance, box (object frame), per-scan x, y, z, yaw
    synth/objects.npz        each track's mesh in its object frame (v<k>, t<k>, l<k>)

A sequence is written to a temporary folder and renamed into place, so a failed run leaves nothing.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..errors import DataError
from ..formats import kitti
from ..sensors import Sensor, get_sensor
from .config import SynthConfig
from .mesh import LabelledMesh, read_ply, write_ply
from .path import StreetPath, make_path
from .scanner import scan_mesh
from .street import build_street
from .traffic import Track, make_tracks

FORMAT_VERSION = 1
Progress = Callable[[str, int, int], None]  # (sequence, scans done, scans total)


def _seed(cfg: SynthConfig, seq: str, *more: int) -> np.random.Generator:
    return np.random.default_rng([cfg.seed, int(seq), *more])


def generate_world(out_dir: str | Path, cfg: SynthConfig, progress: Progress | None = None) -> Path:
    """Write every sequence of ``cfg`` under ``out_dir/sequences/``; returns ``out_dir``.

    An existing sequence folder is replaced only when it is itself synthetic (has ``synth/config.json``).
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise DataError(out_dir, "exists and is not a folder")
    sensor = get_sensor(cfg.sensor)
    for seq in cfg.sequences:
        target = out_dir / "sequences" / seq
        if target.exists() and not (target / "synth" / "config.json").is_file():
            raise DataError(target, "exists and is not a synthetic sequence; refusing to overwrite it")
    for seq in cfg.sequences:
        _generate_sequence(out_dir, cfg, seq, sensor, progress)
    return out_dir


def _generate_sequence(out_dir: Path, cfg: SynthConfig, seq: str, sensor: Sensor, progress: Progress | None) -> None:
    world_rng, traffic_rng = _seed(cfg, seq, 0), _seed(cfg, seq, 1)
    path_len = cfg.step_m * (cfg.n_scans - 1)
    path = make_path(path_len, cfg.turn_radius, cfg.turn_deg)
    z_road = -float(sensor.mount_height)
    street = build_street(path, -cfg.behind_m, path_len + cfg.ahead_m, z_road, world_rng)
    tracks = make_tracks(street, cfg.n_scans, cfg.step_m, traffic_rng, street.n_instances)
    poses = np.stack([path.pose(cfg.step_m * i) for i in range(cfg.n_scans)])

    tmp_root = out_dir / f".synth-{seq}-tmp{os.getpid()}"
    if tmp_root.exists():
        shutil.rmtree(tmp_root)
    seq_tmp = tmp_root / "sequences" / seq
    try:
        n_az = cfg.n_azimuth or sensor.n_azimuth
        for i in range(cfg.n_scans):
            mesh = LabelledMesh.concat([street.static] + [t.mesh_at(i) for t in tracks if t.present(i)])
            columns = None
            if cfg.sweep:  # column c is measured (c + 0.5) / W of a scan period after the sweep began
                frac = (np.arange(n_az) + 0.5) / n_az - 0.5
                columns = np.stack([path.pose(cfg.step_m * (i + f)) for f in frac])
            pts, lab = scan_mesh(mesh, sensor, poses[i], _seed(cfg, seq, 2, i), cfg.n_azimuth,
                                 cfg.range_noise, cfg.drop_prob, column_poses=columns)
            kitti.write_bin(seq_tmp / "velodyne" / f"{i:06d}.bin", pts)
            kitti.write_label(seq_tmp / "labels" / f"{i:06d}.label", lab)
            if progress is not None:
                progress(seq, i + 1, cfg.n_scans)
        kitti.write_sequence(tmp_root, seq, [], lidar_pose=poses, tr=kitti.KITTI_TR)
        _write_truth(seq_tmp / "synth", cfg, seq, sensor, path, street, tracks)
        target = out_dir / "sequences" / seq
        if target.exists():
            shutil.rmtree(target)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(seq_tmp, target)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)


def _write_truth(folder: Path, cfg, seq, sensor, path: StreetPath, street, tracks: list[Track]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    m = street.static
    write_ply(folder / "mesh.ply", m.vertices, m.triangles)
    np.save(folder / "face_labels.npy", m.labels)
    np.save(folder / "face_instances.npy", m.instances)
    arrays = {}
    for t in tracks:
        arrays[f"v{t.track}"] = t.mesh.vertices
        arrays[f"t{t.track}"] = t.mesh.triangles
        arrays[f"l{t.track}"] = t.mesh.labels
    np.savez_compressed(folder / "objects.npz", **arrays)
    doc = {"n_scans": cfg.n_scans, "tracks": [t.to_json() for t in tracks]}
    (folder / "tracks.json").write_text(json.dumps(doc))
    meta = {
        "format_version": FORMAT_VERSION,
        "sequence": seq,
        "config": cfg.model_dump(),
        "sensor": sensor.model_dump(),
        "street": {"s_lo": street.s_lo, "s_hi": street.s_hi, "z_road": street.z_road, "s_turn": path.s_turn,
                   "turn_radius": path.radius, "turn_rad": path.turn_rad},
        "frame": "world = lidar frame of scan 0; poses.txt holds Tr @ P_lidar @ inv(Tr)",
    }
    (folder / "config.json").write_text(json.dumps(meta, indent=2))


# ----------------------------------------------------------------------------- ground truth
class MovingBox(NamedTuple):
    label: int  # raw semantic id (252 moving-car, 254 moving-person)
    center: np.ndarray  # (3,) world frame
    half_extents: np.ndarray  # (3,) along the object's x (heading), y, z
    yaw: float  # heading about world z, radians


@dataclass
class SynthTruth:
    """Exact geometry of one synthetic sequence (world frame = lidar frame of scan 0)."""

    path: Path
    vertices: np.ndarray  # (V, 3) float64, static mesh
    triangles: np.ndarray  # (F, 3) int64
    face_labels: np.ndarray  # (F,) raw semantic ids
    face_instances: np.ndarray  # (F,)
    lidar_poses: np.ndarray  # (S, 4, 4)
    tracks: list[Track] = field(default_factory=list)
    meta: dict = field(default_factory=dict)

    @property
    def n_scans(self) -> int:
        return len(self.lidar_poses)

    @property
    def sensor(self) -> Sensor:
        return Sensor(**self.meta["sensor"])

    @property
    def config(self) -> SynthConfig:
        return SynthConfig(**self.meta["config"])

    def _check(self, i: int) -> int:
        if not 0 <= i < self.n_scans:
            raise IndexError(f"scan {i} outside 0..{self.n_scans - 1}")
        return int(i)

    def moving_boxes(self, scan_index: int) -> list[MovingBox]:
        """Boxes of the moving objects present at that scan's time, in the world frame."""
        i = self._check(scan_index)
        out = []
        for t in self.tracks:
            if t.present(i):
                centre, yaw = t.box_at(i)
                out.append(MovingBox(t.label, centre, t.half_extents.copy(), yaw))
        return out

    def moving_tracks(self, scan_index: int) -> list[Track]:
        """The tracks present at that scan (instance ids, meshes, full trajectories)."""
        i = self._check(scan_index)
        return [t for t in self.tracks if t.present(i)]

    def sample_static(self, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """``n`` points drawn uniformly by area on the static mesh: (n, 3) world xyz and raw semantic ids."""
        v, t = self.vertices, self.triangles
        a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
        area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        rng = np.random.default_rng(seed)
        face = rng.choice(len(t), size=int(n), p=area / area.sum())
        u = rng.random((int(n), 2))
        u = np.where(u.sum(axis=1, keepdims=True) > 1, 1 - u, u)
        xyz = a[face] + u[:, :1] * (b[face] - a[face]) + u[:, 1:] * (c[face] - a[face])
        return xyz, self.face_labels[face]

    def mesh_at(self, scan_index: int, with_instances: bool = False):
        """(vertices, triangles, face_labels[, face_instances]): the static mesh plus the moving objects
        placed where they are at that scan's time."""
        i = self._check(scan_index)
        static = LabelledMesh(self.vertices, self.triangles, self.face_labels, self.face_instances)
        m = LabelledMesh.concat([static] + [t.mesh_at(i) for t in self.tracks if t.present(i)])
        if with_instances:
            return m.vertices, m.triangles, m.labels, m.instances
        return m.vertices, m.triangles, m.labels


def load_truth(sequence_dir: str | Path) -> SynthTruth:
    """Ground truth of a synthetic sequence folder (``.../sequences/SS``)."""
    sequence_dir = Path(sequence_dir)
    folder = sequence_dir / "synth"
    needed = ["config.json", "mesh.ply", "face_labels.npy", "face_instances.npy", "tracks.json", "objects.npz"]
    missing = [n for n in needed if not (folder / n).is_file()]
    if missing:
        raise DataError(folder, f"not a synthetic sequence (missing {', '.join(missing)}); "
                                "create one with `lidpm-data synth OUT`")
    meta = json.loads((folder / "config.json").read_text())
    vertices, triangles = read_ply(folder / "mesh.ply")
    labels = np.load(folder / "face_labels.npy")
    instances = np.load(folder / "face_instances.npy")
    if len(labels) != len(triangles) or len(instances) != len(triangles):
        raise DataError(folder, f"{len(labels)} face labels for {len(triangles)} faces")
    seq = kitti.open_sequence(sequence_dir)
    if seq.poses is None:
        raise DataError(sequence_dir / "poses.txt", "missing")
    objs = np.load(folder / "objects.npz")
    tracks = []
    for rec in json.loads((folder / "tracks.json").read_text())["tracks"]:
        k = rec["track"]
        lab = objs[f"l{k}"]
        mesh = LabelledMesh(objs[f"v{k}"], objs[f"t{k}"], lab, np.full(len(lab), rec["instance"], np.uint16))
        tracks.append(Track(k, rec["label"], rec["instance"], rec["kind"], mesh,
                            np.asarray(rec["box_centre_local"]), np.asarray(rec["half_extents"]),
                            rec["first_scan"], np.asarray(rec["states_xyz_yaw"], dtype=np.float64).reshape(-1, 4)))
    return SynthTruth(sequence_dir, vertices, triangles, labels, instances, seq.poses, tracks, meta)
