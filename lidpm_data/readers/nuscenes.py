"""nuScenes v1.0 (``v1.0-mini`` / ``v1.0-trainval`` / ``v1.0-test``): every scene a drive of LIDAR_TOP sweeps.

The tables are the published schema's JSON files (``docs/schema_nuscenes.md`` of the nuScenes devkit), read
with the standard library (the devkit pins numpy<2 and is not a dependency):

- ``scene`` -> its first ``sample``; the LIDAR_TOP ``sample_data`` keyframe of that sample starts the scene's
  chain of sweeps, followed by ``sample_data.next`` (keyframes at 2 Hz and the sweeps between them, 20 Hz) until
  ``next`` is empty or names a record of another scene. A LIDAR_TOP record is one whose ``calibrated_sensor``
  points at the ``sensor`` with channel ``LIDAR_TOP``. A ``next`` that is not in the table is a broken chain: a
  :class:`DataError` naming ``sample_data.json`` and the token.
- **Poses**: ``ego_pose`` (ego -> global, at the sweep's timestamp) times ``calibrated_sensor`` (sensor -> ego),
  each a translation in metres and a quaternion **w, x, y, z**; the store's world is the scene's first sweep
  (:func:`~.base.relative_to_first`: global coordinates are hundreds of metres to kilometres, float32 maps hold
  millimetres there no more).
- **Stamps**: ``sample_data.timestamp`` (Unix microseconds) in seconds; the timestamp of a LIDAR_TOP sweep is the
  end of its turn.
- **Time source** ``compensated``: nuScenes answered on its forum that the sweeps are ego-motion compensated
  (per packet of the turn, inside the sensor driver, from odometry and IMU); they are never deskewed again.
- **Points** ``samples/LIDAR_TOP/*.pcd.bin`` (keyframes) and ``sweeps/LIDAR_TOP/*.pcd.bin`` (sweeps), as
  ``sample_data.filename`` names them: float32 x 5 per point (x, y, z in the sensor frame, intensity 0-255 as
  stored, ring 0-31), so ring ids come from the file.
- **Labels** (where ``lidarseg.json`` exists): ``lidarseg/v1.0-*/<token>_lidarseg.bin``, one uint8 class index
  per point, the index of ``category.json``'s ``index`` field, mapped by class *name* to SemanticKITTI ids
  (:data:`LIDARSEG_TO_SEMANTICKITTI`; noise and the ego vehicle -> 0, unlabelled). nuScenes-lidarseg annotates
  keyframes only. **A drive with lidarseg gives labels for every scan**: a sweep (or a keyframe without a
  lidarseg record) is all 0, unlabelled, exactly as a SemanticKITTI point without annotation — so the store's
  ``raw/labels`` holds a row for every scan, the trees written from it have a label file for every scan, and the
  ``labels`` map rule keeps only the labelled keyframes' points (``map_dynamic: visibility`` builds the map from
  every sweep). The labels say which classes *can* move (:data:`CAN_MOVE`), not what moved: the drive says
  ``labels_mark_motion=False`` and the default map drops movers by labels and visibility (``both``).

Sequence ids are the scenes' numbers (``scene-0061`` -> ``61``; names of another form: their order in
``scene.json``); ``scenes=["scene-0061", ...]`` selects by name. ``version`` picks the table folder (default: the
only ``v1.0-*`` folder of the dataroot).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field

import numpy as np

from ..errors import DataError
from ..formats import kitti
from ..names import normalize_sequence_id
from ..storage import as_path, file_size
from .base import Dataset, Drive, DriveInfo, Scan, pose_matrix, quaternion_matrix, relative_to_first

NAME = "nuscenes"
OPTIONS = ("scenes", "version")
CHANNEL = "LIDAR_TOP"
#: the tables every drive needs (``lidarseg`` and ``category`` only where there are labels; ``log`` only names)
TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor")
#: bytes per point of a ``.pcd.bin`` (float32 x, y, z, intensity, ring)
POINT_BYTES = 20

#: nuScenes-lidarseg's 32 classes (``category.json`` names; their ``index`` is the label value of the files) ->
#: SemanticKITTI semantic ids (``resources/semantic_kitti_labels.json``). Where SemanticKITTI has no such class
#: the nearest one: barriers are fences (SemanticKITTI's fence holds crash barriers), cones, debris, carts,
#: strollers, racks and animals other-object, ambulances trucks (a body apart from the cabin), construction
#: vehicles and trailers other-vehicle, police cars cars, people on personal mobility or in wheelchairs persons
#: (SemanticKITTI's bicyclist / motorcyclist are nuScenes' bicycle / motorcycle with their rider: the rider's
#: points are the vehicle's). Noise and the ego vehicle (points on the car itself) are unlabelled (0).
LIDARSEG_TO_SEMANTICKITTI: dict[str, int] = {
    "noise": 0,
    "animal": 99,  # other-object
    "human.pedestrian.adult": 30,  # person
    "human.pedestrian.child": 30,
    "human.pedestrian.construction_worker": 30,
    "human.pedestrian.personal_mobility": 30,
    "human.pedestrian.police_officer": 30,
    "human.pedestrian.stroller": 99,
    "human.pedestrian.wheelchair": 30,
    "movable_object.barrier": 51,  # fence
    "movable_object.debris": 99,
    "movable_object.pushable_pullable": 99,
    "movable_object.trafficcone": 99,
    "static_object.bicycle_rack": 99,
    "vehicle.bicycle": 11,  # bicycle
    "vehicle.bus.bendy": 13,  # bus
    "vehicle.bus.rigid": 13,
    "vehicle.car": 10,  # car
    "vehicle.construction": 20,  # other-vehicle
    "vehicle.emergency.ambulance": 18,  # truck
    "vehicle.emergency.police": 10,
    "vehicle.motorcycle": 15,  # motorcycle
    "vehicle.trailer": 20,
    "vehicle.truck": 18,
    "flat.driveable_surface": 40,  # road
    "flat.other": 49,  # other-ground
    "flat.sidewalk": 48,  # sidewalk
    "flat.terrain": 72,  # terrain
    "static.manmade": 50,  # building
    "static.other": 99,
    "static.vegetation": 70,  # vegetation
    "vehicle.ego": 0,
}
#: The lidarseg classes whose things can move (the label says what a point is, not whether it moved): people,
#: animals, vehicles, and what people push or pull. The ego vehicle moves with the sensor and is unlabelled.
CAN_MOVE: frozenset[str] = frozenset({
    "animal", "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility", "human.pedestrian.police_officer", "human.pedestrian.stroller",
    "human.pedestrian.wheelchair", "movable_object.pushable_pullable", "vehicle.bicycle", "vehicle.bus.bendy",
    "vehicle.bus.rigid", "vehicle.car", "vehicle.construction", "vehicle.emergency.ambulance",
    "vehicle.emergency.police", "vehicle.motorcycle", "vehicle.trailer", "vehicle.truck",
})


def can_move_ids() -> list[int]:
    """The SemanticKITTI ids that the classes of :data:`CAN_MOVE` map to."""
    return sorted({LIDARSEG_TO_SEMANTICKITTI[n] for n in CAN_MOVE} - {0})


# ----------------------------------------------------------------------------- layout
def table_folders(root) -> list:
    """The ``v1.0-*`` folders directly under a dataroot."""
    root = as_path(root)
    if not root.is_dir():
        return []
    return sorted((p for p in root.iterdir() if p.name.startswith("v1.0-") and p.is_dir()), key=lambda p: p.name)


def detect(root) -> bool:
    """A nuScenes dataroot (a folder holding ``v1.0-*/sample_data.json``) or one of its table folders."""
    root = as_path(root)
    if not root.is_dir():
        return False
    if root.name.startswith("v1.0-") and (root / "sample_data.json").is_file():
        return True
    return any((p / "sample_data.json").is_file() for p in table_folders(root))


def locate(root, version: str | None = None) -> tuple:
    """(dataroot, table folder) of ``root``: a dataroot, or a table folder itself (its parent the dataroot)."""
    root = as_path(root)
    if root.name.startswith("v1.0-") and (root / "sample_data.json").is_file():
        if version is not None and version != root.name:
            raise DataError(root, f"is the {root.name} table folder, not {version}")
        return root.parent, root
    found = table_folders(root)
    if version is not None:
        tables = root / version
        if not tables.is_dir():
            raise DataError(tables, f"no such table folder (found: {', '.join(p.name for p in found) or 'none'})")
        return root, tables
    if not found:
        raise DataError(root, "no nuScenes table folder here (expected v1.0-mini/, v1.0-trainval/ or v1.0-test/ "
                              "holding scene.json, sample.json, sample_data.json, ...)")
    if len(found) > 1:
        raise DataError(root, f"several table folders ({', '.join(p.name for p in found)}): pick one with "
                              "version=NAME")
    return root, found[0]


def load_table(tables, name: str, required: bool = True) -> list[dict] | None:
    """The records of ``NAME.json`` in the table folder (None when it is absent and not ``required``)."""
    path = tables / f"{name}.json"
    if not path.is_file():
        if required:
            raise DataError(path, f"missing: a nuScenes table folder holds {', '.join(t + '.json' for t in TABLES)}")
        return None
    try:
        records = json.loads(path.read_bytes())
    except (ValueError, UnicodeDecodeError) as exc:
        raise DataError(path, f"not a JSON table: {str(exc).splitlines()[0][:120]}") from None
    if not isinstance(records, list) or not all(isinstance(r, dict) for r in records):
        raise DataError(path, "not a nuScenes table (expected a JSON list of records)")
    return records


def by_token(records: list[dict], path) -> dict[str, dict]:
    out = {}
    for r in records:
        tok = r.get("token")
        if not isinstance(tok, str):
            raise DataError(path, f"a record without a token: {str(r)[:80]}")
        out[tok] = r
    return out


def _get(record: dict, key: str, path, what: str):
    try:
        return record[key]
    except KeyError:
        raise DataError(path, f"{what} {record.get('token')}: no {key!r} field") from None


def _lookup(table: dict, token, path, what: str) -> dict:
    rec = table.get(token)
    if rec is None:
        raise DataError(path, f"no record {token!r} ({what})")
    return rec


def _pose(record: dict, path) -> np.ndarray:
    """The 4 x 4 pose of an ``ego_pose`` / ``calibrated_sensor`` record (translation, quaternion w, x, y, z)."""
    t = _get(record, "translation", path, "record")
    q = _get(record, "rotation", path, "record")
    try:
        t = np.asarray(t, np.float64).reshape(3)
        q = np.asarray(q, np.float64).reshape(4)
    except (TypeError, ValueError):
        raise DataError(path, f"record {record.get('token')}: translation [3] and rotation [4] (w, x, y, z) "
                              "expected") from None
    if not (np.isfinite(t).all() and np.isfinite(q).all()):
        raise DataError(path, f"record {record.get('token')}: non-finite translation or rotation")
    try:
        return pose_matrix(quaternion_matrix(*q), t)
    except DataError as exc:
        raise DataError(path, f"record {record.get('token')}: {exc.problem}") from None


def label_lut(categories: list[dict], path) -> tuple[np.ndarray, list[str]]:
    """uint32 (256,) lidarseg class index -> SemanticKITTI id, from ``category.json``; and the names with no
    SemanticKITTI class (read as 0)."""
    lut = np.zeros(256, np.uint32)
    unmapped = []
    for c in categories:
        if "index" not in c:
            continue
        idx, name = c["index"], str(c.get("name"))
        if not isinstance(idx, int) or not 0 <= idx < 256:
            raise DataError(path, f"category {name}: index {idx!r} is not a uint8 class index")
        if name not in LIDARSEG_TO_SEMANTICKITTI:
            unmapped.append(name)
        lut[idx] = LIDARSEG_TO_SEMANTICKITTI.get(name, 0)
    if not any("index" in c for c in categories):
        raise DataError(path, "no category has an 'index' field: the lidarseg class indices are unknown")
    return lut, unmapped


# ----------------------------------------------------------------------------- drives
@dataclass
class NuScenesDrive(Drive):
    """One scene's LIDAR_TOP sweeps; ``lidarseg[i]``: scan ``i``'s label file, or None (a sweep: all 0)."""

    tokens: list = field(default_factory=list)  # the sample_data token of every scan (messages)
    lidarseg: list | None = None  # None: the drive has no labels
    lut: np.ndarray | None = None

    def read(self, i: int) -> Scan:
        from ..formats.pointio import read_cloud

        path = self.sources[i]
        try:
            cloud = read_cloud(path)
        except DataError as exc:
            if exc.problem == "file does not exist":
                raise DataError(path, f"missing ({CHANNEL} sample_data {self.tokens[i]} of {self.info.name})") \
                    from None
            raise
        labels = None
        if self.lidarseg is not None:
            labels = np.zeros(len(cloud), np.uint32)
            if self.lidarseg[i] is not None:
                labels = self._labels(self.lidarseg[i], len(cloud))
        return Scan(cloud.xyz, cloud.intensity, cloud.ring, None, labels)

    def _labels(self, path, n: int) -> np.ndarray:
        if not path.is_file():
            raise DataError(path, f"missing (listed in lidarseg.json for {self.info.name})")
        raw = np.frombuffer(path.read_bytes(), np.uint8)
        if len(raw) != n:
            raise DataError(path, f"{len(raw)} lidarseg labels for the {n} points of the sweep")
        return self.lut[raw]

    def point_bound(self) -> int:
        bound = 1
        for i, path in enumerate(self.sources):
            try:
                bound = max(bound, file_size(path) // POINT_BYTES)
            except (FileNotFoundError, DataError):
                raise DataError(path, f"missing ({CHANNEL} sample_data {self.tokens[i]} of {self.info.name})") \
                    from None
        return bound


def scene_ids(scenes: list[dict], path) -> list[str]:
    """Sequence ids of the scenes: their numbers (``scene-0061`` -> ``61``) when every name has a distinct one,
    else their order in ``scene.json``."""
    names = [str(_get(s, "name", path, "scene")) for s in scenes]
    nums = [m.group(1) if (m := re.fullmatch(r"scene-(\d+)", n)) else None for n in names]
    if all(nums) and len({int(n) for n in nums}) == len(nums):
        return [normalize_sequence_id(n) for n in nums]
    return [normalize_sequence_id(k) for k in range(len(names))]


def open_dataset(root, sequences: list[str] | None = None, scenes: list[str] | None = None,
                 version: str | None = None) -> Dataset:
    dataroot, tables = locate(root, version)
    t = {name: load_table(tables, name) for name in TABLES}
    paths = {name: tables / f"{name}.json" for name in TABLES}
    scene_recs = t["scene"]
    ids = scene_ids(scene_recs, paths["scene"])
    names = [str(s["name"]) for s in scene_recs]
    if scenes:
        unknown = [s for s in scenes if s not in names]
        if unknown:
            shown = ", ".join(names[:8]) + (", ..." if len(names) > 8 else "")
            raise DataError(paths["scene"], f"no scene {', '.join(unknown)} (scenes: {shown or 'none'})")
    picked = [k for k, n in enumerate(names) if not scenes or n in scenes]
    wanted = kitti.select_sequences([ids[k] for k in picked], sequences, tables)
    picked = [k for k in picked if ids[k] in wanted]

    sensors = by_token(t["sensor"], paths["sensor"])
    calib = by_token(t["calibrated_sensor"], paths["calibrated_sensor"])
    lidar_cs = {tok for tok, c in calib.items() if sensors.get(c.get("sensor_token"), {}).get("channel") == CHANNEL}
    sample_data = by_token(t["sample_data"], paths["sample_data"])
    ego = by_token(t["ego_pose"], paths["ego_pose"])
    samples = by_token(t["sample"], paths["sample"])
    scene_samples: dict = {}  # scene token -> its sample tokens
    for tok, smp in samples.items():
        scene_samples.setdefault(smp.get("scene_token"), set()).add(tok)
    keyframe_of = {}  # sample token -> its LIDAR_TOP keyframe
    for tok, sd in sample_data.items():
        if sd.get("calibrated_sensor_token") in lidar_cs and sd.get("is_key_frame"):
            keyframe_of[sd.get("sample_token")] = tok
    labels = _lidarseg(tables, dataroot)
    log_names = {r.get("token"): r for r in (load_table(tables, "log", required=False) or [])}

    drives = {}
    for k in picked:
        scene, seq = scene_recs[k], ids[k]
        drives[seq] = _drive(scene, seq, dataroot, paths, samples, scene_samples.get(scene.get("token"), set()),
                             sample_data, keyframe_of, lidar_cs, ego, calib, labels,
                             log_names.get(scene.get("log_token")))
    return Dataset(NAME, dataroot, drives)


def _lidarseg(tables, dataroot) -> tuple | None:
    """(sample_data token -> label file, class lut, unmapped names) from ``lidarseg.json`` + ``category.json``, or
    None without lidarseg."""
    recs = load_table(tables, "lidarseg", required=False)
    if recs is None:
        return None
    cat_path = tables / "category.json"
    if not cat_path.is_file():
        raise DataError(cat_path, "missing: lidarseg.json needs it for the class of each label index")
    lut, unmapped = label_lut(load_table(tables, "category"), cat_path)
    path = tables / "lidarseg.json"
    files = {}
    for r in recs:
        files[_get(r, "sample_data_token", path, "lidarseg")] = dataroot / str(_get(r, "filename", path, "lidarseg"))
    return files, lut, unmapped


def _drive(scene, seq, dataroot, paths, samples, in_scene, sample_data, keyframe_of, lidar_cs, ego, calib, labels,
           log) -> NuScenesDrive:
    name = str(scene["name"])
    sd_path = paths["sample_data"]
    first = _get(scene, "first_sample_token", paths["scene"], "scene")
    _lookup(samples, first, paths["sample"], f"first sample of {name}")
    token = keyframe_of.get(first)
    if token is None:
        raise DataError(sd_path, f"no {CHANNEL} keyframe for sample {first} (the first sample of {name})")
    chain, seen = [], set()
    while True:
        sd = sample_data[token]
        chain.append(sd)
        seen.add(token)
        nxt = sd.get("next", "")
        if not nxt:
            break
        if nxt not in sample_data:
            raise DataError(sd_path, f"broken {CHANNEL} chain of {name}: sample_data {token} names next {nxt}, "
                                     "which is not in the table")
        if nxt in seen:
            raise DataError(sd_path, f"broken {CHANNEL} chain of {name}: sample_data {token} names next {nxt}, "
                                     "which came before it")
        rec = sample_data[nxt]
        if rec.get("calibrated_sensor_token") not in lidar_cs:
            raise DataError(sd_path, f"broken {CHANNEL} chain of {name}: sample_data {token} names next {nxt}, "
                                     f"a record of another sensor")
        if rec.get("sample_token") not in in_scene:
            break  # the sweeps of the next scene of the same log
        token = nxt

    poses, stamps, sources, tokens = [], [], [], []
    for sd in chain:
        tok = sd["token"]
        e = _lookup(ego, _get(sd, "ego_pose_token", sd_path, "sample_data"), paths["ego_pose"],
                    f"ego_pose of sample_data {tok}")
        c = _lookup(calib, _get(sd, "calibrated_sensor_token", sd_path, "sample_data"), paths["calibrated_sensor"],
                    f"calibrated_sensor of sample_data {tok}")
        poses.append(_pose(e, paths["ego_pose"]) @ _pose(c, paths["calibrated_sensor"]))
        ts = _get(sd, "timestamp", sd_path, "sample_data")
        if not isinstance(ts, (int, float)) or (stamps and ts / 1e6 <= stamps[-1]):
            raise DataError(sd_path, f"sample_data {tok}: timestamp {ts!r} is not after the sweep before it "
                                     f"(the {CHANNEL} chain of {name} must run forward in time)")
        stamps.append(ts / 1e6)
        sources.append(dataroot / str(_get(sd, "filename", sd_path, "sample_data")))
        tokens.append(tok)

    keyframes = [k for k, sd in enumerate(chain) if sd.get("is_key_frame")]
    notes = [f"{len(chain)} {CHANNEL} sweeps from the first sample's keyframe on: {len(keyframes)} keyframes, "
             f"{len(chain) - len(keyframes)} sweeps between them",
             "sweeps ego-motion compensated by the sensor's driver (nuScenes); each pose at its sweep's timestamp "
             "(the end of the turn)"]
    if log is not None and log.get("location"):
        notes.append(f"log {log.get('logfile', '?')} ({log['location']})")
    lidarseg, lut, label_source = None, None, "none (no lidarseg.json)"
    if labels is not None:
        files, lut, unmapped = labels
        lidarseg = [files.get(tok) for tok in tokens]
        labelled = sum(p is not None for p in lidarseg)
        if labelled:
            label_source = "dataset (nuScenes-lidarseg keyframes -> SemanticKITTI ids; sweeps 0)"
            missing = len(keyframes) - sum(lidarseg[k] is not None for k in keyframes)
            without = f", {missing} keyframe{'s' if missing != 1 else ''} without lidarseg" if missing else ""
            notes.append(f"lidarseg labels on {labelled} of {len(chain)} scans; the others (sweeps{without}) are "
                         "unlabelled (0)")
            notes.append(f"the labels say what can move, not what moved: {len(CAN_MOVE)} lidarseg classes (vehicles, "
                         f"people, animals, pushed things) -> SemanticKITTI {', '.join(map(str, can_move_ids()))}")
            if unmapped:
                notes.append(f"lidarseg classes without a SemanticKITTI class (read as 0): {', '.join(unmapped)}")
        else:
            lidarseg, lut = None, None
            label_source = "none (no lidarseg record for this scene)"
    info = DriveInfo(reader=NAME, name=name,
                     pose_source=f"dataset (ego_pose · calibrated_sensor, {CHANNEL}, relative to the first sweep)",
                     time_source="compensated", ring_source="file (pcd.bin ring column)", label_source=label_source,
                     labels_mark_motion=False, sensor=f"{CHANNEL} (nuscenes-top)", notes=tuple(notes))
    return NuScenesDrive(sequence=seq, scan_ids=[f"{k:06d}" for k in range(len(chain))], info=info,
                         path=paths["scene"].parent,
                         pose_array=relative_to_first(np.stack(poses)), stamps=np.asarray(stamps, np.float64),
                         sources=sources, tokens=tokens, lidarseg=lidarseg, lut=lut)
