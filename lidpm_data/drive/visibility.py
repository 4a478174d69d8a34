"""Moving things in a drive without labels: a map point is dynamic when another scan saw through it.

The principle of Removert and DUFOMap: if, at another time, the sensor's rays passed through the place where a
point was and returned from farther away, nothing was there then, so the point belonged to something that
moved (a car, a pedestrian, a door). :func:`seen_through` projects world points into one other scan's range
image (:class:`~lidpm_data.drive.rangeimage.RangeImage`, in that scan's sensor frame at the time its sweep passed
each point when the scan is deskewed) and applies the range image's free-space rule: both bracketing rings'
rays returned beyond the point by more than a range-dependent margin. :func:`dynamic_mask` does that over a
window of scans and flags the points at least ``min_seen`` scans saw through.

What it keeps and drops (tested in ``tests/test_visibility.py``): a mover's trail is dropped wherever a later
or earlier scan looked through the space it left; ground and walls between rings are kept (the ray below a
ground point hits the ground first); a static point hidden from the other scans by something in front is kept
(their rays stop before it); anything no other scan looked at is kept (a car parked for the whole drive stays:
nothing ever saw through it).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..geometry import invert_pose, transform
from .deskew import Sweep, reskew
from .rangeimage import RangeImage


class VisibilityConfig(BaseModel):
    """The free-space test of the label-free map (saved with the build config)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    window: int = Field(10, ge=1, description="scans on either side whose range images test a scan's points")
    margin: float = Field(0.3, ge=0, description="a ray must return this much beyond a point to see through it (m)")
    margin_per_m: float = Field(0.01, ge=0, description="extra margin per metre of distance from the sensor")
    min_seen: int = Field(1, ge=1, description="a point is dynamic when at least this many scans saw through it")


@dataclass
class ScanView:
    """What one scan observed: its range image (sensor frame), pose (reference time, sensor to world) and,
    when its points were measured over a moving sweep, the sensor's motion over that sweep."""

    image: RangeImage
    pose: np.ndarray  # (4, 4)
    motion: np.ndarray | None = None  # (4, 4) over one sweep, or None for an instantaneous scan
    sweep: Sweep | None = None


def in_view_frame(points_world: np.ndarray, view: ScanView) -> np.ndarray:
    """World points in the scan's sensor frame (at the sweep's time for each, when the scan sweeps)."""
    local = transform(points_world, invert_pose(view.pose))
    if view.motion is not None:
        local = reskew(local, view.motion, view.sweep)
    return local


def seen_through(points_world: np.ndarray, view: ScanView, cfg: VisibilityConfig | None = None) -> np.ndarray:
    """True for the world points that lie in the space ``view`` observed as empty."""
    cfg = cfg or VisibilityConfig()
    if len(points_world) == 0:
        return np.zeros(0, bool)
    return view.image.free(in_view_frame(points_world, view), cfg.margin, cfg.margin_per_m)


def dynamic_mask(points_world: np.ndarray, views: Iterable[ScanView], cfg: VisibilityConfig | None = None,
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(dynamic flag, number of views that saw through, counted up to ``min_seen``) per world point."""
    cfg = cfg or VisibilityConfig()
    count = np.zeros(len(points_world), np.int32)
    for view in views:
        todo = np.flatnonzero(count < cfg.min_seen)  # a point found dynamic needs no more tests
        if len(todo) == 0:
            break
        count[todo] += seen_through(points_world[todo], view, cfg)
    return count >= cfg.min_seen, count
