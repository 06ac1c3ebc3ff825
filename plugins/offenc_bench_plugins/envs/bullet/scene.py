"""Static 3D scene of the ``bullet`` env: a route's barriers and roadside objects as meshes.

The road follows :class:`~offenc_bench.route_env.road.RouteGeometry` (the route's Hermite centre line)
with the cross-section of a :class:`~offenc_bench.route_env.road.RoadLayout`, so what the camera sees
is exactly where the env's Frenet logic puts lanes, markings and barriers. The flat ground (asphalt,
markings: dashed between lanes, :data:`DASH_LENGTH` m of paint every :data:`DASH_PERIOD` m like the
``highway`` env, solid edge lines, shoulders, verge) is painted per pixel by
:mod:`offenc_bench_plugins.envs.bullet.ground`; this module builds what stands on it. The route is cut
into :data:`CHUNK_LENGTH` m chunks so a renderer can stream them in and out around the car; a chunk is

* one ``props`` mesh: concrete barriers (inner faces ``barrier_offset`` from the centre,
  :data:`BARRIER_HEIGHT` high) and roadside lamp posts, trees and buildings beyond the verge;
* :attr:`Chunk.parked`: the poses of cars parked on the verge behind the barriers (the renderer gives
  each its own body, so every parked car has its own segmentation id).

Meshes have UVs into the texture atlas of :mod:`offenc_bench_plugins.envs.bullet.look` and per-face
normals; triangles wind counter-clockwise seen from outside (TinyRenderer's front faces). Routes cross
and revisit themselves (CARLA towns): where another pass of the route's road lies the barriers are left
out, and roadside objects and parked cars are only placed clear of every pass. Placement is drawn from a
stream seeded by the route and the chunk index, so a chunk is the same whenever it is built.
"""

from __future__ import annotations

import itertools
import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from offenc_bench.route_env.road import RoadLayout, RouteGeometry
from offenc_bench_plugins.envs.bullet.look import CROWNS, FACADES, PARKED, region_uv

CHUNK_LENGTH = 20.0  # m of route per chunk
MAX_SEGMENT = 4.0  # m between cross-sections on straights
MAX_TURN = math.radians(4.0)  # heading change between cross-sections in bends
DASH_LENGTH = 3.0
DASH_PERIOD = 9.0
MARKING_WIDTH = 0.15
BARRIER_HEIGHT = 0.8
VERGE_WIDTH = 6.0  # m of verge behind the barrier
ROADSIDE_REACH = 31.0  # m beyond the barriers' outer faces that roadside objects can reach
#: Vehicle size (m), as highway-env's (and so the ``highway`` env's) cars.
CAR_LENGTH, CAR_WIDTH, CAR_HEIGHT = 5.0, 2.0, 1.5
PARTS = ("props",)


class MeshBuilder:
    """Collects triangles with UVs and flat normals for one pybullet visual shape."""

    def __init__(self) -> None:
        self.vertices: list[tuple[float, float, float]] = []
        self.uvs: list[tuple[float, float]] = []
        self.normals: list[tuple[float, float, float]] = []
        self.indices: list[int] = []

    def __len__(self) -> int:
        return len(self.indices) // 3

    def quad(self, corners: np.ndarray, region: str, outward: Sequence[float] | None = None) -> None:
        """A planar quad ``(4, 3)`` in order around its edge; UVs span ``region``.

        The quad is turned to face ``outward`` (default: up), so callers need not mind the winding.
        """
        p = [tuple(map(float, q)) for q in corners]
        n = _cross(_sub(p[1], p[0]), _sub(p[3], p[0]))
        ox, oy, oz = outward if outward is not None else (0.0, 0.0, 1.0)
        uv_order = ((0, 0), (1, 0), (1, 1), (0, 1))
        if n[0] * ox + n[1] * oy + n[2] * oz < 0:
            p, n, uv_order = p[::-1], (-n[0], -n[1], -n[2]), uv_order[::-1]
        self._emit(p, uv_order, n, region, (0, 1, 2, 0, 2, 3))

    def triangle(self, corners: np.ndarray, region: str, outward: Sequence[float]) -> None:
        """A triangle ``(3, 3)`` facing ``outward``."""
        p = [tuple(map(float, q)) for q in corners]
        n = _cross(_sub(p[1], p[0]), _sub(p[2], p[0]))
        uv_order = ((0, 0), (1, 0), (0.5, 1))
        if n[0] * outward[0] + n[1] * outward[1] + n[2] * outward[2] < 0:
            p, n, uv_order = p[::-1], (-n[0], -n[1], -n[2]), uv_order[::-1]
        self._emit(p, uv_order, n, region, (0, 1, 2))

    def _emit(self, points: list, uv_order: Sequence, n: tuple, region: str, tris: tuple[int, ...]) -> None:
        norm = math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
        if norm < 1e-9:  # degenerate (a folded strip inside a tight bend): nothing to draw
            return
        n = (n[0] / norm, n[1] / norm, n[2] / norm)
        u0, v0, u1, v1 = region_uv(region)
        base = len(self.vertices)
        self.vertices += points
        self.uvs += [(u0 + a * (u1 - u0), v0 + b * (v1 - v0)) for a, b in uv_order]
        self.normals += [n] * len(points)
        self.indices += [base + i for i in tris]

    def box(
        self,
        centre: tuple[float, float, float],
        yaw: float,
        half: tuple[float, float, float],
        sides: str | tuple[str, str, str, str],
        top: str | None = None,
    ) -> None:
        """An upright box turned by ``yaw``: four side faces (front, left, back, right) and a top."""
        c, s = math.cos(yaw), math.sin(yaw)
        cx, cy, cz = centre
        hx, hy, hz = half
        sides = (sides,) * 4 if isinstance(sides, str) else sides

        def corner(fx: float, fy: float, fz: float) -> np.ndarray:
            return np.array([cx + fx * hx * c - fy * hy * s, cy + fx * hx * s + fy * hy * c, cz + fz * hz])

        faces = (((1, -1), (1, 1)), ((1, 1), (-1, 1)), ((-1, 1), (-1, -1)), ((-1, -1), (1, -1)))
        for region, (a, b) in zip(sides, faces, strict=True):
            quad = [corner(*a, -1), corner(*b, -1), corner(*b, 1), corner(*a, 1)]
            mid = (corner(*a, 0) + corner(*b, 0)) / 2
            self.quad(quad, region, mid - np.array([cx, cy, cz]))
        if top is not None:
            self.quad([corner(-1, -1, 1), corner(1, -1, 1), corner(1, 1, 1), corner(-1, 1, 1)], top)

    def arrays(self) -> dict[str, list]:
        """Keyword arguments for ``createVisualShape(GEOM_MESH, ...)``."""
        return {"vertices": self.vertices, "indices": self.indices, "uvs": self.uvs, "normals": self.normals}


@dataclass
class Chunk:
    """One stretch of the route's scene: its meshes and a bounding circle for culling."""

    index: int
    s0: float
    s1: float
    meshes: dict[str, MeshBuilder]
    parked: list[tuple[float, float, float, int]] = field(default_factory=list)  # x, y, heading, paint
    centre: tuple[float, float] = (0.0, 0.0)
    radius: float = 0.0


class RouteScene:
    """All chunks of one route, built lazily (a chunk's meshes the first time a camera comes near).

    ``centres`` and ``radii`` ``(N, 2)``, ``(N,)`` bound each chunk for culling: a conservative circle
    until the chunk is built, its exact bounding circle after.
    """

    def __init__(self, builder: SceneBuilder) -> None:
        self.builder = builder
        length = builder.g.length
        self.count = max(1, math.ceil(length / CHUNK_LENGTH))
        self.edges = np.linspace(0.0, length, self.count + 1)
        mids = (self.edges[:-1] + self.edges[1:]) / 2
        self.centres = np.array([builder.g.position(float(s), 0.0) for s in mids])
        bound = math.hypot(CHUNK_LENGTH / 2 + 17.0, builder.outer + ROADSIDE_REACH)
        self.radii = np.full(self.count, bound)
        self._chunks: dict[int, Chunk] = {}

    def chunk(self, index: int) -> Chunk:
        """Chunk ``index`` (built on first use; the same meshes whatever the order of use)."""
        chunk = self._chunks.get(index)
        if chunk is None:
            chunk = self.builder.chunk(index, float(self.edges[index]), float(self.edges[index + 1]))
            self._chunks[index] = chunk
            self.centres[index], self.radii[index] = chunk.centre, chunk.radius
        return chunk

    def is_built(self, index: int) -> bool:
        return index in self._chunks


class SceneBuilder:
    """Builds the :class:`RouteScene` of a route for a road layout (deterministic per route id).

    Args:
        geometry: the route's geometry.
        layout: lanes, shoulder and barrier.
        route_key: seeds the placement of roadside objects and parked cars (the route id).
        roadside: roadside objects per 10 m of each side, on average.
        parked: parked cars per 100 m of each side, on average.
    """

    def __init__(
        self, geometry: RouteGeometry, layout: RoadLayout, route_key: str, roadside: float, parked: float
    ) -> None:
        self.g, self.layout = geometry, layout
        self.seed = zlib.crc32(route_key.encode())
        self.rng = np.random.default_rng(self.seed)
        self.roadside, self.parked = roadside, parked
        self.outer = layout.barrier_offset + layout.barrier_width  # outer face of the barriers

    # -- queries -------------------------------------------------------------------------------------------

    def _frames(self, s0: float, s1: float) -> np.ndarray:
        """Cross-sections ``(K, 3)`` (s, x, y, heading as columns 0-3) from ``s0`` to ``s1``."""
        out, s = [s0], s0
        while s < s1 - 1e-6:
            h0 = self.g.heading_at(s)
            step = MAX_SEGMENT
            # Shorter steps in bends, so the barrier and the lanes stay smooth.
            while (
                step > 0.5 and abs(math.remainder(self.g.heading_at(s + step) - h0, 2 * math.pi)) > MAX_TURN
            ):
                step /= 2
            s = min(s + step, s1)
            out.append(s)
        return np.array([(s, *self.g.frame(s)) for s in out])

    def _point(self, frame: np.ndarray, d: float, z: float = 0.0) -> np.ndarray:
        _, x, y, h = frame
        return np.array((x - d * math.sin(h), y + d * math.cos(h), z))

    def _on_other_pass(self, x: float, y: float, s_own: float, margin: float = 0.0) -> bool:
        """True when ``(x, y)`` lies on the road of another pass of the route (a crossing or revisit)."""
        s, d = self.g.project(x, y)
        own = abs(s - s_own) < 2 * abs(d) + 8.0
        return not own and abs(d) < self.layout.barrier_offset + margin

    def _clear_of_roads(self, points: np.ndarray) -> bool:
        """True when every point ``(K, 2)`` is beyond all barriers of every pass, with a margin."""
        limit = self.outer + 0.5
        return all(abs(self.g.project(float(x), float(y))[1]) > limit for x, y in points)

    # -- chunks --------------------------------------------------------------------------------------------

    def build(self) -> RouteScene:
        """The route's scene; chunks are built when first asked for."""
        return RouteScene(self)

    def chunk(self, index: int, s0: float, s1: float) -> Chunk:
        """The meshes of the route from ``s0`` to ``s1``; objects are drawn from a per-chunk stream."""
        self.rng = np.random.default_rng([self.seed, index])
        meshes = {part: MeshBuilder() for part in PARTS}
        frames = self._frames(s0, s1)
        self._barriers(frames, meshes["props"])
        parked: list[tuple[float, float, float, int]] = []
        self._roadside(s0, s1, meshes["props"], parked)
        points = [v[:2] for m in meshes.values() for v in m.vertices] + [p[:2] for p in parked]
        points = np.array(points).reshape(-1, 2)
        chunk = Chunk(index, s0, s1, meshes, parked)
        if len(points):
            lo, hi = points.min(axis=0), points.max(axis=0)
            centre = (lo + hi) / 2
            chunk.centre = (float(centre[0]), float(centre[1]))
            chunk.radius = float(np.sqrt(((points - centre) ** 2).sum(axis=1)).max())
        return chunk

    def _barriers(self, frames: np.ndarray, props: MeshBuilder) -> None:
        """Concrete barriers on both sides: inner face and top (the road never sees the outer face)."""
        inner, outer = self.layout.barrier_offset, self.outer
        h = BARRIER_HEIGHT
        for side in (1.0, -1.0):
            for a, b in itertools.pairwise(frames):
                mid = self._point((a + b) / 2, side * (inner + outer) / 2)
                if self._on_other_pass(mid[0], mid[1], a[0], margin=0.5):
                    continue
                towards_road = self._point(a, 0.0) - self._point(a, side)
                pa, pb = self._point(a, side * inner), self._point(b, side * inner)
                qa, qb = self._point(a, side * outer), self._point(b, side * outer)
                up = np.array([0.0, 0.0, h])
                props.quad([pa, pb, pb + up, pa + up], "barrier", towards_road)
                props.quad([pa + up, pb + up, qb + up, qa + up], "barrier_top")

    def _roadside(self, s0: float, s1: float, props: MeshBuilder, parked: list) -> None:
        """Lamp posts, trees and buildings beside the verge, and parked cars on it."""
        rng = self.rng
        e = self.outer
        for side in (1.0, -1.0):
            # Objects: on average `roadside` per 10 m, as (kind, s) draws.
            if self.roadside > 0:
                s = s0 + float(rng.exponential(10.0 / self.roadside))
                while s < s1:
                    kind = rng.choice(["lamp", "tree", "tree", "building", "building"])
                    self._object(str(kind), s, side, e, props)
                    s += float(rng.exponential(10.0 / self.roadside)) + 2.0
            if self.parked > 0:
                s = s0 + float(rng.exponential(100.0 / self.parked))
                while s < s1:
                    x, y, h = self.g.pose(s, side * (e + 2.2))
                    heading = h + (0.0 if side > 0 else math.pi) * float(rng.integers(2))
                    footprint = _rectangle(x, y, heading, CAR_LENGTH / 2 + 0.3, CAR_WIDTH / 2 + 0.3)
                    if self._clear_of_roads(footprint):
                        parked.append((x, y, heading, int(rng.integers(len(PARKED)))))
                    s += CAR_LENGTH + 1.0 + float(rng.exponential(100.0 / self.parked))

    def _object(self, kind: str, s: float, side: float, e: float, props: MeshBuilder) -> None:
        rng = self.rng
        if kind == "lamp":
            x, y, h = self.g.pose(s, side * (e + 0.4))
            if not self._clear_of_roads(np.array([[x, y]])):
                return
            height = float(rng.uniform(5.5, 8.0))
            props.box((x, y, height / 2), h, (0.1, 0.1, height / 2), "pole", "pole")
            # The arm reaches over the shoulder towards the road.
            ax, ay, _ = self.g.pose(s, side * (e - 0.6))
            props.box(
                ((x + ax) / 2, (y + ay) / 2, height), h + math.pi / 2, (0.55, 0.08, 0.06), "pole", "pole"
            )
            props.box((ax, ay, height - 0.1), h, (0.35, 0.18, 0.08), "lamp", "pole")
        elif kind == "tree":
            d = e + float(rng.uniform(4.0, 8.0))
            x, y, h = self.g.pose(s, side * d)
            radius = float(rng.uniform(1.2, 2.6))
            if not self._clear_of_roads(_rectangle(x, y, h, radius, radius)):
                return
            trunk = float(rng.uniform(1.5, 3.0))
            props.box((x, y, trunk / 2), h, (0.18, 0.18, trunk / 2), "trunk")
            crown = CROWNS[int(rng.integers(len(CROWNS)))]
            _bipyramid(
                props, (x, y, trunk + radius), radius, float(rng.uniform(1.0, 1.8)) * radius, crown, rng
            )
        else:
            depth = float(rng.uniform(6.0, 14.0))
            width = float(rng.uniform(6.0, 16.0))
            d = e + float(rng.uniform(9.0, 16.0)) + depth / 2
            x, y, h = self.g.pose(s + width / 2, side * d)
            if not self._clear_of_roads(_rectangle(x, y, h, width / 2, depth / 2)):
                return
            height = float(rng.uniform(4.0, 22.0))
            facade = FACADES[int(rng.integers(len(FACADES)))]
            props.box((x, y, height / 2), h, (width / 2, depth / 2, height / 2), facade, "roof")


def _sub(a: tuple, b: tuple) -> tuple[float, float, float]:
    return a[0] - b[0], a[1] - b[1], a[2] - b[2]


def _cross(a: tuple, b: tuple) -> tuple[float, float, float]:
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]


def _rectangle(x: float, y: float, heading: float, half_length: float, half_width: float) -> np.ndarray:
    """Corners ``(4, 2)`` of an oriented rectangle, plus its centre as a fifth point."""
    c, s = math.cos(heading), math.sin(heading)
    pts = [
        (x + a * half_length * c - b * half_width * s, y + a * half_length * s + b * half_width * c)
        for a, b in ((1, 1), (1, -1), (-1, -1), (-1, 1), (0, 0))
    ]
    return np.array(pts)


def _bipyramid(
    mesh: MeshBuilder,
    centre: tuple[float, float, float],
    radius: float,
    height: float,
    region: str,
    rng: np.random.Generator,
) -> None:
    """A low-poly tree crown: six sides, pointed at top and bottom."""
    cx, cy, cz = centre
    turn = float(rng.uniform(0, math.pi))
    ring = [
        np.array(
            [
                cx + radius * math.cos(turn + k * math.pi / 3),
                cy + radius * math.sin(turn + k * math.pi / 3),
                cz,
            ]
        )
        for k in range(6)
    ]
    top, bottom = np.array([cx, cy, cz + height * 0.6]), np.array([cx, cy, cz - height * 0.4])
    middle = np.array(centre)
    for k in range(6):
        a, b = ring[k], ring[(k + 1) % 6]
        mesh.triangle([a, b, top], region, (a + b + top) / 3 - middle)
        mesh.triangle([b, a, bottom], region, (a + b + bottom) / 3 - middle)


def car_mesh(
    mesh: MeshBuilder, xy: tuple[float, float] = (0.0, 0.0), heading: float = 0.0, paint: str = "car_paint"
) -> None:
    """A low-poly car (body, cabin with windows, wheels) standing on the ground, centred at ``xy``."""
    x, y = xy
    c, s = math.cos(heading), math.sin(heading)

    def at(fx: float, fy: float) -> tuple[float, float]:
        return x + fx * c - fy * s, y + fx * s + fy * c

    hl, hw = CAR_LENGTH / 2, CAR_WIDTH / 2
    mesh.box((*at(0.0, 0.0), 0.65), heading, (hl, hw, 0.35), paint, paint)  # body: 0.3-1.0 m
    glass = ("car_glass", "car_glass", "car_glass", "car_glass")
    mesh.box((*at(-0.3, 0.0), 1.25), heading, (1.3, hw - 0.12, 0.25), glass, paint)  # cabin: 1.0-1.5 m
    for fx in (hl - 1.0, -hl + 1.0):  # an axle of wheels, seen from the sides, front and back
        mesh.box((*at(fx, 0.0), 0.3), heading, (0.35, hw + 0.02, 0.3), "car_tyre")
