"""Street layouts for unconditional generation: parametric start clouds (LiDPM's γ = 0 scene generation).

A :class:`Layout` is a set of road centre lines (polylines in the sensor frame: x forward, y left, metres; the
sensor at the origin, 1.73 m above the road by default). Every road gets the synthetic world's cross-section
(:mod:`lidpm_data.synth.street`): a road of ``road_width`` at ``ground_z``, a parking strip on each side at the
same height, a curb, a sidewalk ``curb`` higher, then lots: a building façade set back from the sidewalk (up to
the height a car's lidar sees of it, ``seen_height``), or open terrain; optionally street-light poles at the
kerb side of the sidewalks and parked cars (boxes) in the parking strips. Where roads meet (a crossing, a
turn's inner side), every point belongs to its nearest road, so façades stop at the bisector of two streets
and never stand on a road.

Named layouts (:func:`named_layout`; the sensor drives in the right lane, the road centre ``lane_offset`` to
its left, as in the synthetic world):

* ``straight``: one road along +x;
* ``turn``: the road along +x, turning left ``turn_start`` metres ahead with a centre-line radius of
  ``turn_radius``, then on toward +y;
* ``crossing``: the road along +x and a cross street along y through x = ``crossing_x`` (0: a four-way
  junction at the origin).

A layout file (:func:`read_layout_file`) is a plain-text list of centre-line vertices::

    # a left turn 15 m ahead (comments start with '#')
    -60 1.75
    15 1.75
    35 21.75
    35 60

    # a blank line starts another road
    15 -40
    15 40

one vertex ``x y`` per line (metres, sensor frame; whitespace or a comma between the numbers), each road at least
two distinct vertices, the vertices in driving order; some road must come within ``max_range`` of the sensor.

:func:`layout_points` samples every surface uniformly by area (``density`` points per m², labelled with raw
SemanticKITTI ids); :func:`layout_start_cloud` is the generation's x_init: the farthest-point sample of those
points to the model's unique budget, repeated ``duplication`` times like a scan. All functions are pure: the
same layout, settings and generator give the same cloud.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..errors import DataError
from ..geometry import farthest_point_indices

# raw SemanticKITTI ids of the layout's surfaces
CAR, ROAD, PARKING, SIDEWALK, BUILDING, TERRAIN, POLE = 10, 40, 44, 48, 50, 72, 80
LAYOUT_NAMES = ("straight", "crossing", "turn")
SPACING = 0.1  # metres between the densified centre-line vertices (distances are exact to ~1 mm)
EXTENT = 65.0  # metres: named layouts' roads run this far from the sensor (beyond max_range)


class LayoutConfig(BaseModel):
    """The street's cross-section and furniture (defaults: the synthetic world's street)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    ground_z: float = Field(-1.73, description="road height in the sensor frame (m): the trained world's -1.73")
    road_width: float = Field(7.0, gt=0, description="two 3.5 m lanes")
    lane_offset: float = Field(1.75, description="named layouts: the road centre this far left of the sensor")
    parking_width: float = Field(2.5, ge=0)
    sidewalk_width: float = Field(3.0, ge=0)
    curb: float = Field(0.12, ge=0, description="sidewalk and terrain height above the road (m)")
    building_prob: float = Field(0.7, ge=0, le=1, description="share of lots with a building façade")
    setback: tuple[float, float] = Field((0.5, 4.0), description="façade behind the sidewalk (m), uniform")
    facade_height: tuple[float, float] = Field((5.0, 18.0), description="façade height (m), uniform")
    seen_height: tuple[float, float] = Field(
        (3.0, 5.0), description="façades and poles are sampled up to a height drawn from this range (m above the "
                                "sidewalk) or their own, whichever is lower: LiDPM's scenes are maps of what the "
                                "lidar saw, and a sensor 1.73 m up whose top beam points 2° up sees no higher "
                                "within 50 m (the synthetic world's GT scenes hold 90 % of their building points "
                                "below 3.4 m)")
    lot_length: tuple[float, float] = Field((8.0, 22.0), description="lot length along the road (m)")
    terrain_depth: float = Field(20.0, ge=0, description="open lots: terrain this far behind the sidewalk (m; the "
                                                        "synthetic world's street ends 22-32 m from its centre)")
    poles: bool = True
    pole_spacing: tuple[float, float] = Field((22.0, 35.0))
    pole_height: tuple[float, float] = Field((6.0, 8.0))
    cars: bool = True
    car_prob: float = Field(0.6, ge=0, le=1, description="share of parking slots with a car")
    turn_start: float = Field(10.0, description="turn: where the left turn begins, metres ahead (x)")
    turn_radius: float = Field(20.0, gt=0, description="turn: radius of the road's centre line (m)")
    crossing_x: float = Field(0.0, description="crossing: x of the cross street's centre line (0 = at the sensor)")
    max_range: float = Field(50.0, gt=0, description="keep points within this distance of the sensor (m)")

    @model_validator(mode="after")
    def _ranges(self) -> LayoutConfig:
        for name in ("setback", "facade_height", "seen_height", "lot_length", "pole_spacing", "pole_height"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name}: need 0 <= low <= high, got ({lo}, {hi})")
        if self.lot_length[0] <= 0 or self.pole_spacing[0] <= 0:
            raise ValueError("lot_length and pole_spacing must be positive")
        return self

    @property
    def z_walk(self) -> float:
        return self.ground_z + self.curb

    @property
    def kerb(self) -> float:
        """Distance from the centre line to the curb (road half-width + parking)."""
        return 0.5 * self.road_width + self.parking_width

    @property
    def frontage(self) -> float:
        """Distance from the centre line to the back of the sidewalk."""
        return self.kerb + self.sidewalk_width


@dataclass(frozen=True)
class Layout:
    """Road centre lines in the sensor frame: each ``(K, 2)`` float64, vertices in driving order."""

    name: str
    roads: tuple[np.ndarray, ...]


# ----------------------------------------------------------------------------- layouts
def named_layout(name: str, cfg: LayoutConfig = LayoutConfig()) -> Layout:
    """``straight``, ``turn`` or ``crossing`` (see the module docstring)."""
    c, e = cfg.lane_offset, EXTENT
    if name == "straight":
        return Layout(name, (np.array([[-e, c], [e, c]]),))
    if name == "crossing":
        return Layout(name, (np.array([[-e, c], [e, c]]), np.array([[cfg.crossing_x, -e], [cfg.crossing_x, e]])))
    if name == "turn":
        r, x0 = cfg.turn_radius, cfg.turn_start
        phi = np.linspace(0.0, 0.5 * np.pi, max(8, int(np.ceil(0.5 * np.pi * r / SPACING))))
        arc = np.c_[x0 + r * np.sin(phi), c + r * (1.0 - np.cos(phi))]
        end = np.array([[x0 + r, max(e, c + r + 1.0)]])
        return Layout(name, (np.vstack([[[min(-e, x0 - 1.0), c]], arc, end]),))
    raise ValueError(f"unknown layout {name!r}; use one of {', '.join(LAYOUT_NAMES)} or a polyline file")


def read_layout_file(path: str | Path, cfg: LayoutConfig = LayoutConfig()) -> Layout:
    """The roads of a polyline file (format in the module docstring); one :class:`DataError` naming the file,
    the line and the problem for anything else."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, f"no such layout file (use {', '.join(LAYOUT_NAMES)} or a polyline file)")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise DataError(path, "not a text file (a layout file holds one 'x y' vertex per line)") from None
    roads: list[list[tuple[float, float]]] = [[]]
    starts: list[int] = [0]
    for no, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            if raw.strip() == "" and roads[-1]:
                roads.append([])
                starts.append(no + 1)
            continue
        parts = line.replace(",", " ").split()
        try:
            xy = tuple(float(p) for p in parts)
        except ValueError:
            xy = ()
        if len(xy) != 2:
            raise DataError(path, f"line {no}: expected two numbers 'x y' (metres), got {raw.strip()!r}")
        if not all(math.isfinite(v) for v in xy):
            raise DataError(path, f"line {no}: non-finite coordinate in {raw.strip()!r}")
        if not roads[-1]:
            starts[-1] = no
        if roads[-1] and roads[-1][-1] == xy:
            raise DataError(path, f"line {no}: repeats the previous vertex {xy}")
        roads[-1].append(xy)  # type: ignore[arg-type]
    kept = [(r, s) for r, s in zip(roads, starts, strict=True) if r]
    if not kept:
        raise DataError(path, "no road: a layout file holds one 'x y' vertex per line")
    for r, s in kept:
        if len(r) < 2:
            raise DataError(path, f"line {s}: a road needs at least two vertices, this one has one")
    out = Layout(path.name, tuple(np.array(r, np.float64) for r, _ in kept))
    near = min(_Line(r).distance(np.zeros((1, 2)))[0] for r in out.roads)
    if near > cfg.max_range:
        raise DataError(path, f"no road comes within {cfg.max_range:g} m of the sensor (the nearest centre line "
                              f"is {near:.1f} m away; coordinates are metres in the sensor frame)")
    return out


def layout_from(spec: str | Path, cfg: LayoutConfig = LayoutConfig()) -> Layout:
    """A named layout, or the layout file ``spec``."""
    if str(spec) in LAYOUT_NAMES:
        return named_layout(str(spec), cfg)
    return read_layout_file(spec, cfg)


# ----------------------------------------------------------------------------- centre lines
class _Line:
    """A centre line densified to :data:`SPACING`: vertices, unit tangents, arc length, a KD-tree."""

    def __init__(self, vertices: np.ndarray):
        from scipy.spatial import cKDTree

        v = np.asarray(vertices, np.float64)
        seg = np.diff(v, axis=0)
        length = np.linalg.norm(seg, axis=1)
        pts, tan, s = [], [], []
        s0 = 0.0
        for a, d, n in zip(v[:-1], seg, length, strict=True):
            if n <= 0:
                continue
            k = max(1, int(np.ceil(n / SPACING)))
            f = np.arange(k) / k
            pts.append(a + f[:, None] * d)
            tan.append(np.broadcast_to(d / n, (k, 2)))
            s.append(s0 + f * n)
            s0 += n
        pts.append(v[-1:])
        tan.append(tan[-1][-1:])
        s.append(np.array([s0]))
        self.vertices = np.concatenate(pts)
        self.tangent = np.concatenate(tan)
        self.normal = np.c_[-self.tangent[:, 1], self.tangent[:, 0]]  # to the left
        self.s = np.concatenate(s)
        self.length = s0
        self.tree = cKDTree(self.vertices)

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(distance, arc length, side: +1 left / -1 right) of each point to the line."""
        dist, k = self.tree.query(np.asarray(xy, np.float64).reshape(-1, 2))
        off = xy - self.vertices[k]
        side = np.where((off * self.normal[k]).sum(axis=1) >= 0, 1, -1)
        return dist, self.s[k], side

    def distance(self, xy: np.ndarray) -> np.ndarray:
        return self.tree.query(np.asarray(xy, np.float64).reshape(-1, 2))[0]

    def at(self, s: np.ndarray, d: np.ndarray | float) -> np.ndarray:
        """xy at arc length ``s`` (linear between vertices), ``d`` metres to the left."""
        s = np.clip(np.asarray(s, np.float64), 0.0, self.length)
        k = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 1)
        base = self.vertices[k] + (s - self.s[k])[..., None] * self.tangent[k]
        return base + np.asarray(d, np.float64)[..., None] * self.normal[k]

    def heading(self, s: np.ndarray) -> np.ndarray:
        k = np.clip(np.searchsorted(self.s, np.asarray(s, np.float64), side="right") - 1, 0, len(self.s) - 1)
        return np.arctan2(self.tangent[k, 1], self.tangent[k, 0])


@dataclass(frozen=True)
class _Lot:
    s0: float
    s1: float
    front: float  # 0: open terrain; else the façade's distance from the centre line
    height: float  # the sampled (seen) height


def _lots(line: _Line, cfg: LayoutConfig, rng: np.random.Generator) -> list[_Lot]:
    """Lots along one side of a road, as the synthetic world lays them out (with occasional gaps)."""
    lots, s = [], -rng.uniform(0.0, cfg.lot_length[1])
    while s < line.length:
        n = rng.uniform(*cfg.lot_length)
        built = rng.random() < cfg.building_prob
        front = cfg.frontage + rng.uniform(*cfg.setback) if built else 0.0
        height = min(rng.uniform(*cfg.facade_height), rng.uniform(*cfg.seen_height))
        lots.append(_Lot(s, s + n, front, height if built else 0.0))
        s += n + (rng.uniform(0.5, 4.0) if rng.random() < 0.5 else 0.0)
    return lots


def _lot_front(lots: list[_Lot], s: np.ndarray) -> np.ndarray:
    """Façade distance at arc lengths ``s`` (inf where the lot is open or between lots)."""
    starts = np.array([lot.s0 for lot in lots])
    k = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(lots) - 1)
    front = np.array([lot.front if lot.front > 0 else np.inf for lot in lots])[k]
    inside = s < np.array([lot.s1 for lot in lots])[k]
    return np.where(inside, front, np.inf)


# ----------------------------------------------------------------------------- surfaces
class _Street:
    """The roads of a layout with their random furniture (lots, poles, cars) drawn once."""

    def __init__(self, layout: Layout, cfg: LayoutConfig, rng: np.random.Generator):
        self.cfg = cfg
        self.lines = [_Line(r) for r in layout.roads]
        self.lots = [{side: _lots(line, cfg, rng) for side in (-1, 1)} for line in self.lines]
        self.poles = [self._poles(line, rng) for line in self.lines]
        self.cars = [self._cars(line, rng) for line in self.lines]

    def _poles(self, line: _Line, rng) -> list[tuple[float, int, float]]:
        out = []
        if self.cfg.poles:
            for side in (-1, 1):
                s = rng.uniform(3.0, 15.0)
                while s < line.length:
                    height = min(rng.uniform(*self.cfg.pole_height), rng.uniform(*self.cfg.seen_height))
                    out.append((s, side, height))
                    s += rng.uniform(*self.cfg.pole_spacing)
        return out

    def _cars(self, line: _Line, rng) -> list[tuple[float, int, float, float, float]]:
        out = []
        if self.cfg.cars and self.cfg.parking_width >= 1.7:
            for side in (-1, 1):
                s = rng.uniform(2.0, 6.0)
                while s < line.length:
                    if rng.random() >= self.cfg.car_prob:
                        s += rng.uniform(5.0, 9.0)
                        continue
                    length, width, height = rng.uniform(3.9, 4.7), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.6)
                    out.append((s + 0.5 * length, side, length, min(width, self.cfg.parking_width), height))
                    s += length + rng.uniform(0.8, 6.0)
        return out

    def nearest(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(road index, distance, arc length, side) of each point's nearest road."""
        proj = [line.project(xy) for line in self.lines]
        dist = np.stack([p[0] for p in proj])
        road = np.argmin(dist, axis=0)
        pick = (road, np.arange(len(road)))
        return road, dist[pick], np.stack([p[1] for p in proj])[pick], np.stack([p[2] for p in proj])[pick]

    def min_distance(self, xy: np.ndarray) -> np.ndarray:
        return np.min([line.distance(xy) for line in self.lines], axis=0)

    def front_at(self, road: np.ndarray, s: np.ndarray, side: np.ndarray) -> np.ndarray:
        """Façade distance of each point's lot (inf: open)."""
        out = np.full(len(road), np.inf)
        for r in range(len(self.lines)):
            for sd in (-1, 1):
                m = (road == r) & (side == sd)
                if m.any():
                    out[m] = _lot_front(self.lots[r][sd], s[m])
        return out


def _disc(n: int, radius: float, rng) -> np.ndarray:
    theta = rng.uniform(0.0, 2 * np.pi, n)
    r = radius * np.sqrt(rng.uniform(0.0, 1.0, n))
    return np.c_[r * np.cos(theta), r * np.sin(theta)]


def _ground(st: _Street, density: float, rng) -> tuple[np.ndarray, np.ndarray]:
    cfg = st.cfg
    xy = _disc(rng.poisson(density * np.pi * cfg.max_range ** 2), cfg.max_range, rng)
    road, dist, s, side = st.nearest(xy)
    keep = (dist < st.front_at(road, s, side)) & (dist <= cfg.frontage + cfg.terrain_depth)  # none in a building
    label = np.select([dist <= 0.5 * cfg.road_width, dist <= cfg.kerb, dist <= cfg.frontage],
                      [ROAD, PARKING, SIDEWALK], TERRAIN)
    z = np.where(dist <= cfg.kerb, cfg.ground_z, cfg.z_walk)
    return np.c_[xy, z][keep], label[keep]


def _curbs(st: _Street, density: float, rng) -> tuple[np.ndarray, np.ndarray]:
    cfg, parts = st.cfg, []
    for r, line in enumerate(st.lines):
        for side in (-1, 1):
            n = rng.poisson(density * line.length * cfg.curb)
            s = rng.uniform(0.0, line.length, n)
            xy = line.at(s, side * cfg.kerb)
            z = rng.uniform(cfg.ground_z, cfg.z_walk, n)
            own = st.nearest(xy)[0] == r
            parts.append(np.c_[xy, z][own & (st.min_distance(xy) >= cfg.kerb - 0.05)])
    pts = np.concatenate(parts) if parts else np.zeros((0, 3))
    return pts, np.full(len(pts), SIDEWALK)


def _facades(st: _Street, density: float, rng) -> tuple[np.ndarray, np.ndarray]:
    cfg, parts = st.cfg, []
    for r, line in enumerate(st.lines):
        for side in (-1, 1):
            for lot in st.lots[r][side]:
                s0, s1 = max(lot.s0, 0.0), min(lot.s1, line.length)
                if lot.front <= 0 or s1 <= s0:
                    continue
                n = rng.poisson(density * (s1 - s0) * lot.height)
                s = rng.uniform(s0, s1, n)
                xy = line.at(s, side * lot.front)
                z = rng.uniform(cfg.z_walk, cfg.z_walk + lot.height, n)
                # the wall stands where this road is the nearest and no other street runs in front of it
                ok = (st.nearest(xy)[0] == r) & (st.min_distance(xy) >= lot.front - 0.05)
                parts.append(np.c_[xy, z][ok])
    pts = np.concatenate(parts) if parts else np.zeros((0, 3))
    return pts, np.full(len(pts), BUILDING)


def _poles(st: _Street, density: float, rng) -> tuple[np.ndarray, np.ndarray]:
    cfg, parts, radius = st.cfg, [], 0.09
    for r, line in enumerate(st.lines):
        for s, side, height in st.poles[r]:
            base = line.at(np.array([s]), side * (cfg.kerb + 0.35))
            if st.nearest(base)[0][0] != r or st.min_distance(base)[0] < cfg.kerb + 0.3:
                continue  # in a junction
            n = max(1, rng.poisson(density * 2 * np.pi * radius * height))
            a = rng.uniform(0.0, 2 * np.pi, n)
            parts.append(np.c_[base[0, 0] + radius * np.cos(a), base[0, 1] + radius * np.sin(a),
                               rng.uniform(cfg.z_walk, cfg.z_walk + height, n)])
    pts = np.concatenate(parts) if parts else np.zeros((0, 3))
    return pts, np.full(len(pts), POLE)


def _car_boxes(st: _Street) -> list[tuple[np.ndarray, float, float, float, float]]:
    """(centre xy, heading, length, width, height) of the parked cars outside any junction."""
    cfg, out = st.cfg, []
    for r, line in enumerate(st.lines):
        for s, side, length, width, height in st.cars[r]:
            if s + 0.5 * length > line.length:
                continue
            centre = line.at(np.array([s]), side * (0.5 * cfg.road_width + 0.5 * cfg.parking_width))
            heading = float(line.heading(np.array([s]))[0])
            corners = _box_corners(centre[0], heading, length, width)
            road = st.nearest(corners)[0]
            if (road == r).all() and (st.min_distance(corners) > 0.5 * cfg.road_width).all():
                out.append((centre[0], heading, length, width, height))
    return out


def _box_corners(centre: np.ndarray, heading: float, length: float, width: float) -> np.ndarray:
    c, s = math.cos(heading), math.sin(heading)
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [0.5 * length, 0.5 * width]
    return centre + local @ np.array([[c, s], [-s, c]])


def _cars(st: _Street, density: float, rng) -> tuple[np.ndarray, np.ndarray]:
    z0, parts = st.cfg.ground_z, []
    for centre, heading, length, width, height in _car_boxes(st):
        faces = [(length * width, "top"), (length * height, "y+"), (length * height, "y-"),
                 (width * height, "x+"), (width * height, "x-")]
        for area, face in faces:
            n = rng.poisson(density * area)
            u, v = rng.uniform(-0.5, 0.5, n), rng.uniform(0.0, 1.0, n)
            if face == "top":
                local = np.c_[u * length, rng.uniform(-0.5, 0.5, n) * width, np.full(n, height)]
            elif face[0] == "y":
                local = np.c_[u * length, np.full(n, (0.5 if face == "y+" else -0.5) * width), v * height]
            else:
                local = np.c_[np.full(n, (0.5 if face == "x+" else -0.5) * length), u * width, v * height]
            c, s = math.cos(heading), math.sin(heading)
            parts.append(np.c_[centre[0] + c * local[:, 0] - s * local[:, 1],
                               centre[1] + s * local[:, 0] + c * local[:, 1], z0 + local[:, 2]])
    pts = np.concatenate(parts) if parts else np.zeros((0, 3))
    return pts, np.full(len(pts), CAR)


def _under_cars(st: _Street, xy: np.ndarray) -> np.ndarray:
    """Points of the ground below a parked car (hidden by it)."""
    hidden = np.zeros(len(xy), bool)
    for centre, heading, length, width, _ in _car_boxes(st):
        c, s = math.cos(heading), math.sin(heading)
        d = xy - centre
        along, across = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
        hidden |= (np.abs(along) < 0.5 * length) & (np.abs(across) < 0.5 * width)
    return hidden


def layout_points(layout: Layout, cfg: LayoutConfig, density: float, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Every surface of the layout sampled uniformly by area, ``density`` points per m², within
    ``cfg.max_range`` of the sensor: (M, 3) float32 xyz and (M,) uint32 raw SemanticKITTI labels."""
    if density <= 0:
        raise ValueError(f"density must be positive, got {density}")
    st = _Street(layout, cfg, rng)
    g, gl = _ground(st, density, rng)
    keep = ~_under_cars(st, g[:, :2])
    parts = [(g[keep], gl[keep]), _curbs(st, density, rng), _facades(st, density, rng), _poles(st, density, rng),
             _cars(st, density, rng)]
    xyz = np.concatenate([p for p, _ in parts]).astype(np.float64)
    labels = np.concatenate([lab for _, lab in parts]).astype(np.uint32)
    inside = np.linalg.norm(xyz, axis=1) < cfg.max_range
    return np.ascontiguousarray(xyz[inside], np.float32), labels[inside]


def default_density(n_unique: int, cfg: LayoutConfig, oversample: float = 10.0) -> float:
    """Points per m² that give about ``oversample`` candidates per start point on the ground disc alone."""
    return oversample * n_unique / (np.pi * cfg.max_range ** 2)


def layout_start_cloud(layout: Layout, cfg: LayoutConfig, n_unique: int, duplication: int,
                       rng: np.random.Generator, density: float | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The generation's start cloud: the farthest-point sample of :func:`layout_points` to ``n_unique``
    points (start at the point nearest the sensor), repeated ``duplication`` times (``(n_unique *
    duplication, 3)`` float32, the unique points first), and the labels of the ``n_unique`` points."""
    if n_unique < 1 or duplication < 1:
        raise ValueError(f"need n_unique >= 1 and duplication >= 1, got {n_unique}, {duplication}")
    xyz, labels = layout_points(layout, cfg, density or default_density(n_unique, cfg), rng)
    if len(xyz) == 0:
        raise ValueError("the layout has no surface within range of the sensor")
    start = int(np.argmin(np.linalg.norm(xyz, axis=1)))
    idx = farthest_point_indices(xyz, n_unique, start=start)
    if len(idx) < n_unique:
        idx = np.resize(idx, n_unique)
    return np.ascontiguousarray(np.tile(xyz[idx], (duplication, 1))), labels[idx]
