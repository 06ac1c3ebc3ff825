"""What ``offenc-bench routes`` shows: a summary per route and a small top-down picture of it.

Works on any CARLA route XML (see :func:`offenc_bench.suite.routes.load_routes`), not only the packaged files.
Geometry is measured on the drivable centre line (:attr:`offenc_bench.suite.routes.Route.centerline`), so the
lengths are the ones the envs drive; turns are counted between consecutive waypoints, whose yaws CARLA
recorded.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from offenc_bench.suite.routes import Route

#: A change of yaw between consecutive waypoints above this (degrees) counts as a turn.
TURN_THRESHOLD_DEG = 30.0
#: Curvature is measured over this window (m) of centre line, so one-metre wiggles do not dominate.
CURVATURE_WINDOW_M = 5.0


@dataclass(frozen=True)
class RouteSummary:
    """One row of the listing: where the route is and how it bends (right-handed frame: left > 0)."""

    route_id: str
    town: str
    waypoints: int
    length_m: float
    left_turns: int
    right_turns: int
    total_turn_deg: float
    min_radius_m: float
    png: str | None = None

    def as_dict(self) -> dict:
        """JSON-ready: ``inf`` radii (a straight route) become ``None``."""
        data = asdict(self)
        if not math.isfinite(data["min_radius_m"]):
            data["min_radius_m"] = None
        return data


def summarise(route: Route) -> RouteSummary:
    """Length, waypoint count, turn counts, total heading change and tightest radius of ``route``."""
    yaw = route.waypoints[:, 2]
    turns = np.degrees([math.remainder(b - a, 2 * math.pi) for a, b in zip(yaw[:-1], yaw[1:], strict=True)])
    line, arc = route.centerline, route.arc_length
    heading = np.unwrap(line[:, 2])
    total = float(np.degrees(np.abs(np.diff(heading)).sum()))
    # Radius = distance / heading change over a sliding window of the centre line.
    min_radius = math.inf
    if len(arc) > 1:
        ends = np.searchsorted(arc, arc + CURVATURE_WINDOW_M)
        ok = ends < len(arc)
        if ok.any():
            start = np.nonzero(ok)[0]
            dheading = np.abs(heading[ends[ok]] - heading[start])
            dist = arc[ends[ok]] - arc[start]
            bends = dheading > 1e-3
            if bends.any():
                min_radius = float((dist[bends] / dheading[bends]).min())
    return RouteSummary(
        route_id=route.route_id,
        town=route.town,
        waypoints=len(route.waypoints),
        length_m=route.length,
        left_turns=int((turns > TURN_THRESHOLD_DEG).sum()),
        right_turns=int((turns < -TURN_THRESHOLD_DEG).sum()),
        total_turn_deg=total,
        min_radius_m=min_radius,
    )


def png_name(route: Route) -> str:
    """The file name of a route's picture: ``route-<id>.png`` with unsafe characters replaced."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in route.route_id)
    return f"route-{safe}.png"


def render_route_png(route: Route, path: str | Path, size_px: int = 320) -> Path:
    """Write a small top-down picture of ``route`` to ``path``: the centre line, its waypoints with yaw
    arrows, a green start and a red end marker, drawn in CARLA's own frame (x right, y down, as CARLA's
    top-down map views show it) with equal axes and a scale in metres.
    """
    import matplotlib

    matplotlib.use("Agg")  # headless; must come before pyplot
    import matplotlib.pyplot as plt

    path = Path(path)
    line = route.centerline
    cx, cy = line[:, 0], -line[:, 1]  # back to CARLA's frame
    wx, wy, wyaw = route.carla_waypoints.T
    span = max(float(np.ptp(cx)), float(np.ptp(cy)), 1.0)
    arrow = 0.04 * span
    dpi = 80
    fig, ax = plt.subplots(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
    try:
        ax.plot(cx, cy, color="#444444", linewidth=2.5, solid_capstyle="round", zorder=1)
        ax.quiver(wx, wy, np.cos(np.radians(wyaw)) * arrow, np.sin(np.radians(wyaw)) * arrow,
                  angles="xy", scale_units="xy", scale=1, color="#1f77b4", width=0.006, zorder=2)
        ax.scatter(wx, wy, s=10, color="#1f77b4", zorder=3)
        ax.scatter([cx[0]], [cy[0]], s=70, color="#2ca02c", marker="o", zorder=4, label="start")
        ax.scatter([cx[-1]], [cy[-1]], s=80, color="#d62728", marker="s", zorder=4, label="end")
        ax.set_aspect("equal", adjustable="datalim")
        ax.invert_yaxis()  # CARLA's y points down on its maps (left-handed frame)
        ax.set_title(f"route {route.route_id} · {route.town} · {route.length:.0f} m", fontsize=8)
        ax.tick_params(labelsize=6)
        ax.set_xlabel("x (m)", fontsize=6)
        ax.set_ylabel("y (m)", fontsize=6)
        ax.legend(fontsize=6, loc="best", framealpha=0.7)
        fig.tight_layout(pad=0.3)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=dpi)
    finally:
        plt.close(fig)
    return path


def list_routes(routes: dict[str, Route], png_dir: str | Path | None = None) -> list[RouteSummary]:
    """A summary per route in file order; with ``png_dir``, also one picture per route written there."""
    rows = []
    for route in routes.values():
        row = summarise(route)
        if png_dir is not None:
            written = render_route_png(route, Path(png_dir) / png_name(route))
            row = RouteSummary(**{**asdict(row), "png": str(written)})
        rows.append(row)
    return rows
