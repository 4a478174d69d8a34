"""Labelled triangle meshes and the primitives the synthetic street is built from (pure numpy).

Every face carries a raw SemanticKITTI semantic id and an instance id (0 for stuff). Winding is
counter-clockwise seen from outside where a primitive has an outside; ray casting does not care.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class LabelledMesh:
    vertices: np.ndarray  # (V, 3) float64
    triangles: np.ndarray  # (F, 3) int64
    labels: np.ndarray  # (F,) uint16, raw semantic id per face
    instances: np.ndarray  # (F,) uint16, instance id per face (0 = none)

    @staticmethod
    def of(vertices: np.ndarray, triangles: np.ndarray, label: int, instance: int = 0) -> LabelledMesh:
        f = len(triangles)
        return LabelledMesh(
            np.asarray(vertices, dtype=np.float64).reshape(-1, 3),
            np.asarray(triangles, dtype=np.int64).reshape(-1, 3),
            np.full(f, label, dtype=np.uint16),
            np.full(f, instance, dtype=np.uint16),
        )

    @staticmethod
    def empty() -> LabelledMesh:
        return LabelledMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.uint16),
                            np.zeros(0, np.uint16))

    @staticmethod
    def concat(parts: list[LabelledMesh]) -> LabelledMesh:
        parts = [p for p in parts if len(p.triangles)]
        if not parts:
            return LabelledMesh.empty()
        offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        return LabelledMesh(
            np.concatenate([p.vertices for p in parts]),
            np.concatenate([p.triangles + o for p, o in zip(parts, offsets, strict=True)]),
            np.concatenate([p.labels for p in parts]),
            np.concatenate([p.instances for p in parts]),
        )

    def placed(self, xyz: np.ndarray, yaw: float) -> LabelledMesh:
        """This mesh rotated by ``yaw`` about z and moved to ``xyz``."""
        return LabelledMesh(self.vertices @ rot_z(yaw).T + np.asarray(xyz, dtype=np.float64), self.triangles,
                            self.labels, self.instances)

    def __len__(self) -> int:
        return len(self.triangles)


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------- primitives
_BOX_FACES = np.array(
    [[0, 2, 1], [0, 3, 2],  # bottom (z-)
     [4, 5, 6], [4, 6, 7],  # top (z+)
     [0, 1, 5], [0, 5, 4],  # y-
     [1, 2, 6], [1, 6, 5],  # x+
     [2, 3, 7], [2, 7, 6],  # y+
     [3, 0, 4], [3, 4, 7]],  # x-
    dtype=np.int64,
)


def box(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box between corners ``lo`` and ``hi``."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], dtype=np.float64)
    return v, _BOX_FACES.copy()


def cylinder(radius: float, z0: float, z1: float, n: int = 12, cap: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Vertical cylinder about the z axis from ``z0`` to ``z1`` (top cap only)."""
    a = 2 * np.pi * np.arange(n) / n
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
    v = np.concatenate([np.c_[ring, np.full(n, z0)], np.c_[ring, np.full(n, z1)]])
    i = np.arange(n)
    j = (i + 1) % n
    tris = [np.stack([i, j, j + n], 1), np.stack([i, j + n, i + n], 1)]
    if cap:
        v = np.concatenate([v, [[0.0, 0.0, z1]]])
        tris.append(np.stack([np.full(n, 2 * n), i + n, j + n], 1))
    return v, np.concatenate(tris).astype(np.int64)


def ellipsoid(radii: tuple[float, float, float], n_lat: int = 8, n_lon: int = 14,
              rng: np.random.Generator | None = None, bumpiness: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Closed UV ellipsoid centred at the origin; optional seeded radial bumps (tree crowns)."""
    lat = np.pi * np.arange(1, n_lat) / n_lat  # interior latitudes (0 = north pole)
    lon = 2 * np.pi * np.arange(n_lon) / n_lon
    sl, cl = np.sin(lat)[:, None], np.cos(lat)[:, None]
    ring = np.stack(np.broadcast_arrays(sl * np.cos(lon), sl * np.sin(lon), cl), axis=-1).reshape(-1, 3)
    v = np.concatenate([[[0.0, 0.0, 1.0]], ring, [[0.0, 0.0, -1.0]]])
    if rng is not None and bumpiness > 0:
        v = v * (1.0 + bumpiness * rng.uniform(-1.0, 1.0, size=(len(v), 1)))
    v = v * np.asarray(radii, dtype=np.float64)
    m = n_lat - 1
    tris = []
    idx = 1 + np.arange(m * n_lon).reshape(m, n_lon)
    nxt = np.roll(idx, -1, axis=1)
    tris.append(np.stack([np.zeros(n_lon, np.int64), idx[0], nxt[0]], 1))
    for r in range(m - 1):
        a, b, c, d = idx[r], nxt[r], nxt[r + 1], idx[r + 1]
        tris += [np.stack([a, d, c], 1), np.stack([a, c, b], 1)]
    south = len(v) - 1
    tris.append(np.stack([np.full(n_lon, south), nxt[-1], idx[-1]], 1))
    return v, np.concatenate(tris).astype(np.int64)


def grid(xy: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Height field over a structured (ns, nd, 2) grid of points, two triangles per cell."""
    ns, nd, _ = xy.shape
    v = np.concatenate([xy.reshape(-1, 2), np.asarray(z, dtype=np.float64).reshape(-1, 1)], axis=1)
    idx = np.arange(ns * nd).reshape(ns, nd)
    a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int64)


def wall(xy: np.ndarray, z0: np.ndarray | float, z1: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Vertical strip through the polyline ``xy`` (k, 2) from height ``z0`` to ``z1`` (scalars or (k,))."""
    k = len(xy)
    z0 = np.broadcast_to(np.asarray(z0, dtype=np.float64), (k,))
    z1 = np.broadcast_to(np.asarray(z1, dtype=np.float64), (k,))
    v = np.concatenate([np.c_[xy, z0], np.c_[xy, z1]])
    i = np.arange(k - 1)
    return v, np.concatenate([np.stack([i, i + 1, i + 1 + k], 1), np.stack([i, i + 1 + k, i + k], 1)]).astype(np.int64)


def slab(front: np.ndarray, back: np.ndarray, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
    """A solid between two matching polylines (k, 2) (e.g. a curved building block or fence panel):
    front, back and end walls plus a roof; no floor (it stands on the ground)."""
    parts = [wall(front, z0, z1), wall(back[::-1], z0, z1),
             wall(np.stack([back[0], front[0]]), z0, z1), wall(np.stack([front[-1], back[-1]]), z0, z1),
             grid(np.stack([front, back], axis=1), np.full(2 * len(front), z1))]
    return _merge(parts)


def _merge(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    vs, ts, off = [], [], 0
    for v, t in parts:
        vs.append(v)
        ts.append(t + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(ts)


# ----------------------------------------------------------------------------- PLY (exact, float64)
def write_ply(path: Path, vertices: np.ndarray, triangles: np.ndarray) -> None:
    """Binary little-endian PLY with float64 vertices and int32 triangle lists (open3d reads it)."""
    v = np.ascontiguousarray(vertices, dtype="<f8")
    t = np.asarray(triangles, dtype="<i4")
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment lidpm synthetic world, labels in face_labels.npy\n"
        f"element vertex {len(v)}\nproperty double x\nproperty double y\nproperty double z\n"
        f"element face {len(t)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()
    faces = np.zeros(len(t), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    faces["n"] = 3
    faces["i"] = t
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        fh.write(header)
        fh.write(v.tobytes())
        fh.write(faces.tobytes())
    os.replace(tmp, path)


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a PLY written by :func:`write_ply`."""
    from ..errors import DataError

    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise DataError(path, "not a PLY file")
    header = data[:end].decode("ascii", "replace").splitlines()
    try:
        nv = int(next(ln.split()[2] for ln in header if ln.startswith("element vertex")))
        nf = int(next(ln.split()[2] for ln in header if ln.startswith("element face")))
    except (StopIteration, ValueError, IndexError):
        raise DataError(path, "PLY header lacks vertex/face counts") from None
    if "property double x" not in header:
        raise DataError(path, "not a lidpm synthetic mesh (expected double vertices)")
    body = data[end + len(b"end_header\n"):]
    if len(body) != nv * 24 + nf * 13:
        raise DataError(path, f"PLY body is {len(body)} bytes, expected {nv * 24 + nf * 13}")
    v = np.frombuffer(body[: nv * 24], dtype="<f8").reshape(nv, 3).astype(np.float64)
    faces = np.frombuffer(body[nv * 24:], dtype=[("n", "u1"), ("i", "<i4", (3,))])
    return v, faces["i"].astype(np.int64)
