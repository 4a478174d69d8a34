"""The street's reference line: straight along +x, then a left arc, then straight again.

Street coordinates ``(s, d)``: ``s`` metres of arc length along the line (the ego drives it, s = 0 at the
first pose, which is the world origin), ``d`` metres to the left of it. The ego keeps to the right lane
(d = 0); the road spans d in [-1.75, 5.25].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StreetPath:
    s_turn: float  # arc length where the turn begins
    radius: float
    turn_rad: float  # heading change, positive = left

    @property
    def s_turn_end(self) -> float:
        return self.s_turn + self.radius * self.turn_rad

    def heading(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        return np.clip((s - self.s_turn) / self.radius, 0.0, self.turn_rad)

    def point(self, s: np.ndarray) -> np.ndarray:
        """(..., 2) xy of the reference line at arc length ``s``."""
        s = np.asarray(s, dtype=np.float64)
        phi = self.heading(s)
        r = self.radius
        arc = np.stack([self.s_turn + r * np.sin(phi), r * (1.0 - np.cos(phi))], axis=-1)
        before = np.minimum(s - self.s_turn, 0.0)
        after = np.maximum(s - self.s_turn_end, 0.0)
        return (arc + before[..., None] * np.array([1.0, 0.0])
                + after[..., None] * np.array([np.cos(self.turn_rad), np.sin(self.turn_rad)]))

    def normal(self, s: np.ndarray) -> np.ndarray:
        h = self.heading(s)
        return np.stack([-np.sin(h), np.cos(h)], axis=-1)

    def xy(self, s: np.ndarray, d: np.ndarray | float) -> np.ndarray:
        """World xy of street coordinates (broadcast)."""
        s, d = np.broadcast_arrays(np.asarray(s, dtype=np.float64), np.asarray(d, dtype=np.float64))
        return self.point(s) + d[..., None] * self.normal(s)

    def pose(self, s: float, z: float = 0.0) -> np.ndarray:
        """4x4 pose (x forward along the street, z up) at arc length ``s``."""
        h = float(self.heading(s))
        m = np.eye(4)
        c, sn = np.cos(h), np.sin(h)
        m[:2, :2] = [[c, -sn], [sn, c]]
        m[:2, 3] = self.point(s)
        m[2, 3] = z
        return m


def make_path(path_len: float, radius: float, turn_deg: float) -> StreetPath:
    """Straight for 40 % of the ego's travel (at most 60 m), then the turn."""
    return StreetPath(s_turn=float(min(0.4 * path_len, 60.0)), radius=float(radius),
                      turn_rad=float(np.deg2rad(turn_deg)))
