"""A small synthetic street-like scene (ground, walls, boxes, poles) for tests and benchmarks.

Points are drawn uniformly on the surfaces, so at ``points_per_cell`` ≈ 1.5 the 5 cm voxels of a surface are
mostly occupied and a voxel has ≈ 9 face/edge neighbours, like a dense lidar surface. The "scan" is a
range-biased subset of the ground-truth points (denser near the sensor), which is enough to exercise the
conditioning path; it is not a ray-cast scan.
"""

from __future__ import annotations

import numpy as np

LIDAR_HEIGHT = 1.73  # metres, KITTI HDL-64E mount height


def _rect(rng, n, origin, u, v):
    a, b = rng.random((n, 1)), rng.random((n, 1))
    return origin + a * u + b * v


def toy_scene(
    n_points: int,
    seed: int = 0,
    points_per_cell: float = 1.5,
    voxel_size: float = 0.05,
    n_scan: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(scan (n_scan, 3), gt (n_points, 3))`` float32 in a lidar frame (sensor at the origin).

    The surface area is ``n_points * voxel_size² / points_per_cell``: 60 % ground square, 40 % walls and boxes.
    ``n_scan`` defaults to ``n_points // 10`` (LiDPM's K = 10).
    """
    rng = np.random.default_rng(seed)
    area = n_points * voxel_size**2 / points_per_cell
    side = float(np.sqrt(0.6 * area))
    z0 = -LIDAR_HEIGHT
    n_ground = int(0.6 * n_points)
    parts = [_rect(rng, n_ground, np.array([-side / 2, -side / 2, z0]), np.array([side, 0, 0]),
                   np.array([0, side, 0]))]
    left = n_points - n_ground
    # two facades along y = ±(side/2 - 1), height h; the rest as upright boxes (4 faces each)
    h = max(1.0, min(6.0, 0.25 * side))
    wall_len = side
    wall_area = 2 * wall_len * h
    box_area = max(area * 0.4 - wall_area, 0.0)
    n_wall = left if box_area == 0 else int(left * wall_area / (wall_area + box_area))
    for i, y in enumerate((-side / 2 + 0.5, side / 2 - 0.5)):
        m = n_wall // 2 + (n_wall % 2 if i else 0)
        parts.append(_rect(rng, m, np.array([-side / 2, y, z0]), np.array([wall_len, 0, 0]), np.array([0, 0, h])))
    n_box = left - n_wall
    while n_box > 0:
        w, d, bh = rng.uniform(0.8, 2.5), rng.uniform(1.5, 4.5), rng.uniform(1.0, 2.0)
        cx, cy = rng.uniform(-side / 2 + 3, side / 2 - 3, size=2) if side > 8 else (0.0, 0.0)
        faces = [
            (np.array([cx - w / 2, cy - d / 2, z0]), np.array([w, 0, 0]), np.array([0, 0, bh])),
            (np.array([cx - w / 2, cy + d / 2, z0]), np.array([w, 0, 0]), np.array([0, 0, bh])),
            (np.array([cx - w / 2, cy - d / 2, z0]), np.array([0, d, 0]), np.array([0, 0, bh])),
            (np.array([cx + w / 2, cy - d / 2, z0]), np.array([0, d, 0]), np.array([0, 0, bh])),
            (np.array([cx - w / 2, cy - d / 2, z0 + bh]), np.array([w, 0, 0]), np.array([0, d, 0])),
        ]
        areas = np.array([np.linalg.norm(np.cross(u, v)) for _, u, v in faces])
        m_total = min(n_box, int(np.ceil(areas.sum() * points_per_cell / voxel_size**2)))
        counts = np.floor(m_total * areas / areas.sum()).astype(int)
        counts[-1] += m_total - counts.sum()
        for (o, u, v), m in zip(faces, counts, strict=True):
            parts.append(_rect(rng, int(m), o, u, v))
        n_box -= m_total
    gt = np.concatenate(parts, axis=0)
    gt = gt[rng.permutation(len(gt))].astype(np.float32)
    n_scan = max(1, n_points // 10) if n_scan is None else n_scan
    r = np.linalg.norm(gt[:, :2], axis=1)
    p = 1.0 / (1.0 + r) ** 2
    scan_idx = rng.choice(len(gt), size=min(n_scan, len(gt)), replace=False, p=p / p.sum())
    return gt[scan_idx].copy(), gt
