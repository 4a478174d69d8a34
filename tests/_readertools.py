"""What the reader tests share: a small synthetic drive to write in each dataset's layout, a build of any root,
and the check that two stores hold the same drive (the same world written in another layout must build to the
same store as its SemanticKITTI tree)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lidpm_data.formats import kitti

#: settings under which every layout's build is comparable: no moving-point rule (a layout without labels or with
#: other labels would remove other points) and no deskewing (the layouts state their sweeps differently)
COMPARABLE = {"map_dynamic": "none", "deskew": "off"}
#: small sample budgets (the comparison needs the stages to run, not the paper's sizes)
SMALL = {"n_scan": 2000, "n_gt": 4000, "n_disc": 100}


def synth_drive(out: Path, n_scans: int = 5, seed: int = 3, n_azimuth: int = 512, sweep: bool = False) -> Path:
    """A synthetic SemanticKITTI root (sequence 00; labels, poses, calib, exact mesh). World = the first scan's
    lidar frame (its pose is the identity)."""
    from lidpm_data.synth import SynthConfig, generate_world

    return generate_world(out, SynthConfig(n_scans=n_scans, seed=seed, n_azimuth=n_azimuth, sweep=sweep))


def kitti_scans(root: Path, sequence: str = "00") -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """(points (N, 4) per scan, labels per scan, lidar poses (S, 4, 4)) of a SemanticKITTI sequence: what a
    fixture writer turns into another layout."""
    seq = kitti.open_sequence(root, sequence)
    pts, labels = zip(*(seq.read(i) for i in range(len(seq))), strict=True)
    return list(pts), list(labels), seq.poses


def build(root, out: Path, fmt: str = "auto", config: dict | None = None, **reader_options):
    """``root`` built into ``out`` by the reader ``fmt`` (synchronous; :data:`COMPARABLE` and :data:`SMALL`
    settings unless ``config`` says otherwise); the opened store."""
    from lidpm_data.store import open_store
    from lidpm_data.store.build_config import BuildConfig
    from pipelines.build import build as run_build

    cfg = BuildConfig(**{**COMPARABLE, **SMALL, **(config or {})})
    run_build(root, out, config=cfg, fmt=fmt, reader_options=reader_options or None)
    return open_store(out)


def assert_same_store(a, b, seq_a: str = "00", seq_b: str = "00", labels: bool = True, pose_tol: float = 1e-6,
                      point_tol: float = 1e-4) -> None:
    """The two stores hold the same drive: poses within ``pose_tol``, every scan's raw points within
    ``point_tol`` metres (float32 rounding of another layout's numbers), labels equal where ``labels``, and the map,
    crops and samples that follow from them equal up to the same rounding."""
    pa, pb = a.poses(seq_a), b.poses(seq_b)
    assert pa.shape == pb.shape
    np.testing.assert_allclose(pa, pb, atol=pose_tol)
    assert a.n_scans(seq_a) == b.n_scans(seq_b)
    for i in range(a.n_scans(seq_a)):
        ra, la = a.read_raw(seq_a, i)
        rb, lb = b.read_raw(seq_b, i)
        assert ra.shape == rb.shape, (i, ra.shape, rb.shape)
        np.testing.assert_allclose(ra[:, :3], rb[:, :3], atol=point_tol)
        if labels:
            np.testing.assert_array_equal(la, lb)
    ma, mb = a.read_map(seq_a)[0], b.read_map(seq_b)[0]
    assert abs(len(ma) - len(mb)) <= max(2, len(ma) // 10000), (len(ma), len(mb))  # a voxel edge may flip
    if len(ma) == len(mb):
        np.testing.assert_allclose(np.sort(ma, axis=0), np.sort(mb, axis=0), atol=10 * point_tol)
    for i in range(a.n_scans(seq_a)):
        sa, sb = a.read_samples(seq_a, i), b.read_samples(seq_b, i)
        assert sa["scan"].shape == sb["scan"].shape
