"""What every driving env plugin shares: option tables, route selection and the episode arguments' checks.

``highway``, ``bullet`` and ``carla`` each declare their numeric options as a table of :class:`Option`
(default and allowed range) and accept the same constructor arguments (``routes`` or ``route_file`` +
``route_ids``, ``max_steps``, ``reward``, ``render_mode``); the checks and their error messages live here
once, so every env rejects a bad value the same way.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from offenc_bench import RewardCoefficients
from offenc_bench.plugin_utils import STATE_GAP_CAP, STATE_KEYS, Route, RouteFileError, select_routes

#: The routes an env drives when given neither ``routes`` nor ``route_ids``: the paper's training routes.
DEFAULT_ROUTE_FILE = "routes_training.xml"
DEFAULT_ROUTE_IDS = ("31", "35", "46")


@dataclass(frozen=True)
class Option:
    """One env option: its default and allowed closed range; ``integer`` options reject fractions."""

    default: float
    low: float
    high: float
    integer: bool = False

    def check(self, name: str, value: Any) -> float | int:
        """The validated value; ``ValueError`` names the option and its allowed range."""
        kind = "an integer" if self.integer else "a number"
        ok = isinstance(value, (int, float, np.integer, np.floating))
        ok = ok and not isinstance(value, (bool, np.bool_))  # True is an int, but never a size
        if ok and self.integer:
            ok = float(value).is_integer()
        if ok:
            ok = math.isfinite(value) and self.low <= value <= self.high
        if not ok:
            raise ValueError(f"{name} must be {kind} in [{self.low:g}, {self.high:g}], got {value!r}")
        return int(value) if self.integer else float(value)


def check_option_names(env: str, options: Iterable[str], known: Sequence[str]) -> None:
    """``ValueError`` for the first name not in ``known``, with a did-you-mean and the allowed names."""
    for name in options:
        if name not in known:
            close = difflib.get_close_matches(name, known, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"unknown option {name!r} for env {env!r}{hint} (allowed: {', '.join(known)})")


def validate_table(env: str, table: Mapping[str, Option], options: Mapping[str, Any]) -> dict[str, float | int]:
    """Every option of ``table`` with defaults filled in; unknown names or bad values raise ``ValueError``."""
    check_option_names(env, options, list(table))
    return {name: opt.check(name, options.get(name, opt.default)) for name, opt in table.items()}


def resolve_routes(
    routes: Sequence[Route] | None, route_file: str | Path | None, route_ids: Sequence[str] | None
) -> list[Route]:
    """``routes`` as given, or ``route_ids`` (default 31, 35, 46) of ``route_file`` (default the packaged
    training routes); a bad file or id raises ``ValueError`` naming it."""
    if routes is not None:
        if route_file is not None or route_ids is not None:
            raise ValueError("give either routes or route_file/route_ids, not both")
        routes = list(routes)
        if not routes or not all(isinstance(r, Route) for r in routes):
            raise ValueError("routes must be a non-empty sequence of offenc_bench.routes.Route")
        return routes
    ids = [str(i) for i in (route_ids if route_ids is not None else DEFAULT_ROUTE_IDS)]
    if not ids:
        raise ValueError("route_ids must name at least one route")
    try:
        return select_routes(route_file or DEFAULT_ROUTE_FILE, ids)
    except RouteFileError as err:
        raise ValueError(str(err)) from None


def check_episode_args(
    max_steps: Any, reward: Any, render_mode: Any, render_modes: Sequence[str]
) -> tuple[int, RewardCoefficients]:
    """Validated ``max_steps`` and ``reward`` (default the paper's coefficients); ``render_mode`` must be
    None or one of ``render_modes``. Each bad value raises ``ValueError`` naming the argument."""
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
    if reward is not None and not isinstance(reward, RewardCoefficients):
        raise ValueError(f"reward must be a RewardCoefficients, got {reward!r}")
    if render_mode not in (None, *render_modes):
        allowed = " or ".join(["None", *(repr(m) for m in render_modes)])
        raise ValueError(f"render_mode must be {allowed}, got {render_mode!r}")
    return int(max_steps), reward or RewardCoefficients()


def state_vector(values: Mapping[str, float]) -> tuple[float, ...]:
    """``info["driving_state"]``: ``values[k]`` for each ``k`` of :data:`~offenc_bench.contracts.STATE_KEYS`,
    with ``gap_ahead`` capped at :data:`~offenc_bench.contracts.STATE_GAP_CAP` (inf: nobody ahead)."""
    return tuple(min(float(values[k]), STATE_GAP_CAP) if k == "gap_ahead" else float(values[k])
                 for k in STATE_KEYS)
