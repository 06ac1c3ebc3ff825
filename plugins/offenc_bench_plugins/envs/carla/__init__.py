"""The ``carla`` env: the same steering-only contract as ``highway``, on a real CARLA 0.9.x server.

Install the client with ``pip install 'offenc-bench[carla]'`` (the ``carla`` package; its version should
match the server's) and start a server, for example ``./CarlaUE4.sh -RenderOffScreen -carla-port=2000``.
The plugin registers and lists without the package; it is imported only when an env is constructed.
Constructing the env connects at once, so a suite whose server is down fails in ``validate`` / before
``run`` starts, with a message that says how to start one.

What the env does with the server:

* **Town**: each episode's route names its town (``<route town="Town04">``); the env loads it when the
  server has another map (tens of seconds; ``map_load_timeout``). Routes without a town use the map
  already loaded.
* **Synchronous mode** with ``fixed_delta_seconds = dt``: the env ticks the world once per step, so
  every step is ``dt`` simulated seconds whatever the machine's speed, and the camera frame belongs to
  that tick. The Traffic Manager is switched to synchronous mode too. ``close()`` restores the
  server's original settings, so a closed env never leaves a frozen server behind.
* **Spawn** at a random distance along the route (seeded through ``reset(seed=...)``, leaving room for
  ``max_steps`` at the target speed, as ``highway`` does). Routes are parsed into a right-handed frame
  (:mod:`offenc_bench.suite.routes`); the spawn pose is converted back to CARLA's left-handed frame
  (:meth:`~offenc_bench.suite.routes.Route.carla_pose_at`) and snapped onto the centre of the nearest driving
  lane of the map when that lane heads the route's way (road height included), else used as it is.
* **Sensors** on the ego car: an RGB camera (``sensor.camera.rgb``, ``image_size`` square, ``fov``) at
  ``camera_x`` m ahead of the car's centre and ``camera_z`` m up, a lane-invasion detector
  (``sensor.other.lane_invasion``) and a collision detector (``sensor.other.collision``).
* **Traffic**: ``traffic`` other vehicles at the map's spawn points, driven by the Traffic Manager's
  autopilot.

Speed control. The agent only steers; speed is held by our own controller: a PI controller on speed
towards ``speed``, whose set point is capped by the speed from which the car can still stop
(``sqrt(2 * BRAKE_DECEL * (gap - MIN_GAP))``) behind the nearest vehicle in its path, with full braking
inside ``MIN_GAP``. The Traffic Manager's autopilot cannot do this for the ego: a vehicle on autopilot
gets its whole ``VehicleControl`` (steer included) from the Traffic Manager every tick, which would
overwrite the agent's steering, and the Traffic Manager steers towards its own route through the map.

Per-step ``info`` (same keys and meanings as ``highway``):

* ``lane_invasion``: the lane markings the car crossed this step, counted from the lane-invasion
  sensor's events (each event lists the markings crossed; CARLA emits them when a crossing starts: a
  rising edge).
* ``collision``: 1 when the collision sensor reported a collision (with anything) this step, else 0; a
  collision terminates the episode.
* ``route_id``, ``route_completion`` (the farthest point reached along the route since the spawn, as a
  fraction of the route's length), ``distance_m`` (odometer since the spawn), ``speed`` (m/s).

Sensor events arrive on the client's threads; an event stamped with a frame up to the one just ticked
is counted in that step, a later one in the next step (so none is lost).

Reward: ``reward.lane_invasion * info["lane_invasion"] + reward.collision * info["collision"]``.
``max_steps`` steps or reaching the end of the route truncate.

Options (suite ``env.options``; unknown names and bad values raise ``ValueError`` naming the option):

=====================  ==================  ============================================================
option                 default             meaning
=====================  ==================  ============================================================
``host``               ``"localhost"``     the server's host name or IP address
``port``               2000                its RPC port, an integer in [1, 65532] (it uses the next ones too)
``servers``            1                   servers at ``port``, ``port + 3``, ... (one per env: a
                                           synchronous world has one ticking client), in [1, 64]
``tm_port``            8000                Traffic Manager port of the first server (+1 per server)
``timeout``            10.0                seconds to wait for the server (connect, tick, frame), [0.1, 300]
``map_load_timeout``   120.0               seconds a town load may take, in [1, 900]
``image_size``         64                  camera frame height and width (px), an integer in [16, 1024]
``fov``                90.0                camera horizontal field of view (degrees), in [10, 170]
``camera_x``           1.5                 camera position ahead of the car's centre (m), in [-10, 10]
``camera_z``           2.4                 camera height (m), in [0, 10]
``speed``              8.0                 target speed (m/s), in [1, 30]
``dt``                 0.1                 simulated seconds per step (fixed_delta_seconds), [0.01, 0.5]
``max_steer``          1.0                 ``VehicleControl.steer`` at action +-1 (fraction of the
                                           car's steering lock), in [0.05, 1]
``traffic``            0                   Traffic Manager vehicles to spawn, an integer in [0, 300]
``vehicle``            model 3             ego blueprint id, ``vehicle.tesla.model3`` by default
=====================  ==================  ============================================================
"""

from __future__ import annotations

import difflib
import importlib
import math
import queue
import threading
import weakref
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

import gymnasium
import numpy as np

from offenc_bench import EnvSpec, RewardCoefficients, hookimpl
from offenc_bench.plugin_utils import (
    CURVATURE_LOOKAHEAD,
    Option,
    Route,
    from_carla_frame,
    int_option,
    number_option,
    text_option,
    validate_options,
)
from offenc_bench.route_env.common import (
    RouteEnvMaker,
    check_episode_args,
    last_frame,
    pick_route,
    register_gymnasium_env,
    resolve_routes,
    state_vector,
    steering,
    step_outcome,
)

ENV_ID = "offenc_bench/Carla-v0"
INSTALL_HINT = "pip install 'offenc-bench[carla]'"
#: Ports between consecutive servers: each uses its RPC port, the next (streaming) and, from 0.9.12 on,
#: one more (secondary servers), so servers started 3 apart never collide.
PORT_STRIDE = 3

# -- options -----------------------------------------------------------------------------------------------

OPTIONS: dict[str, Option] = {
    "port": int_option(2000, 1, 65535 - 3),
    "servers": int_option(1, 1, 64),
    "tm_port": int_option(8000, 1, 65535 - 64),
    "timeout": number_option(10.0, 0.1, 300.0),
    "map_load_timeout": number_option(120.0, 1.0, 900.0),
    "image_size": int_option(64, 16, 1024),
    "fov": number_option(90.0, 10.0, 170.0),
    "camera_x": number_option(1.5, -10.0, 10.0),
    "camera_z": number_option(2.4, 0.0, 10.0),
    "speed": number_option(8.0, 1.0, 30.0),
    "dt": number_option(0.1, 0.01, 0.5),
    "max_steer": number_option(1.0, 0.05, 1.0),
    "traffic": int_option(0, 0, 300),
}
STRING_OPTIONS = {"host": "localhost", "vehicle": "vehicle.tesla.model3"}


def resolve_options(options: Mapping[str, Any]) -> dict[str, Any]:
    """All options with defaults filled in; unknown names or bad values raise ``ValueError``."""
    table = {**{name: text_option(default) for name, default in STRING_OPTIONS.items()}, **OPTIONS}
    values = validate_options("carla", table, options)
    if not values["host"] or any(c.isspace() for c in values["host"]):
        raise ValueError(f"carla option 'host' must be a host name or IP address such as 'localhost', "
                         f"got {values['host']!r}")
    if not values["vehicle"].startswith("vehicle."):
        raise ValueError(f"carla option 'vehicle' must be a CARLA vehicle blueprint id such as "
                         f"'vehicle.tesla.model3', got {values['vehicle']!r}")
    return values


# -- the client package and the server ---------------------------------------------------------------------


class CarlaNotInstalledError(ImportError, ValueError):
    """The ``carla`` client package is missing (a ``ValueError`` too, so suite checks report it as an
    env problem with the suite's line)."""


class CarlaUnavailableError(ConnectionError, ValueError):
    """No CARLA server answered, or every server this process may use is taken by another env."""


class CarlaEpisodeError(RuntimeError):
    """The server answered but an episode could not be set up (for example no free spawn spot)."""


def import_carla() -> ModuleType:
    """The ``carla`` client module; :class:`CarlaNotInstalledError` says how to install it."""
    try:
        return importlib.import_module("carla")
    except ImportError as err:
        raise CarlaNotInstalledError(
            f"env 'carla' needs the CARLA client package ({err}); install it with {INSTALL_HINT} "
            "(carla>=0.9.13; use the version of your server), or choose env 'highway'"
        ) from None


def no_server_message(host: str, port: int, timeout: float, detail: str = "") -> str:
    """The error for a server that did not answer: where we looked, how long, and how to start one."""
    why = f" ({detail})" if detail else ""
    return (
        f"no CARLA server answered at {host}:{port} within {timeout:g} s{why}; start one with "
        f"`./CarlaUE4.sh -RenderOffScreen -carla-port={port}` (CARLA 0.9.x), set env options host/port "
        "to where it runs, or choose env 'highway'"
    )


_claims: dict[tuple[str, int], int] = {}
_claims_lock = threading.Lock()


def claim_server(host: str, port: int, servers: int) -> int:
    """Reserve the first server (``port + PORT_STRIDE * k``, k < ``servers``) that no other env of this
    process holds, and return its port; :func:`release_server` frees it.

    Why: a synchronous world must be ticked by one client only; two envs on one server would each tick
    it and see each other's cars.
    """
    with _claims_lock:
        for k in range(servers):
            candidate = port + PORT_STRIDE * k
            if (host, candidate) not in _claims:
                _claims[(host, candidate)] = k
                return candidate
    ports = ", ".join(str(port + PORT_STRIDE * k) for k in range(servers))
    raise CarlaUnavailableError(
        f"every CARLA server this process may use ({host}: {ports}) is already driven by another 'carla' "
        f"env; one server per env: start one more server with -carla-port={port + PORT_STRIDE * servers} "
        "and raise env option servers, or lower num_envs"
    )


def release_server(host: str, port: int) -> None:
    """Free a server reserved by :func:`claim_server` (a no-op when it is not held)."""
    with _claims_lock:
        _claims.pop((host, port), None)


def connect(carla: ModuleType, host: str, port: int, timeout: float) -> tuple[Any, Any]:
    """``(client, world)`` of the server at ``host:port``; :class:`CarlaUnavailableError` when none answers.

    The client raises ``RuntimeError("time-out of 10000ms while waiting for the simulator, ...")`` when
    nothing answers within its timeout.
    """
    try:
        client = carla.Client(host, port)
        client.set_timeout(timeout)
        world = client.get_world()
    except RuntimeError as err:
        raise CarlaUnavailableError(no_server_message(host, port, timeout, str(err))) from None
    return client, world


# -- pure helpers (no server needed) -----------------------------------------------------------------------

#: Comfortable braking (m/s^2) used to cap the set point behind a vehicle ahead.
BRAKE_DECEL = 3.5
#: Bumper-to-bumper gap (m) under which the controller brakes fully.
MIN_GAP = 4.0
#: How far ahead (m) the controller looks for vehicles in the car's path.
LOOKAHEAD = 40.0
#: Extra sideways clearance (m) under which a vehicle ahead counts as in the path.
PATH_MARGIN = 0.3


class SpeedController:
    """Throttle and brake from speed and the gap ahead: a PI controller on speed (with anti-windup) whose
    set point is capped by the stopping distance to the vehicle ahead.

    Args:
        target: cruise speed (m/s).
        dt: seconds per call.
        kp: throttle per m/s of speed error; ki: per m of integrated error.
    """

    def __init__(self, target: float, dt: float, kp: float = 0.3, ki: float = 0.05) -> None:
        self.target, self.dt, self.kp, self.ki = float(target), float(dt), float(kp), float(ki)
        self.integral = 0.0

    def reset(self) -> None:
        """Forget the integrated error (a new episode)."""
        self.integral = 0.0

    def set_point(self, gap: float) -> float:
        """The speed to hold with ``gap`` metres (bumper to bumper) to the vehicle ahead (inf: none)."""
        if not math.isfinite(gap):
            return self.target
        return min(self.target, math.sqrt(2.0 * BRAKE_DECEL * max(gap - MIN_GAP, 0.0)))

    def __call__(self, speed: float, gap: float = math.inf) -> tuple[float, float]:
        """``(throttle, brake)``, each in [0, 1], for the current ``speed`` (m/s) and ``gap`` (m)."""
        if gap < MIN_GAP:
            self.integral = 0.0
            return 0.0, 1.0
        error = self.set_point(gap) - speed
        u = self.kp * error + self.ki * self.integral
        # u > 0 is throttle, u < 0 brake: integrate while unsaturated, or when that pulls u back into range.
        if -1.0 < u < 1.0 or (u >= 1.0 and error < 0) or (u <= -1.0 and error > 0):
            self.integral += error * self.dt
        u = self.kp * error + self.ki * self.integral
        return float(np.clip(u, 0.0, 1.0)), float(np.clip(-u, 0.0, 1.0))


def gap_ahead(
    ego: tuple[float, float, float, float, float], others: np.ndarray, lookahead: float = LOOKAHEAD
) -> float:
    """Bumper-to-bumper distance (m) to the nearest vehicle in the ego's path, inf when none.

    ``ego`` = (x, y, yaw degrees, half length, half width) and ``others`` rows = (x, y, half length, half
    width), all in one frame (CARLA's); a vehicle is in the path when it is ahead along the ego's heading
    and its centre is within the two half widths plus :data:`PATH_MARGIN` sideways.
    """
    others = np.asarray(others, dtype=np.float64).reshape(-1, 4)
    if not len(others):
        return math.inf
    x, y, yaw, half_length, half_width = ego
    c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    dx, dy = others[:, 0] - x, others[:, 1] - y
    along = dx * c + dy * s
    lateral = np.abs(-dx * s + dy * c)
    gap = along - half_length - others[:, 2]
    hit = (along > 0) & (lateral < half_width + others[:, 3] + PATH_MARGIN) & (gap < lookahead)
    return float(max(gap[hit].min(), 0.0)) if hit.any() else math.inf


def bgra_to_rgb(raw: bytes | memoryview, width: int, height: int) -> np.ndarray:
    """A CARLA camera image's ``raw_data`` (BGRA, row-major) as an ``(height, width, 3)`` uint8 RGB array."""
    data = np.frombuffer(raw, dtype=np.uint8)
    if data.size != width * height * 4:
        raise ValueError(f"camera image has {data.size} bytes, expected {width}x{height}x4 (BGRA)")
    return np.ascontiguousarray(data.reshape(height, width, 4)[:, :, 2::-1])


def spawn_distance(length: float, speed: float, dt: float, max_steps: int, rng: np.random.Generator) -> float:
    """A random start distance along a route of ``length`` m that leaves room for ``max_steps`` steps at
    ``speed`` when the route allows it (the ``highway`` env's rule)."""
    travel = speed * dt * max_steps
    lo = min(20.0, 0.25 * length)
    hi = max(lo, length - travel - 10.0)
    return float(rng.uniform(lo, hi))


def map_name_matches(map_name: str, town: str) -> bool:
    """Whether a server map name (``Carla/Maps/Town04``, ``/Game/Carla/Maps/Town04``) is ``town``."""
    return map_name.rstrip("/").rsplit("/", 1)[-1] == town


class RouteProgress:
    """Distance along a route of positions given in CARLA's frame, by projection onto its centre line.

    Searches a window around the last match so that a route that passes a place twice (a loop, a
    crossing) keeps counting the pass the car is on.
    """

    def __init__(self, route: Route, s: float, window: float = 30.0) -> None:
        self.line, self.arc = route.centerline[:, :2], route.arc_length
        self.window = window
        self.index = int(np.clip(np.searchsorted(self.arc, s), 0, len(self.arc) - 1))

    def update(self, carla_x: float, carla_y: float) -> float:
        """The distance along the route (m) of the nearest centre-line point near the last one."""
        x, y, _ = from_carla_frame(carla_x, carla_y, 0.0)
        lo = int(np.searchsorted(self.arc, self.arc[self.index] - self.window))
        hi = int(np.searchsorted(self.arc, self.arc[self.index] + self.window, side="right"))
        segment = self.line[lo:hi]
        self.index = lo + int(np.argmin(np.hypot(segment[:, 0] - x, segment[:, 1] - y)))
        return float(self.arc[self.index])


# -- the env -----------------------------------------------------------------------------------------------


class CarlaDrivingEnv(gymnasium.Env):
    """Steering-only driving along CARLA routes on a CARLA server; see the module docstring.

    The episode arguments (``routes`` or ``route_file`` + ``route_ids``, ``max_steps``, ``reward``,
    ``render_mode``) mean what they mean for every env (:mod:`offenc_bench.route_env.common` checks
    them); ``**options`` are the module docstring's.

    Raises:
        ValueError: a bad option, route or argument; :class:`CarlaNotInstalledError` without the
            ``carla`` package; :class:`CarlaUnavailableError` when no server answers.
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
        **options: Any,
    ) -> None:
        self.options = o = resolve_options(options)
        self.routes = resolve_routes(routes, route_file, route_ids)
        self.max_steps, self.reward_coefficients = check_episode_args(
            max_steps, reward, render_mode, self.metadata["render_modes"]
        )
        self.render_mode = render_mode
        # steps per second, exactly: the frame interval every clip of the study shares (data/frame_rate.py)
        self.metadata = {**self.metadata, "render_fps": 1 / o["dt"]}
        size = o["image_size"]
        self.observation_space = gymnasium.spaces.Box(0, 255, (size, size, 3), dtype=np.uint8)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
        self.controller = SpeedController(o["speed"], o["dt"])

        self.carla = import_carla()
        self.host = o["host"]
        self.port = claim_server(self.host, o["port"], o["servers"])
        self._release = weakref.finalize(self, release_server, self.host, self.port)
        try:
            self.client, self.world = connect(self.carla, self.host, self.port, o["timeout"])
        except BaseException:
            self._release()
            raise
        self.tm_port = o["tm_port"] + (self.port - o["port"]) // PORT_STRIDE
        self._original_settings = self.world.get_settings()
        self._actors: list[Any] = []  # sensors first, then the ego, then traffic (destroy order)
        self._sensors: list[Any] = []
        self._images: queue.Queue = queue.Queue()
        self._events_lock = threading.Lock()
        self._invasions: list[tuple[int, int]] = []  # (frame, markings crossed)
        self._collisions: list[int] = []  # frames
        self.ego: Any = None
        self.route: Route | None = None
        self._frame: np.ndarray | None = None
        self._closed = False

    # -- episode -------------------------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        route_id = options.pop("route_id", None)
        if options:
            raise ValueError(f"unknown reset option(s) {sorted(options)}; allowed: route_id")
        self.route = route = self.routes[pick_route(self.routes, route_id, self.np_random)]
        o, carla = self.options, self.carla
        try:
            self._destroy_actors()
            self._load_town(route.town)
            self._apply_sync_settings()
            s0 = self._spawn_ego(route)
            self._attach_sensors()
            self._spawn_traffic()
            self.controller.reset()
            # Start at the target speed (as highway does), so episodes are not spent accelerating.
            forward = self.ego.get_transform().get_forward_vector()
            self.ego.set_target_velocity(carla.Vector3D(forward.x * o["speed"], forward.y * o["speed"], 0.0))
            frame = self.world.tick(o["timeout"])
            self._frame = self._camera_frame(frame)
            self._take_events(frame)  # anything from spawning (settling on the road) is not the agent's
        except CarlaEpisodeError:
            raise
        except RuntimeError as err:
            raise CarlaUnavailableError(no_server_message(self.host, self.port, o["timeout"], str(err))) from None
        self._progress = RouteProgress(route, s0)
        self._s_spawn = self._s_best = s0
        self._steps = 0
        self._odometer = 0.0
        self._last_xy = self._ego_xy()
        return self._frame, self._info(0, 0)

    def step(self, action: Any):
        if self.ego is None:
            raise RuntimeError("call reset() before step()")
        command = steering(action)
        o, carla = self.options, self.carla
        try:
            speed = self._ego_speed()
            throttle, brake = self.controller(speed, self._gap_ahead())
            # Our action is positive to the left (right-handed); CARLA's steer is positive to the right.
            steer = -command * o["max_steer"]
            self.ego.apply_control(carla.VehicleControl(throttle=throttle, steer=steer, brake=brake))
            frame = self.world.tick(o["timeout"])
            self._frame = self._camera_frame(frame)
            invasions, collision = self._take_events(frame)
            xy = self._ego_xy()
        except RuntimeError as err:
            raise CarlaUnavailableError(no_server_message(self.host, self.port, o["timeout"], str(err))) from None
        self._steps += 1
        self._odometer += math.hypot(xy[0] - self._last_xy[0], xy[1] - self._last_xy[1])
        self._last_xy = xy
        self._s_best = max(self._s_best, self._progress.update(*xy))
        at_end = self._s_best >= self.route.length - 2.0
        reward, terminated, truncated = step_outcome(self.reward_coefficients, invasions, collision, self._steps,
                                                     self.max_steps, at_end)
        return self._frame, reward, terminated, truncated, self._info(invasions, collision)

    def render(self) -> np.ndarray | None:
        """The last observation (``render_mode="rgb_array"``); None without a render mode."""
        return last_frame(self.render_mode, self._frame)

    def close(self) -> None:
        """Destroy this env's actors, give the server back its original settings, free the server."""
        if self._closed:
            return
        self._closed = True
        try:
            self._destroy_actors()
            self.world.apply_settings(self._original_settings)
            if not self._original_settings.synchronous_mode:
                self.client.get_trafficmanager(self.tm_port).set_synchronous_mode(False)
        except RuntimeError as err:  # the server went away: nothing left to clean up there
            gymnasium.logger.warn(f"carla env: cleanup on {self.host}:{self.port} failed: {err}")
        finally:
            self._release()
        super().close()

    # -- server-side helpers -------------------------------------------------------------------------------

    def _load_town(self, town: str) -> None:
        """Load ``town`` unless the server has it already (``unknown``: keep the current map)."""
        if town == "unknown" or map_name_matches(self.world.get_map().name, town):
            return
        available = sorted({name.rstrip("/").rsplit("/", 1)[-1] for name in self.client.get_available_maps()})
        if town not in available:
            raise ValueError(
                f"route {self.route.route_id} is in town {town!r}, which the CARLA server at "
                f"{self.host}:{self.port} does not have (it has: {', '.join(available)}); install that town's "
                "map package or choose routes in those towns"
            )
        self.client.set_timeout(self.options["map_load_timeout"])
        try:
            self.world = self.client.load_world(town)
        finally:
            self.client.set_timeout(self.options["timeout"])

    def _apply_sync_settings(self) -> None:
        settings = self.world.get_settings()
        settings.synchronous_mode = True
        settings.fixed_delta_seconds = self.options["dt"]
        self.world.apply_settings(settings)
        traffic_manager = self.client.get_trafficmanager(self.tm_port)
        traffic_manager.set_synchronous_mode(True)
        traffic_manager.set_random_device_seed(int(self.np_random.integers(2**31 - 1)))

    def _spawn_ego(self, route: Route) -> float:
        """Spawn the ego at a random distance along ``route``; return that distance. A few draws are
        tried, since a spot may be occupied (a parked car, a previous episode's debris)."""
        o, carla = self.options, self.carla
        library = self.world.get_blueprint_library()
        matches = library.filter(o["vehicle"])
        if not len(matches):
            ids = [b.id for b in library.filter("vehicle.*")]
            close = difflib.get_close_matches(o["vehicle"], ids, n=3)
            raise ValueError(f"vehicle {o['vehicle']!r} is not a blueprint of this server"
                             f"{'; did you mean ' + ', '.join(close) + '?' if close else ''}")
        blueprint = matches[0]
        if blueprint.has_attribute("role_name"):
            blueprint.set_attribute("role_name", "hero")
        world_map = self.world.get_map()
        for _ in range(10):
            s0 = spawn_distance(route.length, o["speed"], o["dt"], self.max_steps, self.np_random)
            transform = spawn_transform(carla, world_map, route, s0)
            self.ego = self.world.try_spawn_actor(blueprint, transform)
            if self.ego is not None:
                self._actors.append(self.ego)
                return s0
        raise CarlaEpisodeError(
            f"could not spawn the ego car on route {route.route_id} in 10 tries (every spot was occupied); "
            "lower env option traffic or remove parked actors on the server"
        )

    def _attach_sensors(self) -> None:
        o, carla = self.options, self.carla
        library = self.world.get_blueprint_library()
        camera_bp = library.find("sensor.camera.rgb")
        camera_bp.set_attribute("image_size_x", str(o["image_size"]))
        camera_bp.set_attribute("image_size_y", str(o["image_size"]))
        camera_bp.set_attribute("fov", str(o["fov"]))
        camera_bp.set_attribute("sensor_tick", "0.0")  # a frame every tick
        mount = carla.Transform(carla.Location(x=o["camera_x"], z=o["camera_z"]))
        camera = self.world.spawn_actor(camera_bp, mount, attach_to=self.ego)
        lane = self.world.spawn_actor(library.find("sensor.other.lane_invasion"), carla.Transform(), attach_to=self.ego)
        crash = self.world.spawn_actor(library.find("sensor.other.collision"), carla.Transform(), attach_to=self.ego)
        self._images = queue.Queue()
        with self._events_lock:
            self._invasions, self._collisions = [], []
        # Callbacks run on the client's threads: they only queue what they got. A weak reference keeps the
        # sensors from holding the env alive.
        env = weakref.ref(self)
        camera.listen(lambda image: (e := env()) is not None and e._images.put(image))
        lane.listen(lambda event: (e := env()) is not None and e._on_invasion(event))
        crash.listen(lambda event: (e := env()) is not None and e._on_collision(event))
        self._sensors = [camera, lane, crash]
        self._actors[:0] = self._sensors

    def _spawn_traffic(self) -> None:
        count = self.options["traffic"]
        if not count:
            return
        library = self.world.get_blueprint_library()
        blueprints = [b for b in library.filter("vehicle.*")
                      if not b.has_attribute("number_of_wheels") or int(b.get_attribute("number_of_wheels")) == 4]
        points = list(self.world.get_map().get_spawn_points())
        order = self.np_random.permutation(len(points))
        ego = self.ego.get_location()
        spawned = 0
        for i in order:
            if spawned >= count:
                break
            point = points[int(i)]
            if point.location.distance(ego) < 15.0:
                continue  # never on top of or right beside the ego
            blueprint = blueprints[int(self.np_random.integers(len(blueprints)))]
            vehicle = self.world.try_spawn_actor(blueprint, point)
            if vehicle is not None:
                vehicle.set_autopilot(True, self.tm_port)
                self._actors.append(vehicle)
                spawned += 1

    def _destroy_actors(self) -> None:
        for sensor in self._sensors:
            sensor.stop()  # no callbacks into a half-destroyed episode
        if self._actors:
            command = self.carla.command.DestroyActor
            self.client.apply_batch_sync([command(a.id) for a in self._actors], True)
        self._actors, self._sensors, self.ego = [], [], None

    def _on_invasion(self, event: Any) -> None:
        with self._events_lock:
            self._invasions.append((int(event.frame), len(event.crossed_lane_markings)))

    def _on_collision(self, event: Any) -> None:
        with self._events_lock:
            self._collisions.append(int(event.frame))

    def _take_events(self, frame: int) -> tuple[int, int]:
        """Lane markings crossed and whether a collision happened up to ``frame`` (later ones wait)."""
        with self._events_lock:
            invasions = sum(n for f, n in self._invasions if f <= frame)
            collision = int(any(f <= frame for f in self._collisions))
            self._invasions = [(f, n) for f, n in self._invasions if f > frame]
            self._collisions = [f for f in self._collisions if f > frame]
        return invasions, collision

    def _camera_frame(self, frame: int) -> np.ndarray:
        """The camera image of tick ``frame`` as RGB (older images in the queue are dropped)."""
        timeout = self.options["timeout"]
        while True:
            try:
                image = self._images.get(timeout=timeout)
            except queue.Empty:
                raise RuntimeError(f"no camera frame for tick {frame} within {timeout:g} s") from None
            if image.frame >= frame:
                return bgra_to_rgb(image.raw_data, image.width, image.height)

    def _ego_xy(self) -> tuple[float, float]:
        location = self.ego.get_location()
        return float(location.x), float(location.y)

    def _ego_speed(self) -> float:
        v = self.ego.get_velocity()
        return math.sqrt(v.x * v.x + v.y * v.y + v.z * v.z)

    def _gap_ahead(self) -> float:
        ego = self.ego
        transform = ego.get_transform()
        extent = ego.bounding_box.extent
        rows = []
        for other in self.world.get_actors().filter("vehicle.*"):
            if other.id == ego.id:
                continue
            location, other_extent = other.get_location(), other.bounding_box.extent
            rows.append((location.x, location.y, other_extent.x, other_extent.y))
        pose = (transform.location.x, transform.location.y, transform.rotation.yaw, extent.x, extent.y)
        return gap_ahead(pose, np.array(rows, dtype=np.float64).reshape(-1, 4))

    def driving_state(self) -> dict[str, float]:
        """The ego's situation now, from the server (not the pixels), measured against the route's centre
        line (a leaderboard route is a lane-level path, so its centre line is the centre of the route's
        lane). Keys as ``highway``'s: ``lateral_offset`` (m, positive left), ``heading_error`` (rad, positive
        = turned left), ``curvature_ahead`` (1/m over the next ``CURVATURE_LOOKAHEAD`` m, positive left),
        ``gap_ahead`` (m; inf when nobody is in the path), ``speed`` (m/s)."""
        transform = self.ego.get_transform()
        x, y, heading = from_carla_frame(transform.location.x, transform.location.y, transform.rotation.yaw)
        s = float(self.route.arc_length[self._progress.index])
        cx, cy, road = self.route.pose_at(s)
        ahead = self.route.pose_at(s + CURVATURE_LOOKAHEAD)[2]
        return {
            "lateral_offset": -math.sin(road) * (x - cx) + math.cos(road) * (y - cy),
            "heading_error": math.remainder(heading - road, 2 * math.pi),
            "curvature_ahead": math.remainder(ahead - road, 2 * math.pi) / CURVATURE_LOOKAHEAD,
            "gap_ahead": self._gap_ahead(),
            "speed": self._ego_speed(),
        }

    def _info(self, invasions: int, collision: int) -> dict[str, Any]:
        return {
            "lane_invasion": int(invasions),
            "collision": int(collision),
            "route_id": self.route.route_id,
            "route_completion": float(np.clip((self._s_best - self._s_spawn) / self.route.length, 0.0, 1.0)),
            "distance_m": float(self._odometer),
            "speed": self._ego_speed(),
            "driving_state": state_vector(self.driving_state()),
        }


#: Metres above the road the ego is dropped from, so it never spawns inside the road mesh.
SPAWN_LIFT = 0.5
#: A map lane counts as the route's lane within this distance (m) and heading difference (degrees).
SNAP_DISTANCE, SNAP_YAW = 3.0, 45.0


def spawn_transform(carla: ModuleType, world_map: Any, route: Route, s: float) -> Any:
    """The ``carla.Transform`` to spawn the ego at distance ``s`` along ``route``.

    The route's pose in CARLA's frame is snapped to the nearest driving lane's centre (and its road
    height) when that lane is within :data:`SNAP_DISTANCE` and heads the route's way; otherwise the
    route's own pose is used at height 0. Either way the car is lifted by :data:`SPAWN_LIFT`.
    """
    x, y, yaw = route.carla_pose_at(s)
    z = 0.0
    waypoint = world_map.get_waypoint(carla.Location(x=x, y=y, z=0.0), project_to_road=True,
                                      lane_type=carla.LaneType.Driving)
    if waypoint is not None:
        lane = waypoint.transform
        near = math.hypot(lane.location.x - x, lane.location.y - y) <= SNAP_DISTANCE
        along = abs(math.remainder(lane.rotation.yaw - yaw, 360.0)) <= SNAP_YAW
        if near and along:
            x, y, z, yaw = lane.location.x, lane.location.y, lane.location.z, lane.rotation.yaw
    return carla.Transform(carla.Location(x=x, y=y, z=z + SPAWN_LIFT), carla.Rotation(pitch=0.0, yaw=yaw, roll=0.0))


#: The :class:`~offenc_bench.contracts.EnvSpec` factory: a :class:`CarlaDrivingEnv` on ``routes``.
make_env = RouteEnvMaker(CarlaDrivingEnv)


@hookimpl
def register_envs(register) -> None:
    register(
        EnvSpec(
            name="carla",
            make=make_env,
            description=f"a real CARLA 0.9.x server: RGB camera, lane-invasion and collision sensors, "
                        f"synchronous mode, steering only (needs {INSTALL_HINT} and a running server)",
        )
    )


# gymnasium.make("offenc_bench/Carla-v0") works once this module is imported
register_gymnasium_env(ENV_ID, CarlaDrivingEnv)
