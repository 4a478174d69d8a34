"""Moving cars (252) and pedestrians (254): rigid shapes on lanes and sidewalk lines at constant speed.

A track is present at a scan while its whole box is inside the street (between the end buildings); it
appears or vanishes only there. Lanes and walking lines are free of static geometry and of each other
(one speed per line), so no moving box ever intersects the map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import objects
from .mesh import LabelledMesh, rot_z
from .street import CURB, Street

MOVING_CAR, MOVING_PERSON = 252, 254


@dataclass
class Track:
    track: int
    label: int
    instance: int
    kind: str  # "car" or "person"
    mesh: LabelledMesh  # object frame
    centre: np.ndarray  # box centre, object frame
    half_extents: np.ndarray
    first_scan: int
    states: np.ndarray  # (n, 4): x, y, z of the ground point under the object, yaw; scans first_scan..

    def present(self, i: int) -> bool:
        return self.first_scan <= i < self.first_scan + len(self.states)

    def box_at(self, i: int) -> tuple[np.ndarray, float]:
        """World box centre and yaw at scan ``i`` (the track must be present)."""
        x, y, z, yaw = self.states[i - self.first_scan]
        return np.array([x, y, z]) + rot_z(yaw) @ self.centre, float(yaw)

    def mesh_at(self, i: int) -> LabelledMesh:
        x, y, z, yaw = self.states[i - self.first_scan]
        return self.mesh.placed(np.array([x, y, z]), float(yaw))

    def to_json(self) -> dict:
        return {"track": self.track, "label": self.label, "instance": self.instance, "kind": self.kind,
                "box_centre_local": self.centre.tolist(), "half_extents": self.half_extents.tolist(),
                "first_scan": self.first_scan, "states_xyz_yaw": self.states.tolist()}


# (d, direction, kind); speeds are per line so objects on one line never catch up with each other
_CAR_LANES = ((0.0, 1), (3.5, -1))
_WALK_LINES = ((-5.3, 1), (-6.3, -1), (8.8, -1), (9.8, 1))


def make_tracks(street: Street, n_scans: int, ego_step: float, rng: np.random.Generator,
                first_instance: int) -> list[Track]:
    """Seeded traffic for ``n_scans`` scans; the ego drives d = 0 at ``ego_step`` metres per scan."""
    span = max(n_scans - 1, 0)
    tracks: list[Track] = []
    inst = first_instance
    for d, direction in _CAR_LANES:
        if direction > 0:  # the ego's lane: only cars ahead that pull away (never through the ego)
            speed = max(1.4 * ego_step, 0.8)
            starts = _starts(rng, 12.0 + rng.uniform(0, 10), street.s_hi, (25, 50), None)
        else:
            speed = rng.uniform(0.8, 1.2)
            starts = _starts(rng, rng.uniform(15, 30), street.s_hi + speed * span, (20, 45), street.s_lo)
        for s0 in starts:
            inst += 1
            mesh, centre, half = objects.car(rng, MOVING_CAR, inst)
            tracks.append(_track(street, len(tracks), "car", mesh, centre, half, s0, d, direction, speed,
                                 street.z_road, n_scans))
    for k, (d, direction) in enumerate(_WALK_LINES):
        speed = rng.uniform(0.11, 0.15)
        first = rng.uniform(4, 10) if k == 0 else rng.uniform(-10, 10)
        lo = street.s_lo - (speed * span if direction > 0 else 0.0)
        hi = street.s_hi + (speed * span if direction < 0 else 0.0)
        for s0 in _starts(rng, first, hi, (6, 25), lo):
            inst += 1
            mesh, centre, half = objects.person(rng, MOVING_PERSON, inst)
            tracks.append(_track(street, len(tracks), "person", mesh, centre, half, s0, d, direction, speed,
                                 street.z_road + CURB, n_scans))
    kept = [t for t in tracks if len(t.states)]
    for i, t in enumerate(kept):
        t.track = i
    return kept


def _starts(rng, first: float, hi: float, gap: tuple[float, float], lo: float | None) -> list[float]:
    """Positions from ``first`` up to ``hi`` and (when ``lo`` is given) down to ``lo``, gaps in ``gap``."""
    out = []
    s = first
    while s <= hi:
        out.append(s)
        s += rng.uniform(*gap)
    if lo is not None:
        s = first - rng.uniform(*gap)
        while s >= lo:
            out.append(s)
            s -= rng.uniform(*gap)
    return sorted(out)


def _track(street: Street, idx, kind, mesh, centre, half, s0, d, direction, speed, z, n_scans) -> Track:
    t = np.arange(n_scans, dtype=np.float64)
    s = s0 + direction * speed * t
    reach = float(np.hypot(half[0], half[1])) + 1.0
    inside = (s >= street.s_lo + reach) & (s <= street.s_hi - reach)
    idx_in = np.nonzero(inside)[0]
    if len(idx_in) == 0:
        return Track(idx, int(mesh.labels[0]), int(mesh.instances[0]), kind, mesh, centre, half, 0, np.zeros((0, 4)))
    first, last = int(idx_in[0]), int(idx_in[-1])  # contiguous: s is monotonic in t
    ss = s[first:last + 1]
    xy = street.path.xy(ss, d)
    yaw = street.path.heading(ss) + (0.0 if direction > 0 else np.pi)
    states = np.column_stack([xy, np.full(len(ss), z), yaw])
    return Track(idx, int(mesh.labels[0]), int(mesh.instances[0]), kind, mesh, centre, half, first, states)
