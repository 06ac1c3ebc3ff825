"""The ``bullet`` env: first-person, steering-only driving along CARLA leaderboard routes, in pybullet.

The road is the ``highway`` env's road, in 3D: each route's centre line
(:attr:`offenc_bench.routes.Route.centerline`, Hermite curves through the waypoints that follow their
yaws) is the reference line of a multi-lane, one-way road (:mod:`offenc_bench_plugins.envs.road`) with
lane markings (dashed between lanes, solid edge lines), shoulders, concrete barriers, a verge, and lamp
posts, trees, buildings and parked cars beyond the barriers. A first-person RGB camera sits on the ego
car's windscreen; its height, field of view and downward pitch are options. pybullet's TinyRenderer, in
a headless DIRECT client, draws everything that stands on the ground
(:mod:`~offenc_bench_plugins.envs.bullet_scene`, :mod:`~offenc_bench_plugins.envs.bullet_render`); the
flat ground itself (asphalt, markings, shoulders, verge) is painted per pixel in numpy, which is several
times cheaper than rasterising it (:mod:`~offenc_bench_plugins.envs.bullet_ground`). The sky is a
panorama that turns with the car; distant things fade into haze. The harness stacks four frames.

Driving is simulated in plain Python from the geometry, never from pixels
(:mod:`~offenc_bench_plugins.envs.bullet_traffic`): the ego is highway-env's kinematic bicycle, steered
by the policy, with an IDM autopilot holding the target speed and braking for any vehicle ahead that
overlaps its path (so the autopilot alone never rear-ends a stopped car in its lane); traffic cars
follow their lanes at IDM speeds and never change lanes. pybullet only draws.

Episodes start at a random place along a random route (seeded through ``reset(seed=...)``), chosen so
the rest of the route is long enough for ``max_steps`` at the target speed when the route allows it;
the reset option ``route_id`` picks the route instead, and ``spawn_s`` (metres along it) the start,
as an evaluation that drives a whole route from its beginning does.

Per-step ``info`` (the ``highway`` env's, computed the same way from the same geometry):

* ``lane_invasion``: how many lane markings or edge lines the ego's footprint started to overlap this
  step (rising edges, like CARLA's lane-invasion sensor); staying in lane gives 0.
* ``collision``: 1 when the ego touched a vehicle, or reached a barrier (``shoulder`` metres beyond the
  edge line), else 0. A collision terminates the episode.
* ``route_id``, ``route_completion`` (route length driven since the spawn, as a fraction of the route's
  length, in [0, 1]), ``distance_m`` (odometer since the spawn), ``speed`` (m/s).
* ``collision_with``: ``"vehicle"``, ``"layout"`` (a barrier) or None, the CARLA leaderboard's
  collision classes; ``outside_lanes_m``: metres driven since the spawn with the footprint over an edge
  line (CARLA's "outside route lanes").

Reward: ``reward.lane_invasion * info["lane_invasion"] + reward.collision * info["collision"]`` (the
paper: -2 per invasion, -30 per collision). ``max_steps`` steps or the end of the route truncate.

Looks: the default :class:`~offenc_bench_plugins.envs.bullet_look.Appearance` (a clear day), or with
the option ``randomize_appearance=1`` a new random one per episode (sky, light, road, marking, barrier
and verge colours, surface textures, facades, trees, cars, haze), drawn from the episode's seed; the
driving is the same either way. Roadside objects and parked cars are placed per route, not per episode.
``driving_state()`` gives the ego's ground truth (lateral offset from its lane centre, heading error,
gap to the vehicle ahead) with the ``highway`` env's keys. Two constructor arguments that are not suite
options serve the offline video corpus: the argument ``appearance`` (a fixed look) and ``labels=True``
(each frame's :class:`~offenc_bench_plugins.envs.topdown_render.SceneLabels` in ``env.labels``: drivable
area and lane paint from the painted ground, vehicle boxes from the segmentation mask).

Options (suite ``env.options``; unknown names and out-of-range values raise ``ValueError``):

=========================  =======  ================================================================
option                     default  meaning
=========================  =======  ================================================================
``image_size``             128      frame height and width (px), an integer in [16, 512]
``fov``                    90       the camera's field of view (degrees, vertical = horizontal), in [30, 120]
``camera_height``          1.6      camera height above the road (m), in [0.5, 5]
``camera_pitch``           4.0      how far the camera looks down (degrees), in [-10, 45]
``view_distance``          120.0    farthest the camera sees (m), in [20, 500]; farther costs speed
``lanes``                  3        number of lanes, an integer in [1, 6]; the ego spawns in any one
``lane_width``             3.5      lane width (m), in [2.5, 6]
``shoulder``               1.0      paved strip between edge line and barrier (m), in [0.3, 5]
``traffic``                1.0      traffic cars per 100 m of lane along the ego's stretch, in [0, 8]
``parked``                 3.0      cars parked behind the barriers per 100 m of each side, in [0, 20]
``roadside``               1.0      lamp posts, trees and buildings per 10 m of each side, in [0, 4]
``speed``                  8.0      autopilot target speed (m/s), in [1, 30]; traffic: 0.7-1.1x it
``dt``                     0.1      simulated seconds per step, in [0.02, 0.5]
``max_steer``              0.785    steering angle (rad) at action +-1, in [0.05, 1.047]
``spawn_jitter``           0.5      spawn noise, lateral +-j m and heading +-0.1*j rad, in [0, 2]
``stopped_vehicle_ahead``  0.0      a stopped car this far (m) ahead in the ego's lane, in [0, 500];
                                    0 = none (the autopilot's braking test case)
``randomize_appearance``   0        1 = a random look every episode, 0 = the fixed look; 0 or 1
=========================  =======  ================================================================
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from offenc_bench_plugins.envs.bullet_look import Appearance, sample_appearance
from offenc_bench_plugins.envs.bullet_render import BulletRenderer, CarPose
from offenc_bench_plugins.envs.bullet_scene import RouteScene, SceneBuilder
from offenc_bench_plugins.envs.bullet_traffic import Car, EgoCar, collides, path_gaps, step_all
from offenc_bench_plugins.envs.common import (
    Option,
    check_episode_args,
    resolve_routes,
    state_vector,
    validate_table,
)
from offenc_bench_plugins.envs.highway import SPAWN_GAP, TRAFFIC_SPEED_RANGE
from offenc_bench_plugins.envs.road import RoadLayout, RouteGeometry
from offenc_bench_plugins.envs.topdown_render import SceneLabels

from offenc_bench import EnvSpec, RewardCoefficients, hookimpl
from offenc_bench.plugin_utils import CURVATURE_LOOKAHEAD, Route

ENV_ID = "offenc_bench/Bullet-v0"

OPTIONS: dict[str, Option] = {
    "image_size": Option(128, 16, 512, integer=True),
    "fov": Option(90.0, 30.0, 120.0),
    "camera_height": Option(1.6, 0.5, 5.0),
    "camera_pitch": Option(4.0, -10.0, 45.0),
    "view_distance": Option(120.0, 20.0, 500.0),
    "lanes": Option(3, 1, 6, integer=True),
    "lane_width": Option(3.5, 2.5, 6.0),
    "shoulder": Option(1.0, 0.3, 5.0),
    "traffic": Option(1.0, 0.0, 8.0),
    "parked": Option(3.0, 0.0, 20.0),
    "roadside": Option(1.0, 0.0, 4.0),
    "speed": Option(8.0, 1.0, 30.0),
    "dt": Option(0.1, 0.02, 0.5),
    "max_steer": Option(0.785, 0.05, 1.047),
    "spawn_jitter": Option(0.5, 0.0, 2.0),
    "stopped_vehicle_ahead": Option(0.0, 0.0, 500.0),
    "randomize_appearance": Option(0, 0, 1, integer=True),
}


def validate_options(options: Mapping[str, Any]) -> dict[str, float | int]:
    """All options with defaults filled in; unknown names or bad values raise ``ValueError``."""
    return validate_table("bullet", OPTIONS, options)


@dataclass
class _RouteAssets:
    """What a route needs, built once per env the first time the route is drawn (chunks lazily)."""

    route: Route
    geometry: RouteGeometry
    scene: RouteScene


class BulletDrivingEnv(gymnasium.Env):
    """First-person steering-only driving along CARLA routes in pybullet; see the module docstring.

    Args:
        routes: routes to spawn on; default: ``route_ids`` of ``route_file``.
        route_file: a CARLA route XML path or packaged name; default ``routes_training.xml``.
        route_ids: ids to use from ``route_file``; default ``31, 35, 46``.
        max_steps: steps after which an episode is truncated.
        reward: reward per event; default the paper's (-2 per lane invasion, -30 per collision).
        render_mode: None or ``"rgb_array"`` (``render()`` returns the last observation).
        appearance: the look when ``randomize_appearance`` is 0; default ``Appearance()``.
        labels: also compute each frame's :class:`SceneLabels` into ``self.labels`` (costs a little).
        **options: see the module docstring.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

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
        self.options = validate_options(options)
        self.routes = resolve_routes(routes, route_file, route_ids)
        self.max_steps, self.reward_coefficients = check_episode_args(
            max_steps, reward, render_mode, self.metadata["render_modes"]
        )
        if appearance is not None and not isinstance(appearance, Appearance):
            raise ValueError(f"appearance must be a bullet_look.Appearance, got {appearance!r}")
        self.render_mode = render_mode
        o = self.options
        self.layout = RoadLayout(lanes=o["lanes"], lane_width=o["lane_width"], shoulder=o["shoulder"])
        self.base_appearance = appearance or Appearance()
        self.appearance = self.base_appearance
        self.with_labels = bool(labels)
        self.labels: SceneLabels | None = None
        # steps per second, exactly: the frame interval every clip of the study shares (data/frame_rate.py)
        self.metadata = {**self.metadata, "render_fps": 1 / o["dt"]}
        size = o["image_size"]
        self.observation_space = gymnasium.spaces.Box(0, 255, (size, size, 3), dtype=np.uint8)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
        self._assets: dict[int, _RouteAssets] = {}
        self._renderer: BulletRenderer | None = None  # the pybullet client starts at the first reset
        self.cars: list[Car] = []
        self.ego: EgoCar | None = None
        self._active: _RouteAssets | None = None
        self._frame: np.ndarray | None = None

    # -- episode -------------------------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        route_id = options.pop("route_id", None)
        spawn_s = options.pop("spawn_s", None)
        if options:
            raise ValueError(f"unknown reset option(s) {sorted(options)}; allowed: route_id, spawn_s")
        if route_id is None:
            index = int(self.np_random.integers(len(self.routes)))
        else:
            ids = [r.route_id for r in self.routes]
            if str(route_id) not in ids:
                raise ValueError(f"route_id {route_id!r} is not one of {ids}")
            index = ids.index(str(route_id))
        assets = self._route_assets(index)
        length = assets.geometry.length
        if spawn_s is not None and not (
            isinstance(spawn_s, (int, float)) and not isinstance(spawn_s, bool) and 0 <= spawn_s < length
        ):  # checked before any state changes, so a bad call leaves the env as it was
            raise ValueError(
                f"spawn_s must be a distance along the route in [0, {length:.0f}) m, got {spawn_s!r}"
            )
        self._active = assets
        o, rng = self.options, self.np_random
        geometry = assets.geometry

        s0 = self._spawn_s(geometry.length) if spawn_s is None else float(spawn_s)
        lane = int(rng.integers(self.layout.lanes))
        jitter = o["spawn_jitter"]
        d0 = float(self.layout.lane_offsets[lane] + rng.uniform(-jitter, jitter))
        heading = geometry.heading_at(s0) + float(rng.uniform(-0.1 * jitter, 0.1 * jitter))
        self.ego = EgoCar(geometry, self.layout, s0, d0, heading, o["speed"], o["max_steer"])
        self.cars = [self.ego]
        self._spawn_traffic(s0, lane)
        # The look is drawn from its own stream, so switching randomisation on leaves the spawn alone.
        look_seed = int(rng.integers(2**31))
        if o["randomize_appearance"]:
            self.appearance = sample_appearance(np.random.default_rng(look_seed))
        else:
            self.appearance = self.base_appearance
        if self._renderer is None:
            self._renderer = BulletRenderer(
                self.layout,
                o["image_size"],
                o["fov"],
                o["camera_height"],
                o["camera_pitch"],
                o["view_distance"],
            )
        self._renderer.set_scene(index, assets.scene, self.appearance)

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
        command = np.asarray(action, dtype=np.float64).reshape(-1)
        if command.size != 1 or not np.isfinite(command[0]):
            raise ValueError(f"action must be one finite steering value in [-1, 1], got {action!r}")
        ego, geometry = self.ego, self._active.geometry
        ego.steer(float(np.clip(command[0], -1.0, 1.0)))
        before = ego.position.copy()
        step_all(self.cars, self.options["dt"])
        self._steps += 1
        moved = float(np.hypot(*(ego.position - before)))
        self._odometer += moved
        if max(-ego.footprint_d[0], ego.footprint_d[1]) > self.layout.half_width:  # over an edge line
            self._outside_lanes += moved
        self._s_best = max(self._s_best, ego.s)
        # Traffic past the end of the route has left the scene.
        end = geometry.length + 10.0
        self.cars = [c for c in self.cars if c is ego or c.s < end]

        spanned = self._markings_spanned()
        invasions = int(np.count_nonzero(spanned & ~self._spanned))
        self._spanned = spanned
        beyond_barrier = max(-ego.footprint_d[0], ego.footprint_d[1]) >= self.layout.barrier_offset
        hit_vehicle = collides(ego, self.cars)
        collision = int(hit_vehicle or beyond_barrier)
        self._collision_with = "vehicle" if hit_vehicle else "layout" if beyond_barrier else None
        c = self.reward_coefficients
        reward = float(c.lane_invasion * invasions + c.collision * collision)
        terminated = bool(collision)
        at_end = ego.s >= geometry.length - ego.LENGTH / 2
        truncated = not terminated and (self._steps >= self.max_steps or at_end)
        self._frame = self._render_frame()
        return self._frame, reward, terminated, truncated, self._info(invasions, collision)

    def render(self) -> np.ndarray | None:
        """The last observation (``render_mode="rgb_array"``); None without a render mode."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() without render_mode; construct with render_mode='rgb_array'")
            return None
        return None if self._frame is None else self._frame.copy()

    def close(self) -> None:
        """Disconnect the pybullet client (a later ``reset()`` starts a new one)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- ground truth --------------------------------------------------------------------------------------

    @property
    def geometry(self) -> RouteGeometry:
        """The current route's geometry (Frenet projection and poses); call ``reset()`` first."""
        if self._active is None:
            raise RuntimeError("call reset() before asking for the route geometry")
        return self._active.geometry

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
        gaps = path_gaps(self.cars)[self.cars.index(ego)]
        j = int(gaps.argmin())
        gap = float(gaps[j]) - (ego.LENGTH + self.cars[j].LENGTH) / 2 if gaps[j] < math.inf else math.inf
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

    def _route_assets(self, index: int) -> _RouteAssets:
        assets = self._assets.get(index)
        if assets is None:
            route = self.routes[index]
            geometry = RouteGeometry(route.centerline, route.arc_length)
            o = self.options
            builder = SceneBuilder(
                geometry, self.layout, f"{route.town}/{route.route_id}", o["roadside"], o["parked"]
            )
            assets = _RouteAssets(route, geometry, builder.build())
            self._assets[index] = assets
        return assets

    def _spawn_s(self, length: float) -> float:
        """A random start ``s`` that leaves room for ``max_steps`` at the target speed, if the route does."""
        travel = self.options["speed"] * self.options["dt"] * self.max_steps
        lo = min(20.0, 0.25 * length)
        hi = max(lo, length - travel - 10.0)
        return float(self.np_random.uniform(lo, hi))

    def _spawn_traffic(self, s0: float, ego_lane: int) -> None:
        """Traffic along the stretch the episode can reach, plus the optional stopped car ahead of the ego.

        The ``highway`` env's rule: per lane the gaps are ``SPAWN_GAP`` plus an exponential draw, so a lane
        holds ``traffic`` cars per 100 m on average; nobody starts right beside or just ahead of the ego,
        or on the stopped car.
        """
        o, rng, geometry = self.options, self.np_random, self._active.geometry
        stopped_at = s0 + o["stopped_vehicle_ahead"] if o["stopped_vehicle_ahead"] > 0 else None
        colours = 64  # colour draws index the appearance's car colours modulo their number
        if o["traffic"] > 0:
            travel = o["speed"] * o["dt"] * self.max_steps
            lo, hi = max(s0 - 50.0, 0.0), min(s0 + travel + 60.0, geometry.length)
            mean_gap = 100.0 / o["traffic"]
            for lane in range(self.layout.lanes):
                offset = float(self.layout.lane_offsets[lane])
                keep_out = (s0 - 25.0, s0 + 30.0) if lane == ego_lane else (s0 - 10.0, s0 + 10.0)
                s = lo + float(rng.uniform(0.0, mean_gap))
                while s < hi:
                    clear = not keep_out[0] < s < keep_out[1]
                    if stopped_at is not None and lane == ego_lane:
                        clear = clear and abs(s - stopped_at) > SPAWN_GAP
                    # Draw speed and colour for every slot, so one option does not reshuffle the others.
                    speed = o["speed"] * float(rng.uniform(*TRAFFIC_SPEED_RANGE))
                    colour = int(rng.integers(colours))
                    if clear:
                        self.cars.append(Car(geometry, s, offset, speed, "traffic", colour))
                    s += SPAWN_GAP + float(rng.exponential(max(mean_gap - SPAWN_GAP, 0.1)))
        if stopped_at is not None:
            offset = float(self.layout.lane_offsets[ego_lane])
            self.cars.append(Car(geometry, stopped_at, offset, 0.0, "stopped", 1))

    def _markings_spanned(self) -> np.ndarray:
        """Which markings (edges included) lie strictly inside the ego footprint's lateral extent."""
        lo, hi = self.ego.footprint_d
        marks = self.layout.marking_offsets
        return (lo < marks) & (marks < hi)

    def _render_frame(self) -> np.ndarray:
        ego, palette = self.ego, self.appearance.cars
        cars = [
            CarPose(
                float(c.position[0]), float(c.position[1]), float(c.heading), palette[c.colour % len(palette)]
            )
            for c in self.cars
            if c is not ego
        ]
        frame, labels = self._renderer.render(
            float(ego.position[0]), float(ego.position[1]), float(ego.heading), cars, labels=self.with_labels
        )
        self.labels = labels
        return frame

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


def make_env(
    *,
    routes: Sequence[Route],
    max_steps: int,
    reward: RewardCoefficients,
    render_mode: str | None = None,
    **options: Any,
) -> BulletDrivingEnv:
    """The :class:`~offenc_bench.contracts.EnvSpec` factory: a :class:`BulletDrivingEnv` on ``routes``."""
    return BulletDrivingEnv(
        routes=routes, max_steps=max_steps, reward=reward, render_mode=render_mode, **options
    )


@hookimpl
def register_envs(register) -> None:
    from offenc_bench_plugins.envs import bullet_recorder

    register(
        EnvSpec(
            name="bullet",
            make=make_env,
            description="pybullet first-person camera on CARLA routes, lanes, traffic, scenery; steering only",
            recorder=bullet_recorder.RECORDER,
        )
    )


def register_gymnasium_env() -> None:
    """Make ``gymnasium.make("offenc_bench/Bullet-v0", **kwargs)`` work; a no-op when already registered."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="offenc_bench_plugins.envs.bullet:BulletDrivingEnv")


register_gymnasium_env()
