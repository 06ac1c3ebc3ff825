"""The ``lanestrip`` env: keep a car in one lane whose bends follow a CARLA route, seen from above.

The world is one lane (``lane_width``) with a paved shoulder on each side and grass beyond. The road
bends as the route does: its curvature along the way is that of the route's centre line. The car drives
at a constant ``speed`` (the autopilot's job in the paper); the action is the steering only, in [-1, 1]
(``max_steer`` rad at the wheels). The car is simulated in road coordinates (distance ``s`` along the
route, lateral offset ``d``, heading error ``psi``) with a kinematic bicycle model.

The observation is one RGB frame uint8 ``(image_size, image_size, 3)``: a top-down view that turns with
the car (the car near the bottom, pointing up; ``view`` metres ahead, a quarter of that behind). The lane
centre ``x`` metres ahead is drawn ``-d - psi x + curvature x^2 / 2`` metres to the car's left (the
small-angle parabola of the road ahead).

Per-step ``info`` (the env contract of ``offenc_bench.contracts``): ``lane_invasion`` (edge lines the car
started to touch this step), ``collision`` (1 when the car left the shoulder: terminates the episode),
``collision_with`` (``"layout"`` or None), ``route_id``, ``route_completion`` (route length driven since
the spawn, as a fraction of the route), ``distance_m``, ``outside_lanes_m``, ``speed``, and
``driving_state`` (also at reset; no traffic, so ``gap_ahead`` is always ``STATE_GAP_CAP``).
Reward: ``reward.lane_invasion * lane_invasion + reward.collision * collision``. An episode is truncated
after ``max_steps`` steps or at the route's end. ``reset(options={"route_id": ..., "spawn_s": ...})``
pins the route and the start (the harness's evaluation drives each route from ``spawn_s`` 0).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium
import numpy as np

from offenc_bench import EnvSpec, RewardCoefficients, hookimpl
from offenc_bench.plugin_utils import (
    CURVATURE_LOOKAHEAD,
    STATE_GAP_CAP,
    Option,
    Route,
    int_option,
    number_option,
    validate_options,
)

OPTIONS: dict[str, Option] = {
    "image_size": int_option(64, 16, 256),           # frame height and width (px)
    "lane_width": number_option(3.5, 2.5, 6.0),       # m
    "shoulder": number_option(1.0, 0.2, 5.0),         # paved strip beyond each edge line (m)
    "speed": number_option(8.0, 1.0, 30.0),           # constant speed (m/s)
    "dt": number_option(0.1, 0.02, 0.5),              # simulated seconds per step
    "max_steer": number_option(0.5, 0.05, 1.0),       # wheel angle (rad) at action +-1
    "view": number_option(16.0, 5.0, 100.0),          # metres visible ahead of the car
    "spawn_jitter": number_option(0.3, 0.0, 1.0),     # start offset +-j m, heading +-0.1 j rad
}
CAR_LENGTH, CAR_WIDTH, WHEELBASE = 4.5, 1.8, 2.7  # metres
GRASS, SHOULDER, ASPHALT = (60, 120, 50), (90, 90, 90), (120, 120, 120)
LINE, CAR = (240, 240, 240), (200, 30, 30)


class LaneStripEnv(gymnasium.Env):
    """See the module docstring; ``options`` are those of :data:`OPTIONS`."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": [], "render_fps": 10}

    def __init__(self, routes: Sequence[Route], max_steps: int = 400,
                 reward: RewardCoefficients | None = None, **options: Any) -> None:
        self.options = validate_options("env 'lanestrip'", OPTIONS, options)
        self.routes = list(routes)
        if not self.routes or not all(isinstance(r, Route) for r in self.routes):
            raise ValueError("routes must be a non-empty sequence of offenc_bench.plugin_utils.Route")
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
        self.max_steps, self.reward = max_steps, reward or RewardCoefficients()
        # steps per second: the harness samples pretraining and probe clips at this frame interval
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.options["dt"]}
        size = self.options["image_size"]
        self.observation_space = gymnasium.spaces.Box(0, 255, (size, size, 3), dtype=np.uint8)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
        # Each route's heading along its length, unwrapped: curvature is its derivative.
        self._headings = [(r.arc_length, np.unwrap(r.centerline[:, 2])) for r in self.routes]
        view = self.options["view"]
        metres = np.linspace(view, -view / 4, size)  # rows: metres ahead of the car (top: far ahead)
        self._x = metres[:, None]
        self._y = np.linspace(1.25 * view / 2, -1.25 * view / 2, size)[None, :]  # columns: metres to the left
        self._line = max(0.2, 1.2 * 1.25 * view / size)  # line width: at least a pixel wide
        self._index = -1

    def _curvature(self, s: float, ahead: float) -> float:
        """The route's mean curvature (1/m, positive left) over ``[s, s + ahead]``."""
        arc, heading = self._headings[self._index]
        return float(np.interp(s + ahead, arc, heading) - np.interp(s, arc, heading)) / ahead

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)  # seeds self.np_random: every random draw below comes from it
        options = dict(options or {})
        route_id, spawn_s = options.pop("route_id", None), options.pop("spawn_s", None)
        if options:
            raise ValueError(f"unknown reset option(s) {sorted(options)}; allowed: route_id, spawn_s")
        ids = [r.route_id for r in self.routes]
        if route_id is not None and str(route_id) not in ids:
            raise ValueError(f"route_id {route_id!r} is not one of {ids}")
        if route_id is None:
            self._index = int(self.np_random.integers(len(ids)))
        else:
            self._index = ids.index(str(route_id))
        length, jitter = self.routes[self._index].length, self.options["spawn_jitter"]
        if spawn_s is not None and not 0 <= spawn_s < length:
            raise ValueError(f"spawn_s must be in [0, {length:.0f}) m along the route, got {spawn_s!r}")
        travel = self.options["speed"] * self.options["dt"] * self.max_steps  # start where the episode fits
        self.s = float(self.np_random.uniform(0, max(0.0, length - travel)) if spawn_s is None else spawn_s)
        self.d = float(self.np_random.uniform(-jitter, jitter))
        self.psi = float(self.np_random.uniform(-0.1 * jitter, 0.1 * jitter))
        self.s_spawn = self.s_best = self.s
        self.steps, self.odometer, self.outside = 0, 0.0, 0.0
        self.touching = self._touching()
        return self._frame(), self._info(0, 0)

    def step(self, action: Any):
        if self._index < 0:
            raise RuntimeError("call reset() before step()")
        steer = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        v, dt = self.options["speed"], self.options["dt"]
        kappa = self._curvature(self.s, 1.0)
        yaw_rate = v / WHEELBASE * math.tan(steer * self.options["max_steer"])
        ds = v * math.cos(self.psi) * dt
        self.d += v * math.sin(self.psi) * dt
        self.psi = math.remainder(self.psi + (yaw_rate - kappa * v * math.cos(self.psi)) * dt, 2 * math.pi)
        self.s += ds
        self.s_best = max(self.s_best, self.s)
        self.steps += 1
        self.odometer += v * dt
        touching = self._touching()
        invasions = int(np.count_nonzero(touching & ~self.touching))  # rising edges, like CARLA's sensor
        self.touching = touching
        if touching.any():
            self.outside += v * dt
        road_edge = self.options["lane_width"] / 2 + self.options["shoulder"]
        collision = int(abs(self.d) + self._half_extent() > road_edge)  # off the paved road: a crash
        reward = self.reward.lane_invasion * invasions + self.reward.collision * collision
        at_end = self.s >= self.routes[self._index].length - CAR_LENGTH / 2
        truncated = not collision and (self.steps >= self.max_steps or at_end)
        return self._frame(), float(reward), bool(collision), truncated, self._info(invasions, collision)

    def _half_extent(self) -> float:
        """Half the car's lateral extent across the road (it grows as the car turns away from the road)."""
        return CAR_WIDTH / 2 * math.cos(self.psi) + CAR_LENGTH / 2 * abs(math.sin(self.psi))

    def _touching(self) -> np.ndarray:
        """Whether the car's outline touches the left and the right edge line."""
        half, extent = self.options["lane_width"] / 2, self._half_extent()
        return np.array([self.d + extent > half, self.d - extent < -half])

    def _frame(self) -> np.ndarray:
        x, y = self._x, self._y
        centre = -self.d - self.psi * x + 0.5 * self._curvature(self.s, self.options["view"]) * x**2
        off = np.abs(y - centre)  # each pixel's distance from the lane centre (m)
        half = self.options["lane_width"] / 2
        frame = np.empty((*np.broadcast_shapes(x.shape, y.shape), 3), dtype=np.uint8)
        frame[:] = GRASS
        frame[off <= half + self.options["shoulder"]] = SHOULDER
        frame[off <= half] = ASPHALT
        frame[np.abs(off - half) <= self._line / 2] = LINE
        frame[(np.abs(x) <= CAR_LENGTH / 2) & (np.abs(y) <= CAR_WIDTH / 2)] = CAR
        return frame

    def _info(self, invasions: int, collision: int) -> dict[str, Any]:
        route = self.routes[self._index]
        curvature = self._curvature(self.s, CURVATURE_LOOKAHEAD)
        state = (self.d, self.psi, curvature, STATE_GAP_CAP, self.options["speed"])  # STATE_KEYS' order
        return {
            "lane_invasion": invasions,
            "collision": collision,
            "collision_with": "layout" if collision else None,
            "route_id": route.route_id,
            "route_completion": float(np.clip((self.s_best - self.s_spawn) / route.length, 0.0, 1.0)),
            "distance_m": self.odometer,
            "outside_lanes_m": self.outside,
            "speed": float(self.options["speed"]),
            "driving_state": tuple(float(v) for v in state),
        }


def make(routes: Sequence[Route], max_steps: int = 400, reward: RewardCoefficients | None = None,
         **options: Any) -> LaneStripEnv:
    """``EnvSpec.make``: what the harness calls with the suite's routes, episode rules and ``env.options``."""
    return LaneStripEnv(routes, max_steps, reward, **options)


SPEC = EnvSpec(name="lanestrip", make=make,
               description="one lane on a route's bends, top-down numpy view (example)")


@hookimpl
def register_envs(register) -> None:
    register(SPEC)
