"""What every driving env plugin shares: option tables, route selection and the episode arguments' checks.

``highway``, ``bullet`` and ``carla`` each declare their options as a table of
:class:`offenc_bench.options.Option` (default and allowed range, checked by ``validate_options``, the
validator every plugin uses) and accept the same constructor arguments (``routes`` or ``route_file`` +
``route_ids``, ``max_steps``, ``reward``, ``render_mode``); the episode arguments' checks live here once,
so every env rejects a bad value the same way.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np

from offenc_bench.contracts import STATE_GAP_CAP, STATE_KEYS, RewardCoefficients
from offenc_bench.suite.routes import Route, RouteFileError, select_routes

#: The routes an env drives when given neither ``routes`` nor ``route_ids``: the paper's training routes.
DEFAULT_ROUTE_FILE = "routes_training.xml"
DEFAULT_ROUTE_IDS = ("31", "35", "46")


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
            raise ValueError("routes must be a non-empty sequence of offenc_bench.suite.routes.Route")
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


def pick_route(routes: Sequence[Route], route_id: Any, rng: np.random.Generator) -> int:
    """The index of the episode's route: ``route_id``'s (a reset option), else one drawn from ``rng``."""
    if route_id is None:
        return int(rng.integers(len(routes)))
    ids = [r.route_id for r in routes]
    if str(route_id) not in ids:
        raise ValueError(f"route_id {route_id!r} is not one of {ids}")
    return ids.index(str(route_id))


def steering(action: Any) -> float:
    """The one steering value of an action, clipped to [-1, 1]; ``ValueError`` for anything else."""
    command = np.asarray(action, dtype=np.float64).reshape(-1)
    if command.size != 1 or not np.isfinite(command[0]):
        raise ValueError(f"action must be one finite steering value in [-1, 1], got {action!r}")
    return float(np.clip(command[0], -1.0, 1.0))


def last_frame(render_mode: str | None, frame: np.ndarray | None) -> np.ndarray | None:
    """What ``render()`` returns: a copy of the last observation, or None (with gymnasium's warning)
    when the env was made without ``render_mode="rgb_array"``."""
    if render_mode is None:
        gymnasium.logger.warn("render() without render_mode; construct with render_mode='rgb_array'")
        return None
    return None if frame is None else frame.copy()


def step_outcome(coefficients: RewardCoefficients, invasions: int, collision: int, steps: int, max_steps: int,
                 at_end: bool) -> tuple[float, bool, bool]:
    """``(reward, terminated, truncated)`` of a step: ``-2 * invasions - 30 * collision`` (the paper's
    coefficients by default); a collision ends the episode; the step limit or the route's end truncates it."""
    reward = float(coefficients.lane_invasion * invasions + coefficients.collision * collision)
    terminated = bool(collision)
    return reward, terminated, not terminated and (steps >= max_steps or at_end)


def state_vector(values: Mapping[str, float]) -> tuple[float, ...]:
    """``info["driving_state"]``: ``values[k]`` for each ``k`` of :data:`~offenc_bench.contracts.STATE_KEYS`,
    with ``gap_ahead`` capped at :data:`~offenc_bench.contracts.STATE_GAP_CAP` (inf: nobody ahead)."""
    return tuple(min(float(values[k]), STATE_GAP_CAP) if k == "gap_ahead" else float(values[k])
                 for k in STATE_KEYS)


@dataclass(frozen=True)
class RouteEnvMaker:
    """An :attr:`~offenc_bench.contracts.EnvSpec.make` for a route-driving env class: ``make(*, routes,
    max_steps, reward, render_mode=None, **options)`` builds ``env_class`` with those arguments (a
    module-level class, so the spec pickles for the Ray executor)."""

    env_class: type[gymnasium.Env]

    def __call__(self, *, routes: Sequence[Route], max_steps: int, reward: RewardCoefficients,
                 render_mode: str | None = None, **options: Any) -> gymnasium.Env:
        return self.env_class(routes=routes, max_steps=max_steps, reward=reward, render_mode=render_mode,
                              **options)


def register_gymnasium_env(env_id: str, env_class: type[gymnasium.Env]) -> None:
    """Make ``gymnasium.make(env_id, **kwargs)`` build ``env_class``; a no-op when already registered."""
    if env_id not in gymnasium.registry:
        gymnasium.register(id=env_id, entry_point=f"{env_class.__module__}:{env_class.__qualname__}")
