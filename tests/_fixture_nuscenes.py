"""A nuScenes v1.0 tree of the synthetic world (the published schema, ``docs/schema_nuscenes.md`` of the devkit).

Each scene is a run of the world's scans as LIDAR_TOP ``sample_data``: every ``keyframe_every``-th scan a keyframe
(a ``sample``, with a CAM_FRONT keyframe beside it), the scans between them sweeps, timestamps 0.1 s apart; a
sweep before the first keyframe (the chain a real scene starts with, which the reader skips); ``ego_pose`` ·
``calibrated_sensor`` is the world's lidar pose under a global offset, the sensor mounted yawed, tilted and raised
on the car (so the product is really exercised); the ``.pcd.bin`` ring column holds the rings recovered from the
synthetic scan's point order (ring 0 = the lowest beam, as Velodyne numbers them); ``lidarseg`` labels on the
keyframes (the world's SemanticKITTI labels as nuScenes classes, :data:`SEMANTICKITTI_TO_LIDARSEG`).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
from _readertools import kitti_scans

#: nuScenes-lidarseg's class index (``category.json`` of v1.0) of every class name
LIDARSEG_INDEX = {
    "noise": 0, "animal": 1, "human.pedestrian.adult": 2, "human.pedestrian.child": 3,
    "human.pedestrian.construction_worker": 4, "human.pedestrian.personal_mobility": 5,
    "human.pedestrian.police_officer": 6, "human.pedestrian.stroller": 7, "human.pedestrian.wheelchair": 8,
    "movable_object.barrier": 9, "movable_object.debris": 10, "movable_object.pushable_pullable": 11,
    "movable_object.trafficcone": 12, "static_object.bicycle_rack": 13, "vehicle.bicycle": 14,
    "vehicle.bus.bendy": 15, "vehicle.bus.rigid": 16, "vehicle.car": 17, "vehicle.construction": 18,
    "vehicle.emergency.ambulance": 19, "vehicle.emergency.police": 20, "vehicle.motorcycle": 21,
    "vehicle.trailer": 22, "vehicle.truck": 23, "flat.driveable_surface": 24, "flat.other": 25,
    "flat.sidewalk": 26, "flat.terrain": 27, "static.manmade": 28, "static.other": 29, "static.vegetation": 30,
    "vehicle.ego": 31,
}
#: the world's SemanticKITTI ids as nuScenes-lidarseg classes (what an annotator of the synthetic street would say)
SEMANTICKITTI_TO_LIDARSEG = {
    0: "noise", 1: "noise", 10: "vehicle.car", 11: "vehicle.bicycle", 13: "vehicle.bus.rigid",
    15: "vehicle.motorcycle", 16: "vehicle.trailer", 18: "vehicle.truck", 20: "vehicle.construction",
    30: "human.pedestrian.adult", 31: "vehicle.bicycle", 32: "vehicle.motorcycle", 40: "flat.driveable_surface",
    44: "flat.driveable_surface", 48: "flat.sidewalk", 49: "flat.other", 50: "static.manmade", 51: "static.manmade",
    52: "static.other", 60: "flat.driveable_surface", 70: "static.vegetation", 71: "static.vegetation",
    72: "flat.terrain", 80: "static.manmade", 81: "static.manmade", 99: "static.other", 252: "vehicle.car",
    253: "vehicle.bicycle", 254: "human.pedestrian.adult", 255: "vehicle.motorcycle", 256: "vehicle.trailer",
    257: "vehicle.bus.rigid", 258: "vehicle.truck", 259: "vehicle.construction",
}
LOG = "n015-2018-07-24-11-22-45+0800"
T0 = 1532402927647951  # microseconds: the first keyframe of the first scene


def token(*parts) -> str:
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def rotation(yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def pose(rot: np.ndarray, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot, t
    return m


#: the sensor on the car (sensor -> ego): nuScenes' LIDAR_TOP is yawed by -90 degrees and 1.84 m up; tilted a little
MOUNT = pose(rotation(np.radians(-90.0), np.radians(0.4), np.radians(-0.3)), [0.943713, 0.0, 1.84023])
#: the synthetic world in the map's global frame
GLOBAL = pose(rotation(np.radians(63.0)), [411.3, 1180.7, 0.0])


def quaternion(rot: np.ndarray) -> list[float]:
    """w, x, y, z of a rotation matrix (Shepperd's method), w >= 0."""
    m = np.asarray(rot, np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        k = int(np.argmax(np.diag(m)))
        i, j = (k + 1) % 3, (k + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[k, k] - m[i, i] - m[j, j])
        q = [0.0] * 4
        q[0] = (m[j, i] - m[i, j]) / s
        q[1 + k] = 0.25 * s
        q[1 + i] = (m[i, k] + m[k, i]) / s
        q[1 + j] = (m[j, k] + m[k, j]) / s
    q = np.asarray(q) / np.linalg.norm(q)
    return [float(v) for v in (q if q[0] >= 0 else -q)]


def ring_column(xyz: np.ndarray) -> np.ndarray:
    """Velodyne ring ids (0 = the lowest beam) of a synthetic scan, from its point order."""
    from lidpm_data.drive.rings import recover_rings

    rings = recover_rings(xyz)
    assert (rings.row >= 0).all() and rings.beams.source == "point order"
    return (rings.beams.n_beams - 1 - rings.row).astype(np.float32)


def write_pcd_bin(path: Path, xyz: np.ndarray, intensity: np.ndarray, ring: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.column_stack([xyz, intensity, ring]).astype(np.float32).tofile(path)


def lidarseg_indices(labels: np.ndarray) -> np.ndarray:
    sem = labels & 0xFFFF
    return np.array([LIDARSEG_INDEX[SEMANTICKITTI_TO_LIDARSEG[int(s)]] for s in sem], np.uint8) if len(sem) else \
        np.zeros(0, np.uint8)


def write_nuscenes(out: Path, world: Path, scenes: dict[str, list[int] | None] | None = None,
                   keyframe_every: int = 2, lidarseg: bool = True, unlabelled_keyframes: tuple[int, ...] = (),
                   version: str = "v1.0-mini") -> Path:
    """``world`` (a SemanticKITTI root, sequence 00) as a nuScenes dataroot under ``out``. ``scenes``: scene name ->
    the world's scan indices it holds (None: all; default one scene, scene-0061, of every scan); keyframes every
    ``keyframe_every`` scans of a scene (its first scan one); lidarseg on every keyframe but those at the scene
    positions ``unlabelled_keyframes``. Returns the dataroot."""
    pts, labels, poses = kitti_scans(world)
    scenes = scenes or {"scene-0061": None}
    tables: dict[str, list] = {k: [] for k in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor",
                                               "sensor", "log", "category", "lidarseg", "attribute", "instance",
                                               "sample_annotation", "visibility", "map")}
    tables["log"].append({"token": token("log"), "logfile": LOG, "vehicle": "n015", "date_captured": "2018-07-24",
                          "location": "singapore-onenorth"})
    for channel, modality, mount in (("LIDAR_TOP", "lidar", MOUNT),
                                     ("CAM_FRONT", "camera", pose(rotation(np.radians(-90), 0, np.radians(-90)),
                                                                  [1.7, 0.0, 1.5]))):
        tables["sensor"].append({"token": token("sensor", channel), "channel": channel, "modality": modality})
        tables["calibrated_sensor"].append({
            "token": token("cs", channel), "sensor_token": token("sensor", channel),
            "translation": [float(v) for v in mount[:3, 3]], "rotation": quaternion(mount[:3, :3]),
            "camera_intrinsic": [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]]
            if modality == "camera" else []})
    tables["category"] = [{"token": token("category", n), "name": n, "description": n, "index": i}
                          for n, i in LIDARSEG_INDEX.items()]
    to_ego = np.linalg.inv(MOUNT)
    clock = T0
    for s_no, (name, picked) in enumerate(scenes.items()):
        idx = list(range(len(pts))) if picked is None else list(picked)
        keys = [k for k in range(len(idx)) if k % keyframe_every == 0]
        sample_tokens = [token(name, "sample", k) for k in keys]
        lidar = [token(name, "lidar", k) for k in range(len(idx))]
        lead = token(name, "lidar", "lead")  # a sweep before the first keyframe
        stamps = [clock + 100_000 * k for k in range(len(idx))]
        for n, k in enumerate(keys):
            tables["sample"].append({"token": sample_tokens[n], "timestamp": stamps[k], "scene_token": token(name),
                                     "prev": sample_tokens[n - 1] if n else "",
                                     "next": sample_tokens[n + 1] if n + 1 < len(keys) else ""})
            cam = token(name, "cam", k)
            tables["ego_pose"].append({"token": cam, "timestamp": stamps[k] + 9000,
                                       "rotation": [1.0, 0.0, 0.0, 0.0], "translation": [0.0, 0.0, 0.0]})
            tables["sample_data"].append({
                "token": cam, "sample_token": sample_tokens[n], "ego_pose_token": cam,
                "calibrated_sensor_token": token("cs", "CAM_FRONT"),
                "filename": f"samples/CAM_FRONT/{LOG}__CAM_FRONT__{stamps[k] + 9000}.jpg", "fileformat": "jpg",
                "width": 1600, "height": 900, "timestamp": stamps[k] + 9000, "is_key_frame": True,
                "prev": token(name, "cam", keys[n - 1]) if n else "",
                "next": token(name, "cam", keys[n + 1]) if n + 1 < len(keys) else ""})
        tables["scene"].append({"token": token(name), "name": name, "description": f"synthetic street {s_no}",
                                "log_token": token("log"), "nbr_samples": len(keys),
                                "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1]})
        for k, i in enumerate(idx):
            key = k in keys
            after = [n for n, kk in enumerate(keys) if kk >= k]
            sample = sample_tokens[after[0] if after else -1]  # a sweep points to the sample that follows it
            folder = "samples" if key else "sweeps"
            filename = f"{folder}/LIDAR_TOP/{LOG}__LIDAR_TOP__{stamps[k]}.pcd.bin"
            write_pcd_bin(out / filename, pts[i][:, :3], pts[i][:, 3], ring_column(pts[i][:, :3]))
            ego = GLOBAL @ poses[i] @ to_ego
            tables["ego_pose"].append({"token": lidar[k], "timestamp": stamps[k], "rotation": quaternion(ego[:3, :3]),
                                       "translation": [float(v) for v in ego[:3, 3]]})
            tables["sample_data"].append({
                "token": lidar[k], "sample_token": sample, "ego_pose_token": lidar[k],
                "calibrated_sensor_token": token("cs", "LIDAR_TOP"), "filename": filename, "fileformat": "pcd",
                "width": 0, "height": 0, "timestamp": stamps[k], "is_key_frame": key,
                "prev": lidar[k - 1] if k else lead, "next": lidar[k + 1] if k + 1 < len(idx) else ""})
            if key and lidarseg and keys.index(k) not in unlabelled_keyframes:
                seg = f"lidarseg/{version}/{lidar[k]}_lidarseg.bin"
                (out / seg).parent.mkdir(parents=True, exist_ok=True)
                lidarseg_indices(labels[i]).tofile(out / seg)
                tables["lidarseg"].append({"token": token(name, "seg", k), "filename": seg,
                                           "sample_data_token": lidar[k]})
        lead_file = f"sweeps/LIDAR_TOP/{LOG}__LIDAR_TOP__{stamps[0] - 50_000}.pcd.bin"
        write_pcd_bin(out / lead_file, pts[idx[0]][:200, :3] + 5.0, pts[idx[0]][:200, 3], np.zeros(200))
        ego = GLOBAL @ poses[idx[0]] @ to_ego
        tables["ego_pose"].append({"token": lead, "timestamp": stamps[0] - 50_000, "rotation": quaternion(ego[:3, :3]),
                                   "translation": [float(v) for v in ego[:3, 3]]})
        tables["sample_data"].append({
            "token": lead, "sample_token": sample_tokens[0], "ego_pose_token": lead,
            "calibrated_sensor_token": token("cs", "LIDAR_TOP"), "filename": lead_file, "fileformat": "pcd",
            "width": 0, "height": 0, "timestamp": stamps[0] - 50_000, "is_key_frame": False, "prev": "",
            "next": lidar[0]})
        clock = stamps[-1] + 60_000_000  # the next scene a minute later
    if not lidarseg:
        del tables["lidarseg"]
    folder = out / version
    folder.mkdir(parents=True, exist_ok=True)
    for name, records in tables.items():
        (folder / f"{name}.json").write_text(json.dumps(records, indent=0))
    return out


def load(root: Path, table: str, version: str = "v1.0-mini") -> list[dict]:
    return json.loads((root / version / f"{table}.json").read_text())


def save(root: Path, table: str, records: list[dict], version: str = "v1.0-mini") -> None:
    (root / version / f"{table}.json").write_text(json.dumps(records, indent=0))
