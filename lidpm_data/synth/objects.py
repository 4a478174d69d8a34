"""Object shapes in their own frame: x forward, y left, z up, origin on the ground under the centre.

Each builder returns the labelled mesh and its tight box (centre and half extents, object frame).
Cars and people float a few centimetres above the ground so that the surface they stand on never falls
inside their box (moving boxes then contain no static geometry).
"""

from __future__ import annotations

import numpy as np

from .mesh import LabelledMesh, box, ellipsoid

CAR_CLEARANCE = 0.08  # lowest point of a car (wheels) above the road, metres
PERSON_CLEARANCE = 0.10  # soles above the sidewalk, metres


def car(rng: np.random.Generator, label: int, instance: int) -> tuple[LabelledMesh, np.ndarray, np.ndarray]:
    """A sedan-like car: body, cabin and four wheels (boxes)."""
    length = rng.uniform(3.9, 4.8)
    width = rng.uniform(1.65, 1.9)
    height = rng.uniform(1.4, 1.65)
    hl, hw = length / 2, width / 2
    body_top = rng.uniform(0.85, 1.0)
    parts = [box([-hl, -hw, 0.3], [hl, hw, body_top])]
    c0, c1 = -hl + rng.uniform(0.15, 0.3) * length, hl - rng.uniform(0.3, 0.42) * length
    parts.append(box([c0, -hw + 0.08, body_top], [c1, hw - 0.08, height]))
    wr = 0.3
    for x in (-hl + 0.8, hl - 0.8):
        for y0, y1 in ((-hw, -hw + 0.22), (hw - 0.22, hw)):
            parts.append(box([x - wr, y0, CAR_CLEARANCE], [x + wr, y1, CAR_CLEARANCE + 2 * wr]))
    mesh = LabelledMesh.concat([LabelledMesh.of(v, t, label, instance) for v, t in parts])
    return mesh, *_aabb(mesh)


def person(rng: np.random.Generator, label: int, instance: int) -> tuple[LabelledMesh, np.ndarray, np.ndarray]:
    """A pedestrian: legs, torso (boxes) and head (ellipsoid)."""
    height = rng.uniform(1.6, 1.85)
    z0 = PERSON_CLEARANCE
    hip = z0 + 0.47 * (height - z0)
    neck = z0 + 0.84 * (height - z0)
    head_r = (height - neck) / 2
    parts = [
        LabelledMesh.of(*box([-0.1, -0.17, z0], [0.1, 0.17, hip]), label, instance),
        LabelledMesh.of(*box([-0.13, -0.24, hip], [0.13, 0.24, neck]), label, instance),
    ]
    hv, ht = ellipsoid((0.1, 0.09, head_r), n_lat=6, n_lon=8)
    parts.append(LabelledMesh.of(hv + [0.0, 0.0, neck + head_r], ht, label, instance))
    mesh = LabelledMesh.concat(parts)
    return mesh, *_aabb(mesh)


def _aabb(mesh: LabelledMesh) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    return (lo + hi) / 2, (hi - lo) / 2
