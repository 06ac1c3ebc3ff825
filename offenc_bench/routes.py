"""CARLA leaderboard route files: parsing, and a drivable centre line through each route's waypoints.

A route file is XML in the CARLA leaderboard 1.0 format::

    <routes>
      <route id="31" town="Town04">
        <waypoint x="-281.55" y="-87.47" yaw="176.10" z="0.0" pitch="0.0" roll="0.0"/>
        ...

The waypoints are sparse (tens of metres apart) and carry the road's heading (``yaw``, degrees). We join
consecutive waypoints with cubic Hermite curves whose end tangents follow the yaws, so the road enters
and leaves each waypoint in the direction CARLA recorded. CARLA uses a left-handed frame (y points
right of x); we mirror y so that positive yaw turns left, as in the usual right-handed convention.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path

import numpy as np

#: Route files shipped inside the package (CARLA leaderboard 1.0, MIT licence; see LICENSE beside them).
PACKAGED_ROUTE_DIR = "assets/routes/carla-leaderboard-1.0"


class RouteFileError(ValueError):
    """A route file is missing, unreadable or not CARLA route XML; the message names the file."""


@dataclass(frozen=True)
class Route:
    """One route: its id, town and sparse waypoints ``(N, 3)`` = x, y (right-handed, metres), yaw (rad)."""

    route_id: str
    town: str
    waypoints: np.ndarray
    source: str

    @cached_property
    def centerline(self) -> np.ndarray:
        """Dense centre line ``(M, 3)``: x, y, heading (rad), about one point per metre."""
        return hermite_centerline(self.waypoints)

    @cached_property
    def arc_length(self) -> np.ndarray:
        """Cumulative distance (m) along :attr:`centerline`, starting at 0."""
        steps = np.hypot(*np.diff(self.centerline[:, :2], axis=0).T)
        return np.concatenate([[0.0], np.cumsum(steps)])

    @property
    def length(self) -> float:
        """Length of the centre line in metres."""
        return float(self.arc_length[-1])


def packaged_route_file(name: str = "routes_training.xml") -> Path:
    """Path of a route file shipped with the package (``routes_training.xml`` or ``routes_devtest.xml``)."""
    return Path(str(resources.files("offenc_bench").joinpath(PACKAGED_ROUTE_DIR, name)))


def resolve_route_file(file: str | Path, relative_to: Path | None = None) -> Path:
    """Find a route file: an existing path (absolute, or relative to ``relative_to`` or the cwd), else a
    file of that name among the packaged ones (so suites can say ``file: routes_training.xml``)."""
    path = Path(file)
    candidates = [path] if path.is_absolute() else [Path.cwd() / path]
    if relative_to is not None and not path.is_absolute():
        candidates.insert(0, relative_to / path)
    candidates.append(packaged_route_file(path.name))
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise RouteFileError(
        f"route file {str(file)!r} not found (looked in {', '.join(str(c) for c in candidates)}); "
        f"give a path to a CARLA route XML or one of the packaged names: routes_training.xml, routes_devtest.xml"
    )


def load_routes(file: str | Path) -> dict[str, Route]:
    """Parse a CARLA leaderboard route XML into ``{route_id: Route}`` in file order.

    Raises:
        RouteFileError: the file is unreadable, not XML, has no ``<route>`` elements, or a route has
            fewer than two waypoints or a waypoint without numeric ``x``, ``y``, ``yaw``.
    """
    path = Path(file)
    try:
        root = ET.parse(path).getroot()
    except OSError as err:
        raise RouteFileError(f"{path}: cannot read route file ({err.strerror or err})") from None
    except ET.ParseError as err:
        raise RouteFileError(f"{path}: not valid XML ({err}); expected a CARLA route file") from None
    elements = root.findall("route") if root.tag == "routes" else []
    if not elements:
        raise RouteFileError(
            f"{path}: not a CARLA route file: expected <routes> holding <route id=... town=...> elements"
        )
    routes: dict[str, Route] = {}
    for element in elements:
        route_id = element.get("id")
        if route_id is None:
            raise RouteFileError(f"{path}: a <route> element has no id attribute")
        points = []
        for waypoint in element.findall("waypoint"):
            try:
                x, y, yaw = (float(waypoint.get(key, "nan")) for key in ("x", "y", "yaw"))
            except ValueError:
                x = y = yaw = math.nan
            if not all(math.isfinite(v) for v in (x, y, yaw)):
                raise RouteFileError(
                    f"{path}: route {route_id}: every <waypoint> needs numeric x, y and yaw attributes"
                )
            # CARLA is left-handed (y to the right); mirror y and yaw into a right-handed frame.
            points.append((x, -y, -math.radians(yaw)))
        if len(points) < 2:
            raise RouteFileError(
                f"{path}: route {route_id} has {len(points)} waypoint(s); a route needs at least two"
            )
        routes[route_id] = Route(route_id, element.get("town", "unknown"), np.asarray(points), str(path))
    return routes


def hermite_centerline(waypoints: np.ndarray, spacing: float = 1.0) -> np.ndarray:
    """Join waypoints ``(N, 3)`` (x, y, yaw) with cubic Hermite segments whose tangents follow the yaws.

    The tangent length is the one that makes the segment match a circular arc when the yaws and the chord
    agree (``2 * chord * tan(turn / 4) / sin(turn / 2)``, the chord itself on a straight): plain chord
    tangents put tight curvature spikes at the ends of 90-degree turns (radius 2-7 m on routes 31, 35,
    46) that no car can follow without crossing a marking. Returns ``(M, 3)`` points (x, y, heading) about ``spacing`` apart;
    consecutive duplicate waypoints are dropped.
    """
    pts = [waypoints[0]]
    for wp in waypoints[1:]:
        if math.hypot(wp[0] - pts[-1][0], wp[1] - pts[-1][1]) > 0.1:
            pts.append(wp)
    out = []
    for start, end in zip(pts[:-1], pts[1:], strict=True):
        p0, p1 = start[:2], end[:2]
        chord = float(np.hypot(*(p1 - p0)))
        turn = abs(math.remainder(end[2] - start[2], 2 * math.pi))
        tangent = chord * 2 * math.tan(turn / 4) / math.sin(turn / 2) if turn > 1e-6 else chord
        m0 = tangent * np.array([math.cos(start[2]), math.sin(start[2])])
        m1 = tangent * np.array([math.cos(end[2]), math.sin(end[2])])
        n = max(2, int(math.ceil(chord / spacing)) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        h00, h10, h01, h11 = 2 * t**3 - 3 * t**2 + 1, t**3 - 2 * t**2 + t, -2 * t**3 + 3 * t**2, t**3 - t**2
        seg = h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1
        out.append(seg if not out else seg[1:])
    xy = np.concatenate(out)
    # Heading from the curve itself (central differences), so it is consistent with the drawn road.
    d = np.gradient(xy, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    return np.column_stack([xy, heading])
