"""Shared helpers of the build/store tests: a tiny labelled KITTI tree and a store comparison."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lidpm_data.formats import kitti

#: Small sample sizes so tests exercise FPS/tiling without 180K-point arrays.
SMALL = {"n_scan": 1500, "n_gt": 6000, "n_disc": 200}


def yaw_pose(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    p = np.eye(4)
    p[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    p[:3, 3] = [x, y, 0.0]
    return p


def tiny_world(root: Path, n_scans: int = 6, seq: str = "00", seed: int = 0, n_points: int = 4000) -> Path:
    """A labelled KITTI tree: ground (40), a building wall (50), a parked car (10), a moving car (252)
    driving through, a few unlabeled (0) and outlier (1) points; lidar poses 1 m apart with a slow turn."""
    rng = np.random.default_rng(seed)
    poses = np.stack([yaw_pose(1.0 * i, 0.1 * i * i, 0.03 * i) for i in range(n_scans)])
    g = np.c_[rng.uniform(-40, 45, (n_points, 2)), np.full(n_points, -1.73)]
    wall = np.c_[rng.uniform(-40, 45, n_points // 2), np.full(n_points // 2, 9.0), rng.uniform(-1.7, 4, n_points // 2)]
    car = np.c_[rng.uniform(10, 14, 300), rng.uniform(-6, -4.5, 300), rng.uniform(-1.7, -0.3, 300)]
    static = np.r_[g, wall, car].astype(np.float64)
    static_lab = np.r_[np.full(len(g), 40), np.full(len(wall), 50), np.full(len(car), 10)]
    scans, labels = [], []
    for i in range(n_scans):
        pick = rng.random(len(static)) < 0.6  # each scan sees a random part of the static world
        mov = np.c_[rng.uniform(-2, 2, 200) + 3.0 * i - 6, rng.uniform(2, 3.5, 200), rng.uniform(-1.7, -0.3, 200)]
        junk = rng.uniform(-20, 20, (40, 3))
        world = np.r_[static[pick], mov, junk]
        lab = np.r_[static_lab[pick], np.full(len(mov), 252), np.r_[np.zeros(20), np.ones(20)]].astype(np.uint32)
        lab |= rng.integers(0, 5, len(lab)).astype(np.uint32) << 16  # instance bits must be ignored
        inv = np.linalg.inv(poses[i])
        local = world @ inv[:3, :3].T + inv[:3, 3]
        near = np.c_[rng.uniform(-2, 2, (30, 2)), np.full(30, -1.0)]  # inside 3.5 m: dropped everywhere
        local = np.r_[local, near]
        lab = np.r_[lab, np.full(30, 40, np.uint32)]
        pts = np.c_[local, rng.random(len(local))].astype(np.float32)
        scans.append(pts)
        labels.append(lab)
    kitti.write_sequence(root, seq, scans, labels, lidar_pose=poses)
    return root


def copy_store(src: Path, folder: Path) -> Path:
    """A writable copy of the (shared, read-only) store ``src`` in ``folder``, under the same name."""
    import shutil

    return Path(shutil.copytree(src, Path(folder) / Path(src).name))


def store_arrays(path: Path) -> dict[str, np.ndarray]:
    """Every zarr array of a store by path (for exact comparisons)."""
    import zarr

    out = {}
    root = zarr.open_group(str(path), mode="r")
    for name, arr in root.arrays():
        out[name] = arr[...]
    for name, grp in root.groups():
        _walk(grp, name, out)
    return out


def _walk(group, prefix: str, out: dict) -> None:
    for name, arr in group.arrays():
        out[f"{prefix}/{name}"] = arr[...]
    for name, grp in group.groups():
        _walk(grp, f"{prefix}/{name}", out)


def stage_records(path: Path) -> dict[str, dict]:
    """Attributes of every group (sequence metadata, ...) and every records file (stage records, bad marks)."""
    out = {}
    for meta in sorted(Path(path).rglob("zarr.json")):  # records: sequences/SS/records/STAGE groups
        d = json.loads(meta.read_text())
        if d.get("node_type") == "group":
            out[str(meta.parent.relative_to(path))] = d.get("attributes", {})
    return out


def read_records(store: Path, seq: str, stage: str) -> dict:
    """``{scan name: record}`` of one stage of one sequence, read straight from the store's files."""
    try:
        meta = json.loads((Path(store) / "sequences" / seq / "records" / stage / "zarr.json").read_text())
    except (OSError, ValueError):
        return {}
    return meta.get("attributes", {}).get("scans", {})


def write_v1_copy(src: Path, dst: Path) -> None:
    """A format-version-1 store (one group per scan and stage, records in their attributes) holding what the
    version-2 store ``src`` holds: what stores built before version 2 look like."""
    import shutil

    import zarr

    from lidpm_data.store import open_store

    st = open_store(src)
    shutil.copytree(src, dst)
    z = zarr.open_group(str(dst), mode="r+", use_consolidated=False)
    names = {"raw": ("points", "labels"), "crop": ("input_index", "gt_index"), "sample": ("scan", "gt", "disc")}
    for seq in st.sequences:
        ids = st.sequence_attrs(seq)["scan_ids"]
        for i in range(st.n_scans(seq)):
            g = z.create_group(f"sequences/{seq}/scans/{i:06d}", attributes={"index": i, "scan_id": ids[i]})
            if st.bad(seq, i):
                g.update_attributes({"bad": st.bad(seq, i)})
            for stage in ("raw", "crop", "sample"):
                rec = st.scan_record(seq, i, stage)
                if not rec:
                    continue
                arrays = st.read_stage(seq, i, stage)
                sg = g.create_group(stage)
                for k in names[stage]:
                    if k in arrays:
                        a = np.ascontiguousarray(arrays[k])
                        sg.create_array(k, data=a, chunks=(max(1, len(a)),) + a.shape[1:])
                sg.update_attributes(rec)
        z[f"sequences/{seq}/map"].update_attributes(st.map_record(seq))
        for rel in ("raw", "crop", "sample", "records"):
            shutil.rmtree(dst / "sequences" / seq / rel)
    meta = json.loads((dst / "zarr.json").read_text())
    meta["attributes"]["format_version"] = 1
    meta.pop("consolidated_metadata", None)
    (dst / "zarr.json").write_text(json.dumps(meta))


def _no_sources(obj):
    """``obj`` without the keys that name where the data came from (a local folder or a URL), without the
    kind of writer lock (``flock`` locally, a conditional-put lease on object storage) and without a summary's
    fingerprint (a digest of the records, sources included)."""
    if isinstance(obj, dict):
        return {k: _no_sources(v) for k, v in obj.items()
                if k not in ("source", "source_root", "lock", "fingerprint")}
    return obj


def assert_same_store(a: Path, b: Path, sources: bool = True) -> None:
    """Equal arrays (dtype, shape, values) and equal records; ``sources=False``: the two were built from
    copies of a dataset in different places."""
    xa, xb = store_arrays(a), store_arrays(b)
    assert sorted(xa) == sorted(xb)
    for k in xa:
        assert xa[k].dtype == xb[k].dtype, k
        np.testing.assert_array_equal(xa[k], xb[k], err_msg=k)
    ra, rb = stage_records(a), stage_records(b)
    if not sources:
        ra, rb = _no_sources(ra), _no_sources(rb)
    assert ra.keys() == rb.keys()
    for k in ra:
        assert ra[k] == rb[k], k
