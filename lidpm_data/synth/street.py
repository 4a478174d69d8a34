"""The static street: ground bands, curbs, building façades, fences, poles, signs, trees, parked cars.

Everything is laid out in street coordinates ``(s, d)`` of a :class:`StreetPath` (see ``path.py``) and
closed by a building across the street at both ends. Lanes (|d - lane| < 1.75) and the pedestrian
walking lines on the sidewalks are kept free of static geometry below 2.2 m, so moving objects never
intersect it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import objects
from .mesh import LabelledMesh, box, cylinder, ellipsoid, grid, slab, wall
from .path import StreetPath

# raw SemanticKITTI ids
CAR, ROAD, PARKING, SIDEWALK, BUILDING, FENCE = 10, 40, 44, 48, 50, 51
VEGETATION, TRUNK, TERRAIN, POLE, SIGN = 70, 71, 72, 80, 81

CURB = 0.12  # sidewalk and terrain height above the road, metres
ROAD_D = (-1.75, 5.25)  # right lane centre d = 0 (ego), left lane centre d = 3.5
PARK_R, PARK_L = (-4.25, -1.75), (5.25, 7.75)
WALK_R, WALK_L = (-7.25, -4.25), (7.75, 10.75)
FAR_R = -30.0
POLE_D = {-1: -4.6, 1: 8.1}  # lamp and sign poles, at the kerb side of each sidewalk
TREE_D = {-1: -7.0, 1: 10.45}  # street trees, at the outer side of each sidewalk
PARK_D = {-1: -3.0, 1: 6.5}
EDGE = {-1: WALK_R[0], 1: WALK_L[1]}  # outer edge of each sidewalk
CROWN_MIN = 2.3  # lowest crown point above the sidewalk (pedestrians are below 1.9 m)


@dataclass
class Street:
    path: StreetPath
    s_lo: float  # street interior along s (end buildings beyond)
    s_hi: float
    z_road: float
    static: LabelledMesh
    n_instances: int  # instance ids 1..n_instances are used by parked cars

    @property
    def far_left(self) -> float:
        return far_left(self.path)


def far_left(path: StreetPath) -> float:
    return float(min(24.0, path.radius - 8.0)) if path.turn_rad > 0 else 24.0


def build_street(path: StreetPath, s_lo: float, s_hi: float, z_road: float, rng: np.random.Generator) -> Street:
    parts: list[LabelledMesh] = []
    s_grid = np.arange(s_lo, s_hi + 1e-9, 1.0)
    if s_grid[-1] < s_hi:
        s_grid = np.append(s_grid, s_hi)
    dl = far_left(path)
    z_walk = z_road + CURB
    parts += _ground(path, s_grid, z_road, z_walk, dl, rng)
    occupied: dict[int, list[float]] = {-1: [], 1: []}
    parts += _poles_and_signs(path, s_lo, s_hi, z_walk, rng, occupied)
    parts += _street_trees(path, s_lo, s_hi, z_walk, rng, occupied)
    for side in (-1, 1):
        parts += _lots(path, side, s_lo, s_hi, z_walk, dl, rng)
    cars, n_inst = _parked_cars(path, s_lo, s_hi, z_road, rng)
    parts += cars
    for s_face, s_back in ((s_lo, s_lo - 12.0), (s_hi, s_hi + 12.0)):  # end buildings
        d = np.array([FAR_R, dl])
        v, t = slab(path.xy(s_face, d), path.xy(s_back, d), z_road - 0.3, z_road + rng.uniform(10, 20))
        parts.append(LabelledMesh.of(v, t, BUILDING))
    return Street(path, s_lo, s_hi, z_road, LabelledMesh.concat(parts), n_inst)


# ----------------------------------------------------------------------------- ground
def _terrain_z(s: np.ndarray, d: np.ndarray, z_walk: float, edge: float, phase: np.ndarray) -> np.ndarray:
    ramp = np.clip((np.abs(d) - abs(edge)) / 3.0, 0.0, 1.0)
    bump = (0.15 * np.sin(0.21 * s + phase[0]) * np.sin(0.17 * d + phase[1])
            + 0.07 * np.sin(0.5 * s + 0.3 * d + phase[2]))
    return z_walk + ramp * bump


def _band(path: StreetPath, s_grid: np.ndarray, d_edges: np.ndarray, z, label: int) -> LabelledMesh:
    s2, d2 = np.meshgrid(s_grid, d_edges, indexing="ij")
    z2 = np.full(s2.shape, z) if np.isscalar(z) else z(s2, d2)
    v, t = grid(path.xy(s2, d2), z2)
    return LabelledMesh.of(v, t, label)


def _ground(path, s_grid, z_road, z_walk, dl, rng) -> list[LabelledMesh]:
    phase = rng.uniform(0, 2 * np.pi, 3)
    parts = [
        _band(path, s_grid, np.array(ROAD_D), z_road, ROAD),
        _band(path, s_grid, np.array(PARK_R), z_road, PARKING),
        _band(path, s_grid, np.array(PARK_L), z_road, PARKING),
        _band(path, s_grid, np.array(WALK_R), z_walk, SIDEWALK),
        _band(path, s_grid, np.array(WALK_L), z_walk, SIDEWALK),
    ]
    for edge, far in ((WALK_R[0], FAR_R), (WALK_L[1], dl)):
        n = max(2, int(np.ceil(abs(far - edge) / 1.5)) + 1)
        parts.append(_band(path, s_grid, np.linspace(edge, far, n),
                           lambda s, d, e=edge: _terrain_z(s, d, z_walk, e, phase), TERRAIN))
    for d in (PARK_R[0], PARK_L[1]):  # curbs
        v, t = wall(path.xy(s_grid, d), z_road, z_walk)
        parts.append(LabelledMesh.of(v, t, SIDEWALK))
    return parts


# ----------------------------------------------------------------------------- street furniture
def _free(occupied: list[float], s: float, gap: float) -> bool:
    return all(abs(s - o) >= gap for o in occupied)


def _poles_and_signs(path, s_lo, s_hi, z_walk, rng, occupied) -> list[LabelledMesh]:
    parts = []
    for side in (-1, 1):
        d = POLE_D[side]
        s = s_lo + rng.uniform(3, 15)
        while s < s_hi - 3:  # street lights with an arm over the parking strip
            height = rng.uniform(6.0, 8.0)
            v, t = cylinder(0.09, -0.3, height, n=10)
            arm_v, arm_t = box([-0.06, 0.0, height - 0.15], [0.06, 1.6, height - 0.03])
            arm_v[:, 1] *= -side  # towards the road
            lamp = LabelledMesh.concat([LabelledMesh.of(v, t, POLE), LabelledMesh.of(arm_v, arm_t, POLE)])
            parts.append(_place(path, lamp, s, d, z_walk))
            occupied[side].append(s)
            s += rng.uniform(22, 35)
        s = s_lo + rng.uniform(10, 30)
        while s < s_hi - 3:  # traffic signs: a short pole and a plate facing the oncoming traffic
            if _free(occupied[side], s, 3.0):
                top = rng.uniform(2.6, 3.0)
                v, t = cylinder(0.04, -0.3, top, n=8)
                size = rng.uniform(0.45, 0.6)
                pv, pt = box([-0.015, -size / 2, top - size], [0.015, size / 2, top])
                pv[:, 0] += 0.06 * side  # the plate in front of the pole, towards the traffic it faces
                sign = LabelledMesh.concat([LabelledMesh.of(v, t, POLE), LabelledMesh.of(pv, pt, SIGN)])
                parts.append(_place(path, sign, s, d, z_walk))
                occupied[side].append(s)
            s += rng.uniform(35, 70)
    return parts


def tree(rng: np.random.Generator, scale: float = 1.0) -> LabelledMesh:
    """A trunk (71) and a bumpy ellipsoid crown (70) whose lowest point is above ``CROWN_MIN``."""
    r_trunk = rng.uniform(0.12, 0.22) * scale
    rxy = rng.uniform(1.4, 2.4) * scale
    rz = rng.uniform(1.3, 2.4) * scale
    trunk_top = max(CROWN_MIN + 0.5 * rz, rng.uniform(2.5, 4.0) * scale)
    tv, tt = cylinder(r_trunk, -0.3, trunk_top, n=8, cap=False)
    cv, ct = ellipsoid((rxy, rxy * rng.uniform(0.85, 1.15), rz), n_lat=7, n_lon=12, rng=rng, bumpiness=0.12)
    crown_z = trunk_top + 0.5 * rz
    cv[:, 2] = np.maximum(cv[:, 2] + crown_z, CROWN_MIN)
    return LabelledMesh.concat([LabelledMesh.of(tv, tt, TRUNK), LabelledMesh.of(cv, ct, VEGETATION)])


def _street_trees(path, s_lo, s_hi, z_walk, rng, occupied) -> list[LabelledMesh]:
    parts = []
    for side in (-1, 1):
        s = s_lo + rng.uniform(2, 10)
        while s < s_hi - 3:
            if rng.random() < 0.7 and _free(occupied[side], s, 3.0):
                parts.append(_place(path, tree(rng), s, TREE_D[side], z_walk, rng.uniform(0, 2 * np.pi)))
            s += rng.uniform(9, 16)
    return parts


def _place(path: StreetPath, mesh: LabelledMesh, s: float, d: float, z: float, yaw: float = 0.0) -> LabelledMesh:
    xy = path.xy(s, d)
    return mesh.placed(np.array([xy[0], xy[1], z]), float(path.heading(s)) + yaw)


# ----------------------------------------------------------------------------- lots behind the sidewalk
def _lots(path, side, s_lo, s_hi, z_walk, dl, rng) -> list[LabelledMesh]:
    parts = []
    edge = EDGE[side]
    limit = FAR_R + 2.0 if side < 0 else dl - 1.0
    s = s_lo
    while s < s_hi - 4:
        length = min(rng.uniform(8, 22), s_hi - s)
        s0, s1 = s, s + length
        kind = rng.choice(["building", "fence", "open"], p=[0.6, 0.2, 0.2])
        ss = np.linspace(s0, s1, int(np.ceil(length / 2.0)) + 1)
        if kind == "building":
            front = edge + side * rng.uniform(0.5, 4.0)
            back = front + side * rng.uniform(8, 14)
            back = max(back, limit) if side < 0 else min(back, limit)
            v, t = slab(path.xy(ss, front), path.xy(ss, back), z_walk - 0.4, z_walk + rng.uniform(5, 18))
            parts.append(LabelledMesh.of(v, t, BUILDING))
        else:
            if kind == "fence":
                d = edge + side * 0.3
                v, t = slab(path.xy(ss, d), path.xy(ss, d + side * 0.06), z_walk - 0.2,
                            z_walk + rng.uniform(1.0, 1.8))
                parts.append(LabelledMesh.of(v, t, FENCE))
            if length > 7:
                for _ in range(rng.integers(0, 3)):
                    st = rng.uniform(s0 + 3, s1 - 3)
                    dt = edge + side * rng.uniform(3.0, 8.0)
                    parts.append(_place(path, tree(rng, rng.uniform(0.9, 1.4)), st, dt, z_walk - 0.05))
                for _ in range(rng.integers(0, 4)):  # bushes
                    st = rng.uniform(s0 + 1, s1 - 1)
                    dt = edge + side * rng.uniform(2.5, 6.0)  # bushes reach 2.3 m
                    r = rng.uniform(0.4, 1.1)
                    bv, bt = ellipsoid((r * rng.uniform(1, 1.8), r, r * 0.7), n_lat=5, n_lon=10, rng=rng,
                                       bumpiness=0.15)
                    parts.append(_place(path, LabelledMesh.of(bv, bt, VEGETATION), st, dt, z_walk + 0.2 * r,
                                        rng.uniform(0, np.pi)))
        s = s1 + (rng.uniform(0.5, 4.0) if rng.random() < 0.5 else 0.0)
    return parts


def _parked_cars(path, s_lo, s_hi, z_road, rng) -> tuple[list[LabelledMesh], int]:
    parts, inst = [], 0
    for side in (-1, 1):
        s = s_lo + rng.uniform(2, 6)
        while s < s_hi - 6:
            if rng.random() < 0.4:  # an empty slot
                s += rng.uniform(5, 9)
                continue
            inst += 1
            m, _, half = objects.car(rng, CAR, inst)
            yaw = rng.normal(0, 0.03) + (0.0 if side < 0 else np.pi)
            parts.append(_place(path, m, s + half[0], PARK_D[side], z_road, yaw))
            s += 2 * half[0] + rng.uniform(0.8, 6.0)
    return parts, inst
