"""What the ``highway`` and ``bullet`` envs share: driving one ego along a CARLA route with traffic.

:class:`RouteDrivingEnv` owns the episode: the route and spawn draws, the step bookkeeping (odometer,
distance outside the lanes, the best progress), lane-invasion counting, the reward, termination and
truncation, the ``info`` contract and the ground truth (``driving_state``). A simulator subclass supplies
what differs: its per-route assets, its world and ego (:meth:`_place_ego`), its traffic
(:meth:`_spawn_traffic`), how the world advances (:meth:`_advance`), whether the ego hit a vehicle
(:meth:`_hit_vehicle`), its vehicle list (:attr:`vehicles`) and its camera (:meth:`_render_frame`).

The order of random draws is part of an env's behaviour (a seed gives the same episodes): route, spawn
``s``, lane, lateral jitter, heading jitter, then the subclass's traffic and anything after it.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np

from offenc_bench.contracts import CURVATURE_LOOKAHEAD, RewardCoefficients
from offenc_bench.route_env.common import (
    check_episode_args,
    last_frame,
    pick_route,
    resolve_routes,
    state_vector,
    steering,
    step_outcome,
)
from offenc_bench.route_env.road import RoadLayout, RouteGeometry
from offenc_bench.route_env.topdown import SceneLabels
from offenc_bench.suite.routes import Route

#: Traffic cars keep at least this centre-to-centre gap (m) when spawned.
SPAWN_GAP = 12.0
#: Traffic target speeds are this range times the ego's target speed.
TRAFFIC_SPEED_RANGE = (0.7, 1.1)


class RouteDrivingEnv(gymnasium.Env):
    """Steering-only driving along CARLA routes (a base class; see the module docstring).

    Args:
        routes: routes to spawn on; default: ``route_ids`` of ``route_file``.
        route_file: a CARLA route XML path or packaged name; default ``routes_training.xml``.
        route_ids: ids to use from ``route_file``; default ``31, 35, 46``.
        max_steps: steps after which an episode is truncated.
        reward: reward per event; default the paper's (-2 per lane invasion, -30 per collision).
        render_mode: None or ``"rgb_array"`` (``render()`` returns the last observation).
        labels: also compute each frame's :class:`SceneLabels` into ``self.labels`` (costs a little).
        options: the simulator's options, already validated (defaults filled in).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        routes: Sequence[Route] | None,
        route_file: str | Path | None,
        route_ids: Sequence[str] | None,
        max_steps: int,
        reward: RewardCoefficients | None,
        render_mode: str | None,
        labels: bool,
        options: Mapping[str, Any],
    ) -> None:
        self.options = dict(options)
        self.routes = resolve_routes(routes, route_file, route_ids)
        self.max_steps, self.reward_coefficients = check_episode_args(
            max_steps, reward, render_mode, self.metadata["render_modes"]
        )
        self.render_mode = render_mode
        o = self.options
        self.layout = RoadLayout(lanes=o["lanes"], lane_width=o["lane_width"], shoulder=o["shoulder"])
        self.with_labels = bool(labels)
        self.labels: SceneLabels | None = None
        # steps per second, exactly: the frame interval every clip of the study shares (data/frame_rate.py)
        self.metadata = {**self.metadata, "render_fps": 1 / o["dt"]}
        size = o["image_size"]
        self.observation_space = gymnasium.spaces.Box(0, 255, (size, size, 3), dtype=np.uint8)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
        self._assets: dict[int, Any] = {}
        self.ego: Any = None
        self._active: Any = None
        self._frame: np.ndarray | None = None

    # -- what a simulator supplies -------------------------------------------------------------------------

    @property
    def vehicles(self) -> list[Any]:
        """Every vehicle of the episode, the ego included (each with ``s``, ``LENGTH`` and ``position``)."""
        raise NotImplementedError

    @vehicles.setter
    def vehicles(self, value: list[Any]) -> None:
        raise NotImplementedError

    def _build_assets(self, route: Route, geometry: RouteGeometry) -> Any:
        """What the simulator needs of ``route`` (an object with ``.route``, ``.geometry`` and its own
        parts), built the first time the route is drawn (:meth:`_route_assets` caches it)."""
        raise NotImplementedError

    def _place_ego(self, assets: Any, s0: float, d0: float, heading: float) -> None:
        """Make the episode's world on ``assets`` with the ego at Frenet ``(s0, d0)`` facing ``heading``."""
        raise NotImplementedError

    def _spawn_traffic(self, s0: float, ego_lane: int) -> None:
        """Add the episode's traffic (drawing from ``self.np_random``; :meth:`_traffic_slots` draws where)."""
        raise NotImplementedError

    def _after_spawn(self, index: int, assets: Any) -> None:
        """Anything after the traffic (the bullet env draws its look and sets up its camera here)."""

    def _advance(self) -> None:
        """Move every vehicle by one step of ``dt``."""
        raise NotImplementedError

    def _hit_vehicle(self) -> bool:
        """Whether the ego touches another vehicle now."""
        raise NotImplementedError

    def _render_frame(self) -> np.ndarray:
        """The camera's frame now (and ``self.labels`` when ``with_labels``)."""
        raise NotImplementedError

    # -- what the simulators share ---------------------------------------------------------------------------

    def _route_assets(self, index: int) -> Any:
        """Route ``index``'s assets (:meth:`_build_assets`), built once and cached in ``_assets``."""
        assets = self._assets.get(index)
        if assets is None:
            route = self.routes[index]
            assets = self._build_assets(route, RouteGeometry(route.centerline, route.arc_length))
            self._assets[index] = assets
        return assets

    def _traffic_slots(self, s0: float, ego_lane: int, colours: int) -> Iterator[tuple[int, float, float, int]]:
        """Where the episode's traffic starts: ``(lane, s, speed, colour index < colours)`` per car, drawn
        from ``self.np_random`` along the stretch the episode can reach.

        Per lane the gaps are ``SPAWN_GAP`` plus an exponential draw, so a lane holds ``traffic`` cars per
        100 m on average; nobody starts right beside or just ahead of the ego, or on the stopped car
        (``stopped_vehicle_ahead`` m ahead of the ego in its lane, which the simulator adds itself). The
        draw order is part of the env's behaviour: speed and colour are drawn for every slot, kept or not,
        so one option does not reshuffle the others.
        """
        o, rng = self.options, self.np_random
        if o["traffic"] <= 0:
            return
        stopped_at = self._stopped_at(s0)
        travel = o["speed"] * o["dt"] * self.max_steps
        lo, hi = max(s0 - 50.0, 0.0), min(s0 + travel + 60.0, self._active.geometry.length)
        mean_gap = 100.0 / o["traffic"]
        for lane in range(self.layout.lanes):
            keep_out = (s0 - 25.0, s0 + 30.0) if lane == ego_lane else (s0 - 10.0, s0 + 10.0)
            s = lo + float(rng.uniform(0.0, mean_gap))
            while s < hi:
                clear = not keep_out[0] < s < keep_out[1]
                if stopped_at is not None and lane == ego_lane:
                    clear = clear and abs(s - stopped_at) > SPAWN_GAP
                speed = o["speed"] * float(rng.uniform(*TRAFFIC_SPEED_RANGE))
                colour = int(rng.integers(colours))
                if clear:
                    yield lane, s, speed, colour
                s += SPAWN_GAP + float(rng.exponential(max(mean_gap - SPAWN_GAP, 0.1)))

    def _stopped_at(self, s0: float) -> float | None:
        """Where the optional stopped car stands (``stopped_vehicle_ahead`` m ahead of a spawn at ``s0``)."""
        ahead = self.options["stopped_vehicle_ahead"]
        return s0 + ahead if ahead > 0 else None

    # -- episode -------------------------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        route_id = options.pop("route_id", None)
        spawn_s = options.pop("spawn_s", None)
        if options:
            raise ValueError(f"unknown reset option(s) {sorted(options)}; allowed: route_id, spawn_s")
        index = pick_route(self.routes, route_id, self.np_random)
        assets = self._route_assets(index)
        length = assets.geometry.length
        if spawn_s is not None and not (
            isinstance(spawn_s, (int, float)) and not isinstance(spawn_s, bool) and 0 <= spawn_s < length
        ):  # checked before any state changes, so a bad call leaves the env as it was
            raise ValueError(f"spawn_s must be a distance along the route in [0, {length:.0f}) m, got {spawn_s!r}")
        self._active = assets
        o, rng = self.options, self.np_random
        s0 = self._spawn_s(length) if spawn_s is None else float(spawn_s)
        lane = int(rng.integers(self.layout.lanes))
        jitter = o["spawn_jitter"]
        d0 = float(self.layout.lane_offsets[lane] + rng.uniform(-jitter, jitter))
        heading = assets.geometry.heading_at(s0) + float(rng.uniform(-0.1 * jitter, 0.1 * jitter))
        self._place_ego(assets, s0, d0, heading)
        self._spawn_traffic(s0, lane)
        self._after_spawn(index, assets)

        self._steps = 0
        self._s_spawn = self._s_best = self.ego.s
        self._odometer = 0.0
        self._outside_lanes = 0.0
        self._collision_with: str | None = None
        self._spanned = self._markings_spanned()
        self._frame = self._render_frame()
        return self._frame, self._info(0, 0)

    def step(self, action: Any):
        if self.ego is None:
            raise RuntimeError("call reset() before step()")
        ego, geometry = self.ego, self._active.geometry
        ego.steer(steering(action))
        before = ego.position.copy()
        self._advance()
        self._steps += 1
        moved = float(np.hypot(*(ego.position - before)))
        self._odometer += moved
        if max(-ego.footprint_d[0], ego.footprint_d[1]) > self.layout.half_width:  # over an edge line
            self._outside_lanes += moved
        self._s_best = max(self._s_best, ego.s)
        # Traffic past the end of the route has left the scene.
        end = geometry.length + 10.0
        self.vehicles = [v for v in self.vehicles if v is ego or v.s < end]

        spanned = self._markings_spanned()
        invasions = int(np.count_nonzero(spanned & ~self._spanned))
        self._spanned = spanned
        beyond_barrier = max(-ego.footprint_d[0], ego.footprint_d[1]) >= self.layout.barrier_offset
        hit_vehicle = self._hit_vehicle()
        collision = int(hit_vehicle or beyond_barrier)
        self._collision_with = "vehicle" if hit_vehicle else "layout" if beyond_barrier else None
        at_end = ego.s >= geometry.length - ego.LENGTH / 2
        reward, terminated, truncated = step_outcome(self.reward_coefficients, invasions, collision, self._steps,
                                                     self.max_steps, at_end)
        self._frame = self._render_frame()
        return self._frame, reward, terminated, truncated, self._info(invasions, collision)

    def render(self) -> np.ndarray | None:
        """The last observation (``render_mode="rgb_array"``); None without a render mode."""
        return last_frame(self.render_mode, self._frame)

    # -- ground truth --------------------------------------------------------------------------------------

    @property
    def geometry(self) -> RouteGeometry:
        """The current route's geometry (Frenet projection and poses); call ``reset()`` first."""
        if self._active is None:
            raise RuntimeError("call reset() before asking for the route geometry")
        return self._active.geometry

    def _path_gaps(self, vehicles: list[Any]) -> np.ndarray:
        """``(n, n)`` centre-to-centre gaps along the path from each vehicle to each one ahead in it."""
        raise NotImplementedError

    def driving_state(self) -> dict[str, float]:
        """The ego's situation now, from the simulator (not the pixels).

        Keys: ``lateral_offset`` (m from the centre of the lane it is in, positive to the left),
        ``heading_error`` (rad, body heading minus road heading, positive = turned left),
        ``curvature_ahead`` (1/m over the next ``CURVATURE_LOOKAHEAD`` m, positive left), ``gap_ahead`` (m,
        bumper to bumper to the nearest vehicle in its path; inf when none), ``lane`` (0 = rightmost),
        ``s`` and ``d`` (Frenet position, m), ``speed`` (m/s), ``steering`` (the command in [-1, 1]).
        """
        ego, geometry, layout = self.ego, self.geometry, self.layout
        lane = layout.lane_at(ego.d)
        vehicles = self.vehicles
        gaps = self._path_gaps(vehicles)[vehicles.index(ego)]
        j = int(gaps.argmin())
        gap = float(gaps[j]) - (ego.LENGTH + vehicles[j].LENGTH) / 2 if gaps[j] < math.inf else math.inf
        heading_error = (ego.heading - geometry.heading_at(ego.s) + math.pi) % (2 * math.pi) - math.pi
        return {
            "lateral_offset": float(ego.d - layout.lane_offsets[lane]),
            "heading_error": float(heading_error),
            "curvature_ahead": float(geometry.curvature_ahead(ego.s, CURVATURE_LOOKAHEAD)),
            "gap_ahead": max(gap, 0.0),
            "lane": lane,
            "s": float(ego.s),
            "d": float(ego.d),
            "speed": float(ego.speed),
            "steering": float(ego.steering / ego.max_steer),
        }

    # -- helpers -------------------------------------------------------------------------------------------

    def _spawn_s(self, length: float) -> float:
        """A random start ``s`` that leaves room for ``max_steps`` at the target speed, if the route does."""
        travel = self.options["speed"] * self.options["dt"] * self.max_steps
        lo = min(20.0, 0.25 * length)
        hi = max(lo, length - travel - 10.0)
        return float(self.np_random.uniform(lo, hi))

    def _markings_spanned(self) -> np.ndarray:
        """Which markings (edges included) lie strictly inside the ego footprint's lateral extent."""
        lo, hi = self.ego.footprint_d
        marks = self.layout.marking_offsets
        return (lo < marks) & (marks < hi)

    def _info(self, invasions: int, collision: int) -> dict[str, Any]:
        length = self._active.geometry.length
        return {
            "lane_invasion": invasions,
            "collision": collision,
            "route_id": self._active.route.route_id,
            "route_completion": float(np.clip((self._s_best - self._s_spawn) / length, 0.0, 1.0)),
            "distance_m": self._odometer,
            "speed": float(self.ego.speed),
            "collision_with": self._collision_with,
            "outside_lanes_m": self._outside_lanes,
            "driving_state": state_vector(self.driving_state()),
        }
