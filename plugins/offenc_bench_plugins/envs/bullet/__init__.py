"""The ``bullet`` env: first-person, steering-only driving along CARLA leaderboard routes, in pybullet.

The road is the ``highway`` env's road, in 3D: each route's centre line
(:attr:`offenc_bench.suite.routes.Route.centerline`, Hermite curves through the waypoints that follow their
yaws) is the reference line of a multi-lane, one-way road (:mod:`offenc_bench.route_env.road`) with
lane markings (dashed between lanes, solid edge lines), shoulders, concrete barriers, a verge, and lamp
posts, trees, buildings and parked cars beyond the barriers. A first-person RGB camera sits on the ego
car's windscreen; its height, field of view and downward pitch are options. pybullet's TinyRenderer, in
a headless DIRECT client, draws everything that stands on the ground
(:mod:`~offenc_bench_plugins.envs.bullet.scene`, :mod:`~offenc_bench_plugins.envs.bullet.render`); the
flat ground itself (asphalt, markings, shoulders, verge) is painted per pixel in numpy, which is several
times cheaper than rasterising it (:mod:`~offenc_bench_plugins.envs.bullet.ground`). The sky is a
panorama that turns with the car; distant things fade into haze. The harness stacks four frames.

Driving is simulated in plain Python from the geometry, never from pixels
(:mod:`~offenc_bench_plugins.envs.bullet.traffic`): the ego is highway-env's kinematic bicycle, steered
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

Looks: the default :class:`~offenc_bench_plugins.envs.bullet.look.Appearance` (a clear day), or with
the option ``randomize_appearance=1`` a new random one per episode (sky, light, road, marking, barrier
and verge colours, surface textures, facades, trees, cars, haze), drawn from the episode's seed; the
driving is the same either way. Roadside objects and parked cars are placed per route, not per episode.
``driving_state()`` gives the ego's ground truth (lateral offset from its lane centre, heading error,
gap to the vehicle ahead) with the ``highway`` env's keys. Two constructor arguments that are not suite
options serve the offline video corpus: the argument ``appearance`` (a fixed look) and ``labels=True``
(each frame's :class:`~offenc_bench.route_env.topdown.SceneLabels` in ``env.labels``: drivable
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
``renderer``               auto     ``tiny`` (TinyRenderer, this CPU core), ``egl`` (pybullet's EGL
                                    plugin: the GPU's OpenGL) or ``auto`` (EGL where an NVIDIA GPU is)
=========================  =======  ================================================================
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from offenc_bench import EnvSpec, RewardCoefficients, hookimpl
from offenc_bench.plugin_utils import (
    Option,
    Route,
    choice_option,
    int_option,
    number_option,
    validate_options,
)
from offenc_bench.route_env.base import RouteDrivingEnv
from offenc_bench.route_env.common import RouteEnvMaker, register_gymnasium_env
from offenc_bench.route_env.road import RouteGeometry
from offenc_bench_plugins.envs.bullet.look import Appearance, sample_appearance
from offenc_bench_plugins.envs.bullet.render import BulletRenderer, CarPose, resolve_renderer
from offenc_bench_plugins.envs.bullet.scene import RouteScene, SceneBuilder
from offenc_bench_plugins.envs.bullet.traffic import Car, EgoCar, collides, path_gaps, step_all

ENV_ID = "offenc_bench/Bullet-v0"

OPTIONS: dict[str, Option] = {
    "image_size": int_option(128, 16, 512),
    "fov": number_option(90.0, 30.0, 120.0),
    "camera_height": number_option(1.6, 0.5, 5.0),
    "camera_pitch": number_option(4.0, -10.0, 45.0),
    "view_distance": number_option(120.0, 20.0, 500.0),
    "lanes": int_option(3, 1, 6),
    "lane_width": number_option(3.5, 2.5, 6.0),
    "shoulder": number_option(1.0, 0.3, 5.0),
    "traffic": number_option(1.0, 0.0, 8.0),
    "parked": number_option(3.0, 0.0, 20.0),
    "roadside": number_option(1.0, 0.0, 4.0),
    "speed": number_option(8.0, 1.0, 30.0),
    "dt": number_option(0.1, 0.02, 0.5),
    "max_steer": number_option(0.785, 0.05, 1.047),
    "spawn_jitter": number_option(0.5, 0.0, 2.0),
    "stopped_vehicle_ahead": number_option(0.0, 0.0, 500.0),
    "randomize_appearance": int_option(0, 0, 1),
    # TinyRenderer on the CPU, or pybullet's EGL plugin (the GPU's OpenGL); auto: EGL where an NVIDIA GPU is
    "renderer": choice_option("auto", ("auto", "tiny", "egl")),
}


def resolve_options(options: Mapping[str, Any]) -> dict[str, float | int]:
    """All options with defaults filled in; unknown names or bad values raise ``ValueError``."""
    return validate_options("bullet", OPTIONS, options)


@dataclass
class _RouteAssets:
    """What a route needs, built once per env the first time the route is drawn (chunks lazily)."""

    route: Route
    geometry: RouteGeometry
    scene: RouteScene


class BulletDrivingEnv(RouteDrivingEnv):
    """First-person steering-only driving along CARLA routes in pybullet; see the module docstring.

    Args: those of :class:`RouteDrivingEnv` (``routes``, ``route_file``, ``route_ids``, ``max_steps``,
    ``reward``, ``render_mode``, ``labels``), and
        appearance: the look when ``randomize_appearance`` is 0; default ``Appearance()``.
        **options: see the module docstring.

    The episode, its bookkeeping and its ``info`` are :class:`RouteDrivingEnv`'s; this class supplies
    the kinematic traffic, the pybullet scene and the first-person camera.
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
        options = resolve_options(options)
        if appearance is not None and not isinstance(appearance, Appearance):
            raise ValueError(f"appearance must be a bullet.look.Appearance, got {appearance!r}")
        super().__init__(routes, route_file, route_ids, max_steps, reward, render_mode, labels, options)
        self.base_appearance = appearance or Appearance()
        self.appearance = self.base_appearance
        self._renderer: BulletRenderer | None = None  # the pybullet client starts at the first reset
        #: the camera's rasteriser, ``tiny`` or ``egl`` (the ``renderer`` option with ``auto`` resolved here)
        self.renderer = resolve_renderer(self.options["renderer"])
        self.cars: list[Car] = []

    @property
    def vehicles(self) -> list[Any]:
        return self.cars

    @vehicles.setter
    def vehicles(self, value: list[Any]) -> None:
        self.cars = value

    def _place_ego(self, assets: _RouteAssets, s0: float, d0: float, heading: float) -> None:
        o = self.options
        self.ego = EgoCar(assets.geometry, self.layout, s0, d0, heading, o["speed"], o["max_steer"])
        self.cars = [self.ego]

    def _after_spawn(self, index: int, assets: _RouteAssets) -> None:
        o, rng = self.options, self.np_random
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
                renderer=self.renderer,
            )
        self._renderer.set_scene(index, assets.scene, self.appearance)

    def _advance(self) -> None:
        step_all(self.cars, self.options["dt"])

    def _hit_vehicle(self) -> bool:
        return bool(collides(self.ego, self.cars))

    def _path_gaps(self, vehicles: list[Any]) -> np.ndarray:
        return path_gaps(vehicles)

    def close(self) -> None:
        """Disconnect the pybullet client (a later ``reset()`` starts a new one)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- ground truth --------------------------------------------------------------------------------------

    # -- helpers -------------------------------------------------------------------------------------------

    def _build_assets(self, route: Route, geometry: RouteGeometry) -> _RouteAssets:
        o = self.options
        builder = SceneBuilder(geometry, self.layout, f"{route.town}/{route.route_id}", o["roadside"], o["parked"])
        return _RouteAssets(route, geometry, builder.build())

    def _spawn_traffic(self, s0: float, ego_lane: int) -> None:
        """Kinematic cars at the base's traffic slots (the ``highway`` env's rule), plus the optional
        stopped car ahead of the ego; colour indices pick the appearance's car colours modulo their number."""
        geometry, offsets = self._active.geometry, self.layout.lane_offsets
        for lane, s, speed, colour in self._traffic_slots(s0, ego_lane, 64):
            self.cars.append(Car(geometry, s, float(offsets[lane]), speed, "traffic", colour))
        stopped_at = self._stopped_at(s0)
        if stopped_at is not None:
            self.cars.append(Car(geometry, stopped_at, float(offsets[ego_lane]), 0.0, "stopped", 1))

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


#: The :class:`~offenc_bench.contracts.EnvSpec` factory: a :class:`BulletDrivingEnv` on ``routes``.
make_env = RouteEnvMaker(BulletDrivingEnv)


@hookimpl
def register_envs(register) -> None:
    from offenc_bench_plugins.envs.bullet import recorder as bullet_recorder

    register(
        EnvSpec(
            name="bullet",
            make=make_env,
            description="pybullet first-person camera on CARLA routes, lanes, traffic, scenery; steering only",
            recorder=bullet_recorder.RECORDER,
        )
    )


# gymnasium.make("offenc_bench/Bullet-v0") works once this module is imported
register_gymnasium_env(ENV_ID, BulletDrivingEnv)
