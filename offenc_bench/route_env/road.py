"""Lane geometry for the ``highway`` env: a route's centre line as the reference line of a multi-lane road.

Every position on the road is described in Frenet coordinates ``(s, d)``: ``s`` is the arc length along
the route's dense centre line (:attr:`offenc_bench.suite.routes.Route.centerline`) and ``d`` the signed lateral
offset, positive to the left of the driving direction. All lanes share ``s``, so vehicles in different
lanes compare positions directly; lane ``k`` is the reference line offset by ``RoadLayout.lane_offsets[k]``
(lane 0 is the rightmost).

Projection onto the reference line is the hot operation. Routes are 2-3 km polylines that cross and even
revisit themselves (CARLA town routes), so there are two kinds:

* :meth:`RouteGeometry.project` is global: a grid built once per route (a nearest-vertex map from a
  Euclidean distance transform) gives the nearest vertex of any point in O(1). The renderer uses its
  vectorised form; where the route passes close to itself each pixel takes the nearer pass, which draws
  both roads.
* :meth:`RouteGeometry.project_near` searches only a window of vertices around a hint (the vertex found at
  the previous step), so a vehicle driving through a crossing or along a revisited stretch keeps its own
  ``s``.

:class:`RouteLane` and :class:`RouteNetwork` expose this geometry through highway-env's
``AbstractLane`` / ``RoadNetwork`` API. highway-env's ``PolyLane`` projects by a linear scan over all its
segments on every call, which costs milliseconds on routes this long.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane, LineType
from highway_env.road.road import LaneIndex, RoadNetwork
from highway_env.utils import get_class_path
from scipy import ndimage

#: Graph nodes of the single road edge every route network has.
ROAD_EDGE = ("route_start", "route_end")

#: At most this many cells in a route's nearest-vertex grid (bigger routes get coarser cells).
MAX_GRID_CELLS = 4_000_000


@dataclass(frozen=True)
class RoadLayout:
    """The cross-section of the road: lanes, the paved shoulder beside the edge lines, the barrier.

    Attributes:
        lanes: number of lanes, all driving in the route's direction.
        lane_width: width of one lane (m).
        shoulder: paved strip between the edge line and the barrier on each side (m).
        barrier_width: width of the barrier drawn beyond the shoulder (m).
    """

    lanes: int = 3
    lane_width: float = 3.5
    shoulder: float = 1.0
    barrier_width: float = 0.5

    @property
    def half_width(self) -> float:
        """Lateral offset of the road edges (the outer lane markings)."""
        return self.lanes * self.lane_width / 2

    @property
    def barrier_offset(self) -> float:
        """Lateral offset of the barriers' inner faces: the footprint reaching it is a collision."""
        return self.half_width + self.shoulder

    @property
    def lane_offsets(self) -> np.ndarray:
        """Lateral offset of each lane's centre, rightmost lane first."""
        return -self.half_width + self.lane_width * (np.arange(self.lanes) + 0.5)

    @property
    def marking_offsets(self) -> np.ndarray:
        """Lateral offset of each marking, rightmost edge first: edges solid, the ones between dashed."""
        return -self.half_width + self.lane_width * np.arange(self.lanes + 1)

    def lane_at(self, d: float) -> int:
        """The lane whose centre is nearest to lateral offset ``d``."""
        k = math.floor((d + self.half_width) / self.lane_width)
        return min(max(k, 0), self.lanes - 1)


class RouteGeometry:
    """A route's dense centre line with Frenet projection ``(x, y) -> (s, d)`` and its inverse.

    Args:
        centerline: ``(M, 3)`` x, y, heading (rad), about 1 m apart.
        arc_length: ``(M,)`` cumulative distance along it, from 0.
        cell: nearest-vertex grid cell size (m); raised when the route's bounding box would need more than
            :data:`MAX_GRID_CELLS` cells.
        pad: margin (m) of the grid around the route's bounding box; points beyond it are clamped to the
            border, which is far from any road.
    """

    def __init__(self, centerline: np.ndarray, arc_length: np.ndarray, cell: float = 1.0, pad: float = 80.0):
        if len(centerline) < 2:
            raise ValueError("a route centre line needs at least two points")
        self.x, self.y, self.heading = (np.ascontiguousarray(c, dtype=np.float64) for c in centerline.T)
        self.s = np.asarray(arc_length, dtype=np.float64)
        self.tx, self.ty = np.cos(self.heading), np.sin(self.heading)
        self.length = float(self.s[-1])
        # Python lists make the scalar queries (one vehicle at a time) several times faster than numpy.
        self._s_list = self.s.tolist()
        self._x_list, self._y_list = self.x.tolist(), self.y.tolist()
        self._tx_list, self._ty_list = self.tx.tolist(), self.ty.tolist()
        self._h_list = self.heading.tolist()
        self._f32 = {name: getattr(self, name).astype(np.float32) for name in ("x", "y", "tx", "ty", "s")}
        self._build_grid(cell, pad)

    # -- nearest-vertex grid -------------------------------------------------------------------------------

    def _build_grid(self, cell: float, pad: float) -> None:
        x0, y0 = self.x.min() - pad, self.y.min() - pad
        span_x, span_y = self.x.max() + pad - x0, self.y.max() + pad - y0
        cell = max(cell, math.sqrt(span_x * span_y / MAX_GRID_CELLS))
        nx, ny = int(span_x / cell) + 1, int(span_y / cell) + 1
        ix = ((self.x - x0) / cell).astype(np.intp)
        iy = ((self.y - y0) / cell).astype(np.intp)
        # int16 halves the grid's memory (a few MB per route) whenever the route has < 32k vertices.
        dtype = np.int16 if len(self.x) < np.iinfo(np.int16).max else np.int32
        labels = np.zeros((ny, nx), dtype=dtype)
        labels[iy, ix] = np.arange(len(self.x), dtype=dtype)
        background = np.ones((ny, nx), dtype=bool)
        background[iy, ix] = False
        # For every cell, the nearest cell holding a vertex: one pass, O(cells).
        nearest = ndimage.distance_transform_edt(background, return_distances=False, return_indices=True)
        self._grid = labels[nearest[0], nearest[1]].ravel()
        self._grid_origin = (x0, y0)
        self._grid_shape = (ny, nx)
        self._inv_cell = 1.0 / cell

    def _grid_vertex(self, x: float, y: float) -> int:
        ny, nx = self._grid_shape
        ix = min(max(int((x - self._grid_origin[0]) * self._inv_cell), 0), nx - 1)
        iy = min(max(int((y - self._grid_origin[1]) * self._inv_cell), 0), ny - 1)
        return int(self._grid[iy * nx + ix])

    # -- projection ----------------------------------------------------------------------------------------

    def _frenet_at_vertex(self, i: int, x: float, y: float) -> tuple[float, float]:
        dx, dy = x - self._x_list[i], y - self._y_list[i]
        tx, ty = self._tx_list[i], self._ty_list[i]
        return self._s_list[i] + dx * tx + dy * ty, dy * tx - dx * ty

    def project(self, x: float, y: float) -> tuple[float, float]:
        """Global projection: ``(s, d)`` relative to the nearest pass of the route (grid lookup)."""
        i = self._grid_vertex(x, y)
        # The grid is cell-accurate; settle on the truly nearest of the neighbouring vertices.
        lo, hi = max(i - 2, 0), min(i + 3, len(self._x_list))
        best = min(range(lo, hi), key=lambda j: (x - self._x_list[j]) ** 2 + (y - self._y_list[j]) ** 2)
        return self._frenet_at_vertex(best, x, y)

    def project_near(
        self, points: np.ndarray, hint: int, window: int = 25
    ) -> tuple[np.ndarray, np.ndarray, int]:
        """Local projection of ``points`` ``(K, 2)`` onto the vertices within ``window`` of index ``hint``.

        Returns ``(s, d, vertex)``: arrays ``(K,)`` and the vertex nearest to the first point, the hint for
        the next call. The window doubles while the nearest vertex sits on its edge (a teleport), so the
        answer is always a local minimum of the distance along the route.
        """
        n = len(self.x)
        px, py = points[:, 0:1], points[:, 1:2]
        while True:
            lo, hi = max(hint - window, 0), min(hint + window + 1, n)
            dx, dy = px - self.x[lo:hi], py - self.y[lo:hi]
            j = np.argmin(dx * dx + dy * dy, axis=1)
            first = int(j[0]) + lo
            at_edge = (first == lo and lo > 0) or (first == hi - 1 and hi < n)
            if not at_edge or window >= n:
                break
            hint, window = first, window * 2
        idx = j + lo
        dx, dy = points[:, 0] - self.x[idx], points[:, 1] - self.y[idx]
        tx, ty = self.tx[idx], self.ty[idx]
        return self.s[idx] + dx * tx + dy * ty, dy * tx - dx * ty, first

    def vertex_at(self, s: float) -> int:
        """Index of the last vertex at or before arc length ``s`` (clamped to the route)."""
        return min(max(bisect.bisect_right(self._s_list, s) - 1, 0), len(self._s_list) - 2)

    def frenet_grid(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised global projection of float32 arrays (the renderer's per-pixel lookup)."""
        ny, nx = self._grid_shape
        ix = ((x - np.float32(self._grid_origin[0])) * np.float32(self._inv_cell)).astype(np.int32)
        iy = ((y - np.float32(self._grid_origin[1])) * np.float32(self._inv_cell)).astype(np.int32)
        np.clip(ix, 0, nx - 1, out=ix)
        np.clip(iy, 0, ny - 1, out=iy)
        # np.take is about twice as fast as fancy indexing for these 1-D gathers.
        i = np.take(self._grid, iy * nx + ix)
        f = self._f32
        dx, dy = x - np.take(f["x"], i), y - np.take(f["y"], i)
        tx, ty = np.take(f["tx"], i), np.take(f["ty"], i)
        return np.take(f["s"], i) + dx * tx + dy * ty, dy * tx - dx * ty

    # -- inverse: (s, d) -> world --------------------------------------------------------------------------

    def frame(self, s: float) -> tuple[float, float, float]:
        """``(x, y, heading)`` of the reference line at arc length ``s``; straight beyond either end."""
        i = self.vertex_at(s)
        s0, s1 = self._s_list[i], self._s_list[i + 1]
        if s <= s0 or s >= s1:  # beyond the ends: extend along the end tangent
            j = i if s <= s0 else i + 1
            ds = s - self._s_list[j]
            x, y = self._x_list[j] + ds * self._tx_list[j], self._y_list[j] + ds * self._ty_list[j]
            return x, y, self._h_list[j]
        f = (s - s0) / (s1 - s0)
        x = self._x_list[i] + f * (self._x_list[i + 1] - self._x_list[i])
        y = self._y_list[i] + f * (self._y_list[i + 1] - self._y_list[i])
        h0 = self._h_list[i]
        dh = (self._h_list[i + 1] - h0 + math.pi) % (2 * math.pi) - math.pi
        return x, y, h0 + f * dh

    def pose(self, s: float, d: float) -> tuple[float, float, float]:
        """``(x, y, heading)`` at Frenet coordinates ``(s, d)``: a point of the lane offset by ``d``."""
        x, y, h = self.frame(s)
        return x - d * math.sin(h), y + d * math.cos(h), h

    def position(self, s: float, d: float) -> np.ndarray:
        """World position of Frenet coordinates ``(s, d)``."""
        x, y, _ = self.pose(s, d)
        return np.array([x, y])

    def heading_at(self, s: float) -> float:
        """Heading (rad) of the reference line at ``s``."""
        return self.frame(s)[2]

    def curvature_ahead(self, s: float, distance: float) -> float:
        """Mean curvature (1/m, positive left) of the reference line over ``[s, s + distance]``: the
        heading change over that stretch divided by ``distance``."""
        turn = (self.heading_at(s + distance) - self.heading_at(s) + math.pi) % (2 * math.pi) - math.pi
        return turn / distance


class RouteLane(AbstractLane):
    """A highway-env lane: the route's reference line offset sideways by ``offset`` metres.

    Its longitudinal coordinate is the reference line's arc length (shared by all lanes of the road).
    """

    def __init__(
        self,
        geometry: RouteGeometry,
        offset: float,
        width: float,
        line_types: tuple[int, int] = (LineType.STRIPED, LineType.STRIPED),
        speed_limit: float | None = None,
        forbidden: bool = False,
        priority: int = 0,
    ) -> None:
        self.geometry = geometry
        self.offset = float(offset)
        self.width = float(width)
        self.line_types = list(line_types)
        self.speed_limit = speed_limit
        self.forbidden = forbidden
        self.priority = priority
        self.length = geometry.length

    def position(self, longitudinal: float, lateral: float) -> np.ndarray:
        return self.geometry.position(longitudinal, self.offset + lateral)

    def local_coordinates(self, position: np.ndarray) -> tuple[float, float]:
        s, d = self.geometry.project(float(position[0]), float(position[1]))
        return s, d - self.offset

    def heading_at(self, longitudinal: float) -> float:
        return self.geometry.heading_at(longitudinal)

    def width_at(self, longitudinal: float) -> float:
        return self.width

    @classmethod
    def from_config(cls, config: dict) -> RouteLane:
        config = dict(config)
        points = np.asarray(config.pop("centerline"), dtype=np.float64)
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points[:, :2], axis=0).T))])
        return cls(RouteGeometry(points, arc), **config)

    def to_config(self) -> dict:
        g = self.geometry
        return {
            "class_path": get_class_path(self.__class__),
            "config": {
                "centerline": np.column_stack([g.x, g.y, g.heading]).tolist(),
                "offset": self.offset,
                "width": self.width,
                "line_types": self.line_types,
                "speed_limit": self.speed_limit,
                "forbidden": self.forbidden,
                "priority": self.priority,
            },
        }


class RouteNetwork(RoadNetwork):
    """A highway-env road network of one multi-lane road along a route.

    ``get_closest_lane_index`` projects once onto the shared reference line instead of once per lane.
    ``speed_limit`` None means none: highway-env's IDM then drives each car at its own target speed.
    """

    def __init__(self, geometry: RouteGeometry, layout: RoadLayout, speed_limit: float | None = None) -> None:
        super().__init__()
        self.geometry = geometry
        self.layout = layout
        for k, offset in enumerate(layout.lane_offsets):
            right = LineType.CONTINUOUS_LINE if k == 0 else LineType.STRIPED
            left = LineType.CONTINUOUS_LINE if k == layout.lanes - 1 else LineType.NONE
            lane = RouteLane(geometry, offset, layout.lane_width, (right, left), speed_limit)
            self.add_lane(*ROAD_EDGE, lane)

    def lane_index(self, k: int) -> LaneIndex:
        """highway-env's index of lane ``k`` (0 = rightmost)."""
        return (*ROAD_EDGE, k)

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None) -> LaneIndex:
        _, d = self.geometry.project(float(position[0]), float(position[1]))
        return self.lane_index(self.layout.lane_at(d))
