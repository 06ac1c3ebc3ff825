"""The ``highway`` env: steering-only driving along CARLA leaderboard routes, on highway-env's road model.

Each route's centre line (:attr:`offenc_bench.suite.routes.Route.centerline`) is the reference line of a
multi-lane, one-way road with paved shoulders and barriers (:mod:`offenc_bench.route_env.road`). The
ego car is highway-env's kinematic bicycle model; the policy steers it and an IDM autopilot holds the
target speed, braking for any vehicle ahead that overlaps the ego's path (so the autopilot alone never
rear-ends a stopped car in its lane). Traffic cars drive along their lanes with highway-env's IDM speed
control and do not change lanes. The observation is one RGB frame from an ego-rotated top-down camera,
rendered in numpy (:mod:`offenc_bench.route_env.topdown`); the harness stacks four.

Episodes start at a random place along a random route (seeded through ``reset(seed=...)``), chosen so
the rest of the route is long enough for ``max_steps`` at the target speed when the route allows it.
``reset(options={"route_id": "35"})`` picks the route instead, and ``"spawn_s"`` (metres along it) the start,
as an evaluation that drives a whole route from its beginning does.

Per-step ``info`` (all geometric, not pixel-based):

* ``lane_invasion``: how many lane markings or road edges (the edge lines) the ego's footprint started to
  overlap this step (rising edges, like CARLA's lane-invasion sensor); staying in lane gives 0.
* ``collision``: 1 when the ego touched a vehicle, or reached the barrier (``shoulder`` metres beyond
  the edge line), else 0. A collision terminates the episode.
* ``route_id``, ``route_completion`` (route length driven since the spawn, as a fraction of the route's
  length, in [0, 1]), ``distance_m`` (odometer since the spawn), ``speed`` (m/s).
* ``collision_with``: ``"vehicle"``, ``"layout"`` (the barrier) or None, the CARLA leaderboard's
  collision classes; ``outside_lanes_m``: metres driven since the spawn with the footprint over an edge
  line (CARLA's "outside route lanes").

``driving_state()`` gives the ego's ground truth (lateral offset from its lane centre, heading error,
gap to the vehicle ahead), for linear probes and the offline video corpus. Two constructor arguments that
are not suite options serve that corpus (:mod:`offenc_bench.data.corpus`): ``appearance`` (a
:class:`~offenc_bench.route_env.topdown.Appearance`; default the look below) and ``labels=True``
(each frame's :class:`~offenc_bench.route_env.topdown.SceneLabels` in ``env.labels``).

Reward: ``reward.lane_invasion * info["lane_invasion"] + reward.collision * info["collision"]`` (the
paper: -2 per invasion, -30 per collision). ``max_steps`` steps or the end of the route truncate.

Options (suite ``env.options``; unknown names and out-of-range values raise ``ValueError``):

=========================  =======  ================================================================
option                     default  meaning
=========================  =======  ================================================================
``image_size``             64       frame height and width (px), an integer in [16, 512]
``lanes``                  3        number of lanes, an integer in [1, 6]; the ego spawns in any one
``lane_width``             3.5      lane width (m), in [2.5, 6]
``shoulder``               1.0      paved strip between edge line and barrier (m), in [0.3, 5]
``traffic``                1.0      traffic cars per 100 m of lane along the ego's stretch, in [0, 8]
``speed``                  8.0      autopilot target speed (m/s), in [1, 30]; traffic: 0.7-1.1x it
``dt``                     0.1      simulated seconds per step, in [0.02, 0.5]
``max_steer``              0.785    steering angle (rad) at action +-1, in [0.05, 1.047]
``view_ahead``             28.0     metres visible ahead of the ego's centre, in [5, 200]
``view_behind``            12.0     metres visible behind it, in [0, 100]; the view is square
``spawn_jitter``           0.5      spawn noise, lateral +-j m and heading +-0.1*j rad, in [0, 2]
``stopped_vehicle_ahead``  0.0      a stopped car this far (m) ahead in the ego's lane, in [0, 500];
                                    0 = none (the autopilot's braking test case)
=========================  =======  ================================================================
"""

from __future__ import annotations

import os

# pygame renders black frames with SDL's "dummy" driver; set ours before highway-env can import pygame.
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import math  # noqa: E402
from collections.abc import Mapping, Sequence  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
from highway_env.road.road import Road  # noqa: E402
from highway_env.vehicle.behavior import IDMVehicle  # noqa: E402
from highway_env.vehicle.kinematics import Vehicle  # noqa: E402

from offenc_bench import EnvSpec, RewardCoefficients, hookimpl  # noqa: E402
from offenc_bench.plugin_utils import Option, Route, int_option, number_option, validate_options  # noqa: E402
from offenc_bench.route_env.base import RouteDrivingEnv  # noqa: E402
from offenc_bench.route_env.common import RouteEnvMaker, register_gymnasium_env  # noqa: E402
from offenc_bench.route_env.road import RouteGeometry, RouteNetwork  # noqa: E402
from offenc_bench.route_env.topdown import (  # noqa: E402
    Appearance,
    Car,
    EgoViewRenderer,
)

ENV_ID = "offenc_bench/Highway-v0"


# -- options -----------------------------------------------------------------------------------------------


OPTIONS: dict[str, Option] = {
    "image_size": int_option(64, 16, 512),
    "lanes": int_option(3, 1, 6),
    "lane_width": number_option(3.5, 2.5, 6.0),
    "shoulder": number_option(1.0, 0.3, 5.0),
    "traffic": number_option(1.0, 0.0, 8.0),
    "speed": number_option(8.0, 1.0, 30.0),
    "dt": number_option(0.1, 0.02, 0.5),
    "max_steer": number_option(0.785, 0.05, 1.047),
    "view_ahead": number_option(28.0, 5.0, 200.0),
    "view_behind": number_option(12.0, 0.0, 100.0),
    "spawn_jitter": number_option(0.5, 0.0, 2.0),
    "stopped_vehicle_ahead": number_option(0.0, 0.0, 500.0),
}


def resolve_options(options: Mapping[str, Any]) -> dict[str, float | int]:
    """All options with defaults filled in; unknown names or bad values raise ``ValueError``."""
    return validate_options("highway", OPTIONS, options)


# -- vehicles ----------------------------------------------------------------------------------------------

#: Extra lateral clearance (m) under which a car ahead counts as in one's path.
PATH_MARGIN = 0.3
#: A car whose route distance exceeds its straight-line distance by more than this (m) is on another
#: pass of the route: the route crosses or revisits itself there (a junction).
OTHER_PASS_SLACK = 30.0
#: How far ahead (m) drivers look for cars from another pass crossing their path.
JUNCTION_LOOKAHEAD = 20.0
#: Seconds ahead for which a crossing car's motion is extrapolated into one's path.
JUNCTION_HORIZON = 1.0


class RouteDriver:
    """Mixin for vehicles with Frenet ``(s, d)`` on a :class:`RouteRoad`: IDM against what is in the way.

    :meth:`RouteRoad.act` finds, before every step, the vehicle in each one's way (``leader``) and the
    distance along its path to it (``leader_gap``); highway-env's IDM asks that distance through
    ``lane_distance_to``.
    """

    leader: Any = None
    leader_gap: float = math.inf

    def path_acceleration(self) -> float:
        """highway-env's IDM acceleration towards the target speed, braking for the vehicle in the way."""
        accel = float(self.acceleration(self, self.leader))
        return min(max(accel, -self.ACC_MAX), self.ACC_MAX)

    def lane_distance_to(self, other: Any, lane: Any = None) -> float:
        return self.leader_gap if other is self.leader else other.s - self.s


class LaneFollower(RouteDriver, IDMVehicle):
    """A traffic car that moves exactly along its lane, with highway-env's IDM for its speed.

    It keeps its own Frenet coordinates ``(s, d)``, so crossings and revisited stretches of a route never
    confuse it, and it never changes lanes.
    """

    def __init__(
        self, road: RouteRoad, lane: int, s: float, speed: float, colour: tuple[int, int, int]
    ) -> None:
        network = road.network
        self.route_lane = network.get_lane(network.lane_index(lane))
        super().__init__(
            road,
            self.route_lane.position(s, 0.0),
            self.route_lane.heading_at(s),
            speed,
            target_lane_index=network.lane_index(lane),
            target_speed=speed,
            enable_lane_change=False,
        )
        self.lane_index, self.lane = network.lane_index(lane), self.route_lane
        self.s, self.d = s, self.route_lane.offset
        self.colour = colour
        self.check_collisions = False  # the ego checks its own collisions; traffic keeps its IDM gaps

    def act(self, action: Any = None) -> None:
        self.action = {"steering": 0.0, "acceleration": self.path_acceleration()}

    def step(self, dt: float) -> None:
        self.timer += dt
        speed = max(self.speed + self.action["acceleration"] * dt, 0.0)
        self.s += 0.5 * (self.speed + speed) * dt
        self.speed = speed
        x, y, self.heading = self.route_lane.geometry.pose(self.s, self.d)
        self.position = np.array([x, y])


class StoppedVehicle(LaneFollower):
    """A car standing still in its lane (a breakdown): the autopilot's braking test case."""

    def act(self, action: Any = None) -> None:
        self.speed = 0.0
        self.action = {"steering": 0.0, "acceleration": 0.0}


class EgoVehicle(RouteDriver, IDMVehicle):
    """The agent's car: highway-env's kinematic bicycle, steered by the policy, IDM autopilot for speed.

    After every step it tracks its Frenet coordinates with a local projection (from the previous vertex)
    and the lateral extent of its footprint, ``footprint_d = (min d, max d)`` over its four corners.
    """

    def __init__(
        self, road: RouteRoad, s: float, d: float, heading: float, speed: float, max_steer: float
    ) -> None:
        geometry = road.network.geometry
        self.vertex = geometry.vertex_at(s)
        super().__init__(
            road, geometry.position(s, d), heading, speed, target_speed=speed, enable_lane_change=False
        )
        self.max_steer = max_steer
        self.steering = 0.0
        self.on_state_update()

    def steer(self, command: float) -> None:
        """Set the steering command in [-1, 1] (positive turns left) for the next steps."""
        self.steering = command * self.max_steer

    def act(self, action: Any = None) -> None:
        Vehicle.act(self, {"steering": self.steering, "acceleration": self.path_acceleration()})

    def step(self, dt: float) -> None:
        super().step(dt)
        self.speed = max(self.speed, 0.0)  # braking stops the car; it never reverses

    def on_state_update(self) -> None:
        network: RouteNetwork = self.road.network
        c, s = math.cos(self.heading), math.sin(self.heading)
        hl, hw = self.LENGTH / 2, self.WIDTH / 2
        x, y = self.position
        points = np.array(
            [
                [x, y],
                [x + hl * c - hw * s, y + hl * s + hw * c],
                [x + hl * c + hw * s, y + hl * s - hw * c],
                [x - hl * c - hw * s, y - hl * s + hw * c],
                [x - hl * c + hw * s, y - hl * s - hw * c],
            ]
        )
        along, lateral, self.vertex = network.geometry.project_near(points, self.vertex)
        self.s, self.d = float(along[0]), float(lateral[0])
        self.footprint_d = (float(lateral[1:].min()), float(lateral[1:].max()))
        self.lane_index = network.lane_index(network.layout.lane_at(self.d))
        self.lane = network.get_lane(self.lane_index)


class RouteRoad(Road):
    """highway-env's ``Road`` on a :class:`RouteNetwork`, for vehicles that know their Frenet ``(s, d)``."""

    network: RouteNetwork

    def act(self) -> None:
        """Find the vehicle in each vehicle's way (see :func:`path_gaps`), then let every vehicle act."""
        vehicles = self.vehicles
        gaps = path_gaps(vehicles)
        nearest = gaps.argmin(axis=1)
        for vehicle, row, j in zip(vehicles, gaps, nearest, strict=True):
            gap = float(row[j])
            vehicle.leader, vehicle.leader_gap = (vehicles[j], gap) if gap < math.inf else (None, math.inf)
        for vehicle in vehicles:
            vehicle.act()

    def step(self, dt: float) -> None:
        """Move every vehicle, then let those that check collisions (the ego) test against the others."""
        for vehicle in self.vehicles:
            vehicle.step(dt)
        for vehicle in self.vehicles:
            if vehicle.check_collisions:
                for other in self.vehicles:
                    vehicle.handle_collisions(other, 0.0)


def path_gaps(vehicles: Sequence[Any]) -> np.ndarray:
    """``gaps[i, j]``: the distance (m) along vehicle ``i``'s path to vehicle ``j`` in its way, else inf.

    On the same pass of the route, ``j`` is in ``i``'s way when it is ahead (by ``s``) and overlaps
    ``i``'s path sideways. A car on another pass (where the route crosses itself: a junction) is in the
    way when it is, or within :data:`JUNCTION_HORIZON` seconds will be, in the straight corridor ahead.
    """
    state = [(v.s, v.d, *v.position, v.heading, v.speed, v.WIDTH, v.LENGTH) for v in vehicles]
    s, d, x, y, heading, speed, width, length = np.array(state, dtype=np.float64).T
    ds = s[None, :] - s[:, None]
    dx, dy = x[None, :] - x[:, None], y[None, :] - y[:, None]
    clearance = (width[:, None] + width[None, :]) / 2 + PATH_MARGIN
    same_pass = np.abs(ds) <= np.hypot(dx, dy) + OTHER_PASS_SLACK
    gaps = np.where(same_pass & (ds > 0) & (np.abs(d[None, :] - d[:, None]) < clearance), ds, np.inf)
    crossing = ~same_pass
    if crossing.any():
        c, sn = np.cos(heading)[:, None], np.sin(heading)[:, None]
        vx, vy = speed * np.cos(heading), speed * np.sin(heading)
        for t in (0.0, JUNCTION_HORIZON):
            px, py = dx + vx[None, :] * t, dy + vy[None, :] * t
            forward, lateral = px * c + py * sn, py * c - px * sn
            ahead = crossing & (forward > 0) & (forward < JUNCTION_LOOKAHEAD)
            ahead &= np.abs(lateral) < clearance + length[None, :] / 2
            gaps = np.where(ahead & (forward < gaps), forward, gaps)
    np.fill_diagonal(gaps, np.inf)
    return gaps


# -- the env -----------------------------------------------------------------------------------------------


@dataclass
class _RouteAssets:
    """What a route needs, built once per env the first time the route is drawn."""

    route: Route
    geometry: RouteGeometry
    network: RouteNetwork


class HighwayDrivingEnv(RouteDrivingEnv):
    """Steering-only driving along CARLA routes with traffic; see the module docstring for the details.

    Args: those of :class:`RouteDrivingEnv` (``routes``, ``route_file``, ``route_ids``, ``max_steps``,
    ``reward``, ``render_mode``, ``labels``), and
        appearance: how the camera paints the scene; default the RL look (the video corpus uses others).
        **options: see the module docstring.

    The episode, its bookkeeping and its ``info`` are :class:`RouteDrivingEnv`'s; this class supplies
    highway-env's road and IDM traffic and the top-down camera.
    """

    def __init__(
        self,
        routes: Sequence[Route] | None = None,
        route_file: str | Path | None = None,
        route_ids: Sequence[str] | None = None,
        max_steps: int = 400,
        reward: RewardCoefficients | None = None,
        render_mode: str | None = None,
        appearance: Appearance | None = None,
        labels: bool = False,
        **options: Any,
    ) -> None:
        super().__init__(routes, route_file, route_ids, max_steps, reward, render_mode, labels,
                         resolve_options(options))
        o = self.options
        self.renderer = EgoViewRenderer(
            self.layout, o["image_size"], o["view_ahead"], o["view_behind"], appearance=appearance
        )
        self.road: RouteRoad | None = None

    @property
    def vehicles(self) -> list[Any]:
        return self.road.vehicles

    @vehicles.setter
    def vehicles(self, value: list[Any]) -> None:
        self.road.vehicles = value

    def _place_ego(self, assets: _RouteAssets, s0: float, d0: float, heading: float) -> None:
        o = self.options
        self.road = RouteRoad(network=assets.network, np_random=self.np_random)
        self.ego = EgoVehicle(self.road, s0, d0, heading, o["speed"], o["max_steer"])
        self.road.vehicles.append(self.ego)

    def _advance(self) -> None:
        self.road.act()
        self.road.step(self.options["dt"])

    def _hit_vehicle(self) -> bool:
        return bool(self.ego.crashed)

    def _path_gaps(self, vehicles: list[Any]) -> np.ndarray:
        return path_gaps(vehicles)

    # -- helpers -------------------------------------------------------------------------------------------

    def _build_assets(self, route: Route, geometry: RouteGeometry) -> _RouteAssets:
        return _RouteAssets(route, geometry, RouteNetwork(geometry, self.layout))

    def _spawn_traffic(self, s0: float, ego_lane: int) -> None:
        """IDM lane followers at the base's traffic slots, plus the optional stopped car ahead of the ego."""
        road, palette = self.road, self.renderer.appearance.traffic
        for lane, s, speed, colour in self._traffic_slots(s0, ego_lane, len(palette)):
            road.vehicles.append(LaneFollower(road, lane, s, speed, palette[colour]))
        stopped_at = self._stopped_at(s0)
        if stopped_at is not None:
            road.vehicles.append(StoppedVehicle(road, ego_lane, stopped_at, 0.0, palette[1 % len(palette)]))

    def _render_frame(self) -> np.ndarray:
        ego = self.ego
        cars = [
            Car(float(v.position[0]), float(v.position[1]), float(v.heading), v.LENGTH, v.WIDTH, v.colour)
            for v in self.road.vehicles
            if v is not ego
        ]
        x, y = ego.position
        pose = (self._active.geometry, float(x), float(y), float(ego.heading), cars)
        if self.with_labels:
            frame, self.labels = self.renderer.render_labelled(*pose)
            return frame
        return self.renderer.render(*pose)


#: The :class:`~offenc_bench.contracts.EnvSpec` factory: a :class:`HighwayDrivingEnv` on ``routes``.
make_env = RouteEnvMaker(HighwayDrivingEnv)


@hookimpl
def register_envs(register) -> None:
    from offenc_bench_plugins.envs.highway import recorder as highway_recorder

    register(
        EnvSpec(
            name="highway",
            make=make_env,
            description="highway-env traffic on CARLA routes, ego-rotated top-down RGB view, steering only",
            recorder=highway_recorder.RECORDER,
        )
    )


# gymnasium.make("offenc_bench/Highway-v0") works once this module is imported
register_gymnasium_env(ENV_ID, HighwayDrivingEnv)
