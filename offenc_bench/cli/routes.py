"""``offenc-bench routes [FILE]``: the routes of a CARLA route file, with top-down PNGs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from offenc_bench.plugins import PluginRegistry
from offenc_bench.usage import UsageError


def add_parser(commands: Any) -> None:
    """``offenc-bench routes``'s arguments."""
    parser = commands.add_parser(
        "routes", help="list the routes of a CARLA route file (ids, towns, lengths, turns; PNGs)",
        description="List every route of a CARLA route XML: id, town, waypoints, centre-line length, turns "
                    "and tightest radius. Any file in the CARLA leaderboard format works.")
    parser.add_argument("file", nargs="?", default="routes_training.xml",
                        help="a route XML path or a packaged name (default: routes_training.xml; "
                             "also packaged: routes_devtest.xml)")
    parser.add_argument("--png", type=Path, default=None, metavar="DIR",
                        help="also write one small top-down PNG per route into DIR (route-<id>.png)")
    parser.add_argument("--json", action="store_true", help="print a JSON list instead of a table")


def command(registry: PluginRegistry, args: argparse.Namespace) -> int:
    from offenc_bench.suite.route_listing import list_routes
    from offenc_bench.suite.routes import RouteFileError, load_routes, resolve_route_file

    try:
        path = resolve_route_file(args.file)
        rows = list_routes(load_routes(path), png_dir=args.png)
    except RouteFileError as err:
        raise UsageError(str(err)) from None
    if args.json:
        print(json.dumps({"file": str(path), "routes": [r.as_dict() for r in rows]}, indent=2))
        return 0
    table = Table(title=f"{path.name}: {len(rows)} routes", caption=str(path))
    for column in ("id", "town", "waypoints", "length m", "turns L/R", "turned deg", "min radius m"):
        table.add_column(column, justify="left" if column in ("id", "town") else "right")
    for r in rows:
        table.add_row(r.route_id, r.town, str(r.waypoints), f"{r.length_m:.0f}", f"{r.left_turns}/{r.right_turns}",
                      f"{r.total_turn_deg:.0f}", f"{r.min_radius_m:.1f}" if r.min_radius_m != float("inf") else "-")
    Console().print(table)
    if args.png is not None:
        print(f"wrote {len(rows)} PNGs to {args.png}")
    return 0
