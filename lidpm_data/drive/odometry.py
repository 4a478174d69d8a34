"""Poses of a drive that has none: lidar odometry with KISS-ICP (the ``kiss-icp`` package).

:func:`estimate_poses` registers the scans in order with KISS-ICP (deskewing on, per-point times from the
azimuth under a :class:`~lidpm_data.drive.deskew.Sweep` convention when the files carry none) and returns the lidar
poses in the first scan's frame, the convention of a store's ``poses``. The settings and the package version
go into :class:`PoseEstimate` so a store records how its poses were made.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..errors import DataError
from .deskew import Sweep, sweep_times


class OdometryConfig(BaseModel):
    """KISS-ICP settings lidpm changes (everything else is KISS-ICP's default)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_range: float = Field(100.0, gt=0, description="points farther than this are ignored (m)")
    min_range: float = Field(3.0, ge=0, description="points nearer than this are ignored: the car itself (m)")
    deskew: bool = Field(True, description="motion-compensate each scan inside the odometry")
    sweep: Sweep = Field(default_factory=Sweep, description="per-point times from the azimuth")
    both_ways: bool = Field(True, description="register the drive forward and backward and take each half from "
                                              "the pass that reached it with a settled motion model (KISS-ICP's "
                                              "first frames have no motion prior and a one-scan map: at 10 m/s it "
                                              "under-estimates the first steps by a third)")


@dataclass
class PoseEstimate:
    poses: np.ndarray  # (S, 4, 4) lidar poses, world = the first scan's frame
    method: str
    settings: dict = field(default_factory=dict)

    def record(self) -> dict:
        return {"method": self.method, **self.settings}


def estimate_poses(n_scans: int, read_scan: Callable[[int], np.ndarray], cfg: OdometryConfig | None = None,
                   progress: Callable[[int, int], None] | None = None) -> PoseEstimate:
    """KISS-ICP poses of ``n_scans`` scans (``read_scan(i)`` -> (N, >=3) points in the sensor frame, or a pair of
    them and their per-point times in sweeps since the scan's pose time, None where the scan has none: times from
    the azimuth then)."""
    try:
        from kiss_icp.config import load_config
        from kiss_icp.kiss_icp import KissICP
    except ImportError:
        raise DataError(None, "--poses kiss-icp needs the kiss-icp package: pip install kiss-icp") from None
    import importlib.metadata

    cfg = cfg or OdometryConfig()
    kcfg = load_config(None)
    kcfg.data.max_range = cfg.max_range
    kcfg.data.min_range = cfg.min_range
    kcfg.data.deskew = cfg.deskew
    two = cfg.both_ways and n_scans >= 6
    total = 2 * n_scans if two else n_scans
    done = [0]

    def register(order: list[int]) -> np.ndarray:
        odo = KissICP(config=kcfg)
        out = np.zeros((n_scans, 4, 4))
        for i in order:
            got = read_scan(i)
            pts, own = (got if isinstance(got, tuple) else (got, None))
            pts = np.asarray(pts)[:, :3].astype(np.float64)
            # KISS-ICP's times run over [0, 1) across the sweep; it deskews to the middle (our reference time)
            if not cfg.deskew:
                times = np.zeros(0)
            elif own is not None:
                times = np.clip(np.asarray(own, np.float64) + 0.5, 0.0, 1.0)
            else:
                times = sweep_times(pts, cfg.sweep) + cfg.sweep.reference
            odo.register_frame(np.ascontiguousarray(pts), times)
            out[i] = odo.last_pose
            done[0] += 1
            if progress is not None:
                progress(done[0], total)
        return out

    poses = register(list(range(n_scans)))
    if two:  # the first half from the backward pass, which reaches it with a settled model, joined at the middle
        back = register(list(range(n_scans - 1, -1, -1)))
        m = n_scans // 2
        join = poses[m] @ np.linalg.inv(back[m])
        poses[:m] = join[None] @ back[:m]
    poses = np.linalg.inv(poses[0])[None] @ poses  # the first scan's frame
    try:
        version = importlib.metadata.version("kiss-icp")
    except importlib.metadata.PackageNotFoundError:
        version = "unknown"
    return PoseEstimate(poses, "kiss-icp", {"version": version, **cfg.model_dump(mode="json")})
