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
:attr:`Route.carla_waypoints`, :meth:`Route.carla_pose_at` and :func:`to_carla_frame` give poses back in
CARLA's own frame, for code that talks to a CARLA server.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path
from xml.parsers import expat

import numpy as np

from offenc_bench.safe_io import ROUTE_FILE_LIMIT, UnsafeInputError, read_bytes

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
    #: The waypoints' heights ``(N,)`` (the file's ``z``, metres; a waypoint without one reads 0), or None
    #: where the route was built without them (then all heights are 0).
    heights: np.ndarray | None = None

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

    @property
    def leaderboard_length(self) -> float:
        """The route's length as the CARLA leaderboard 1.0 records it (``meta.route_length``), in metres:
        the sum of the straight 3-D distances between consecutive waypoints of the file (leaderboard-1.0
        ``leaderboard/utils/statistics_manager.py``, ``compute_route_length``). It is shorter than
        :attr:`length` (the curved centre line) wherever the route bends: 1-13 % on the packaged routes."""
        heights = np.zeros(len(self.waypoints)) if self.heights is None else np.asarray(self.heights, float)
        points = np.column_stack([self.waypoints[:, :2], heights])
        return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())

    @property
    def carla_waypoints(self) -> np.ndarray:
        """The waypoints ``(N, 3)`` in CARLA's own left-handed frame: x, y (m), yaw (degrees), as in the file.

        A CARLA server needs these (spawn transforms, map look-ups); everything else in this package uses
        the right-handed :attr:`waypoints`.
        """
        return np.column_stack([self.waypoints[:, 0], -self.waypoints[:, 1], -np.degrees(self.waypoints[:, 2])])

    def pose_at(self, s: float) -> tuple[float, float, float]:
        """The centre-line pose ``(x, y, heading rad)`` at distance ``s`` (m, clipped to the route) from
        the start, interpolated linearly between centre-line points (headings along the shorter arc)."""
        arc, line = self.arc_length, self.centerline
        s = float(np.clip(s, 0.0, arc[-1]))
        i = int(np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(arc) - 2))
        span = arc[i + 1] - arc[i]
        t = (s - arc[i]) / span if span > 0 else 0.0
        x, y = line[i, :2] + t * (line[i + 1, :2] - line[i, :2])
        heading = line[i, 2] + t * math.remainder(line[i + 1, 2] - line[i, 2], 2 * math.pi)
        return float(x), float(y), float(math.remainder(heading, 2 * math.pi))

    def carla_pose_at(self, s: float) -> tuple[float, float, float]:
        """:meth:`pose_at` in CARLA's frame: ``(x, y, yaw degrees)``, ready for a ``carla.Transform``."""
        return to_carla_frame(*self.pose_at(s))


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


#: What a route file must look like; every format error ends with it, so the fix is on screen.
ALLOWED_FORM = (
    'expected CARLA route XML: <routes><route id="ID" town="TOWN"><waypoint x="X" y="Y" yaw="DEG"/> '
    "(at least two waypoints per route, unique ids) ...</route></routes>"
)


@dataclass
class _Element:
    """One XML element as the route parser sees it: tag, attributes, source line, children."""

    tag: str
    attrs: dict[str, str]
    line: int
    children: list[_Element]


def _parse_xml(path: Path) -> _Element:
    """Parse ``path`` with expat, keeping each element's line number (ElementTree drops them)."""
    try:
        data = read_bytes(path, ROUTE_FILE_LIMIT, "the route file")
    except OSError as err:
        raise RouteFileError(f"{path}: cannot read route file ({err.strerror or err}); {ALLOWED_FORM}") from None
    except UnsafeInputError as err:
        raise RouteFileError(str(err)) from None
    parser = expat.ParserCreate()
    stack: list[_Element] = []
    roots: list[_Element] = []

    def start(tag: str, attrs: dict[str, str]) -> None:
        element = _Element(tag, attrs, parser.CurrentLineNumber, [])
        (stack[-1].children if stack else roots).append(element)
        stack.append(element)

    def end(tag: str) -> None:
        stack.pop()

    parser.StartElementHandler, parser.EndElementHandler = start, end
    try:
        parser.Parse(data, True)
    except expat.ExpatError as err:
        raise RouteFileError(
            f"{path}: not valid XML (line {err.lineno}: {expat.ErrorString(err.code)}); {ALLOWED_FORM}"
        ) from None
    return roots[0]


#: Bounds a route must keep (CARLA's towns span a few kilometres; the leaderboard's longest route is ~10 km):
#: every coordinate within this many metres of the origin, every segment and the whole route at most
#: :data:`MAX_ROUTE_LENGTH`, and the waypoints together at least :data:`MIN_ROUTE_LENGTH` long.
MAX_COORDINATE = 100_000.0
MAX_ROUTE_LENGTH = 100_000.0
MIN_ROUTE_LENGTH = 1.0


def check_extent(points: np.ndarray, where: str, route_id: str) -> None:
    """Refuse a route whose road the envs could not build: coordinates or length out of bounds (a file of a
    few bytes could otherwise ask for gigabytes of road samples), or waypoints all at one place."""
    far = float(np.abs(points[:, :2]).max())
    if far > MAX_COORDINATE:
        raise RouteFileError(f"{where}: route {route_id}: a waypoint lies {far:.3g} m from the origin, beyond "
                             f"{MAX_COORDINATE:,.0f} m; CARLA coordinates are metres within a town")
    length = float(np.hypot(*np.diff(points[:, :2], axis=0).T).sum())
    if length > MAX_ROUTE_LENGTH:
        raise RouteFileError(f"{where}: route {route_id} is {length:,.0f} m long, beyond {MAX_ROUTE_LENGTH:,.0f} m")
    if length < MIN_ROUTE_LENGTH:
        raise RouteFileError(f"{where}: route {route_id}: its waypoints span {length:.3g} m; a route needs "
                             f"waypoints at least {MIN_ROUTE_LENGTH:g} m apart in all")


def load_routes(file: str | Path) -> dict[str, Route]:
    """Parse a CARLA leaderboard route XML into ``{route_id: Route}`` in file order.

    Any file of that form works (not only the packaged ones). ``<route>`` must be direct children of
    ``<routes>`` and ``<waypoint>`` direct children of a ``<route>``; other elements (``<weather>``,
    scenario triggers) are ignored.

    Raises:
        RouteFileError: the file is missing or unreadable, not XML, not ``<routes>`` holding ``<route>``
            elements, or a route has no id, a duplicate id, fewer than two waypoints, or a waypoint
            without numeric ``x``, ``y``, ``yaw``. The message names the file, the route and its line.
    """
    path = Path(file)
    root = _parse_xml(path)
    elements = [e for e in root.children if e.tag == "route"] if root.tag == "routes" else []
    if not elements:
        found = f"<{root.tag}>" + (" without <route> elements" if root.tag == "routes" else "")
        raise RouteFileError(f"{path}: not a CARLA route file (found {found}); {ALLOWED_FORM}")
    routes: dict[str, Route] = {}
    lines: dict[str, int] = {}
    for element in elements:
        route_id = element.attrs.get("id")
        where = f"{path}:{element.line}"
        if route_id is None or not route_id.strip():
            raise RouteFileError(f"{where}: a <route> element has no id attribute; {ALLOWED_FORM}")
        if route_id in routes:
            raise RouteFileError(
                f"{where}: route id {route_id!r} appears twice (lines {lines[route_id]} and {element.line}); "
                "route ids must be unique within a file"
            )
        points, heights = [], []
        for waypoint in (e for e in element.children if e.tag == "waypoint"):
            values = []
            for key in ("x", "y", "yaw"):
                text = waypoint.attrs.get(key)
                try:
                    value = float(text) if text is not None else math.nan
                except ValueError:
                    value = math.nan
                if not math.isfinite(value):
                    got = "missing" if text is None else f"{text!r}"
                    raise RouteFileError(
                        f"{path}:{waypoint.line}: route {route_id}: <waypoint> {key} is {got}; every "
                        f"<waypoint> needs numeric x, y and yaw attributes (metres, metres, degrees)"
                    )
                values.append(value)
            x, y, yaw = values
            # CARLA is left-handed (y to the right); mirror y and yaw into a right-handed frame.
            points.append((x, -y, -math.radians(yaw)))
            z_text = waypoint.attrs.get("z")
            try:
                z = float(z_text) if z_text is not None else 0.0
            except ValueError:
                z = math.nan
            if not math.isfinite(z):
                raise RouteFileError(f"{path}:{waypoint.line}: route {route_id}: <waypoint> z is {z_text!r}; "
                                     f"z, where given, must be a number (metres)")
            heights.append(z)
        if len(points) < 2:
            raise RouteFileError(
                f"{where}: route {route_id} has {len(points)} waypoint(s); a route needs at least two"
                f" <waypoint x=... y=... yaw=.../> children"
            )
        check_extent(np.asarray(points), where, route_id)
        routes[route_id] = Route(route_id, element.attrs.get("town", "unknown"), np.asarray(points), str(path),
                                 np.asarray(heights))
        lines[route_id] = element.line
    return routes


def select_routes(file: str | Path, ids: Sequence[str] | None = None) -> list[Route]:
    """The routes ``ids`` (all when None) of route file ``file`` (a path or a packaged name), in that order.

    Raises:
        RouteFileError: the file cannot be found or parsed, ``ids`` is empty, or names routes the file
            does not have (the message lists the ones it has).
    """
    path = resolve_route_file(file)
    available = load_routes(path)
    if ids is None:
        return list(available.values())
    ids = [str(i) for i in ids]
    if not ids:
        raise RouteFileError(f"{path}: route ids must name at least one route (available: {', '.join(available)})")
    missing = [i for i in ids if i not in available]
    if missing:
        raise RouteFileError(f"{path}: route ids {missing} not in the file (available: {', '.join(available)})")
    return [available[i] for i in ids]


def to_carla_frame(x: float, y: float, heading: float) -> tuple[float, float, float]:
    """A pose in our right-handed frame (m, m, rad) as CARLA's left-handed ``(x, y, yaw in degrees)``.

    The inverse of the mirroring :func:`load_routes` applies, so a route's own waypoints come back exactly
    as the file wrote them (up to float rounding of the yaw).
    """
    return float(x), -float(y), -math.degrees(heading)


def from_carla_frame(x: float, y: float, yaw_deg: float) -> tuple[float, float, float]:
    """A CARLA pose ``(x, y, yaw in degrees)`` in our right-handed frame ``(x, y, heading in rad)``."""
    return float(x), -float(y), -math.radians(yaw_deg)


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
