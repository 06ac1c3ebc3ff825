"""What the built-in env plugins' corpus recorders share: the lane-keeping autopilot that drives them,
the drive loop that turns an env into labelled frames, and the road and route sampling.

Plugin-side code (an env plugin's business, not the core's): :mod:`offenc_bench.data.recording` is the contract
(``CorpusRecorder``), :mod:`offenc_bench.data.corpus` writes what a recorder yields.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from offenc_bench.data.recording import GAP_CAP, FrameRecord, InDomain, VideoPlan
from offenc_bench.suite.routes import load_routes, packaged_route_file

#: Route files whose routes the corpus drives (all of them: the look, not the road, is what differs).
ROUTE_FILES = ("routes_training.xml", "routes_devtest.xml")


def jitter(colour: Sequence[int], rng: np.random.Generator, amount: int) -> tuple[int, int, int]:
    return tuple(int(np.clip(c + rng.integers(-amount, amount + 1), 0, 255)) for c in colour)


def hsv_colour(rng: np.random.Generator) -> tuple[int, int, int]:
    import colorsys

    r, g, b = colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0.15, 0.95), rng.uniform(0.25, 0.98))
    return int(255 * r), int(255 * g), int(255 * b)


def sample_road(rng: np.random.Generator, image_size: int) -> dict[str, Any]:
    """The frame size and the road and traffic every recorder varies: 2-4 lanes, their width, the
    shoulder, traffic density (drawn in this order, so a seed gives the same corpus)."""
    return {
        "image_size": image_size,
        "lanes": int(rng.integers(2, 5)),
        "lane_width": round(float(rng.uniform(3.0, 4.0)), 3),
        "shoulder": round(float(rng.uniform(0.6, 2.0)), 3),
        # log-uniform 2-8 cars per 100 m of lane: from open road to following someone most of the time
        "traffic": round(float(np.exp(rng.uniform(math.log(2.0), math.log(8.0)))), 3),
    }


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


class LaneKeepingAutopilot:
    """Steers an ego along its lane, weaving across it, now and then drifting off and changing lanes.

    The commanded path curvature is the lane's own (feed-forward, so curves are not cut) plus a
    pure-pursuit-style correction towards the aim ``lookahead`` metres on: ``2 * lateral error / L^2 +
    2 * heading error / L``, with the heading of the car's centre (it leads the body by the slip angle in
    bends). highway-env's bicycle model turns that curvature into a steering angle.

    What it does is drawn per video, so the probe's targets vary by several pixels (a centred driver
    would leave the lateral offset and heading error under one pixel of a 48 px frame):

    * the aim **weaves** across the lane (a sine of 3-8 s period, reaching 70-100% of the room, plus a
      slow Ornstein-Uhlenbeck wander), up to the lane markings where the next lane is free (the car's
      body then crosses them), else only as far as keeps the body in the lane; never near a barrier;
    * it **lapses** about every 5-12 s: for 0.5-1.5 s it holds a small steering bias instead of
      correcting (it drifts off with a heading error, then recovers), cut short at the edge of the band
      the weave may use;
    * about every 4-10 s it may **change lanes**, to a neighbour with room: to the lane with the
      nearest vehicle ahead (so it often drives behind someone and the gap ahead varies), or to a
      random one when nobody is within 60 m ahead;
    * the command gets a little noise.

    Both recorders drive with it; the env's ``spawn_jitter`` (per video) starts some videos off-centre and
    turned, so they begin with a recovery.
    """

    def __init__(self, rng: np.random.Generator, change_every: float | None = None) -> None:
        self.rng = rng
        self.lookahead_gain = rng.uniform(0.6, 1.0)  # seconds of travel; driving styles differ by video
        self.wander_scale = rng.uniform(0.1, 0.45)
        self.noise_scale = rng.uniform(0.0, 0.04)
        self.weave_reach = rng.uniform(0.7, 1.0)  # fraction of the room the weave's sine reaches
        self.weave_period = rng.uniform(3.0, 8.0)  # s
        self.lapse_every = rng.uniform(5.0, 12.0)  # s, mean time between lapses
        self.change_every = rng.uniform(4.0, 10.0) if change_every is None else change_every
        self.target: int | None = None

    def __call__(self, env) -> np.ndarray:
        ego, layout, geometry, rng = env.ego, env.layout, env.geometry, self.rng
        dt = env.options["dt"]
        if self.target is None:
            self.target = layout.lane_at(ego.d)
            self.wander, self.noise = 0.0, 0.0
            self.phase = rng.uniform(0, 2 * math.pi)
            self.next_change = rng.exponential(self.change_every)
            self.next_lapse = rng.exponential(self.lapse_every)
            self.lapse_until, self.lapse_bias = -1.0, 0.0
            self.clock = 0.0
        self.clock += dt
        if self.clock >= self.next_change and layout.lanes > 1:
            self.target = self._pick_lane(env)
            self.next_change = self.clock + rng.exponential(self.change_every)
        # Ornstein-Uhlenbeck wander (about 3 s memory) of the aim, and faster noise on the command.
        self.wander += -self.wander * dt / 3.0 + self.wander_scale * math.sqrt(2 * dt / 3.0) * rng.normal()
        self.noise += -self.noise * dt / 0.5 + self.noise_scale * math.sqrt(2 * dt / 0.5) * rng.normal()
        self.phase += 2 * math.pi * dt / self.weave_period
        centre = float(layout.lane_offsets[self.target])
        low, high = self._band(env, centre)
        sway = self.weave_reach * math.sin(self.phase) + self.wander
        aim = centre + min(max(sway, -1.0), 1.0) * ((high - centre) if sway > 0 else (centre - low))

        if self.clock >= self.next_lapse and self.clock > self.lapse_until:  # a lapse begins
            self.lapse_until = self.clock + rng.uniform(0.5, 1.5)
            self.lapse_bias = float(rng.choice([-1, 1]) * rng.uniform(0.04, 0.12))
            self.next_lapse = self.lapse_until + rng.exponential(self.lapse_every)
        if self.clock <= self.lapse_until and low <= ego.d <= high:  # drifting: no correction
            return np.array([np.clip(ego.steering / ego.max_steer + self.lapse_bias * dt, -1, 1)],
                            dtype=np.float32)
        self.lapse_until = min(self.lapse_until, self.clock)  # out of the band: the lapse ends

        lookahead = max(4.0, self.lookahead_gain * ego.speed)
        at = ego.s + 0.25 * lookahead  # the bend a little ahead: steering takes a moment to act
        k_ref = _wrap(geometry.heading_at(at + 1.0) - geometry.heading_at(at - 1.0)) / 2.0
        k_lane = k_ref / max(1 - k_ref * aim, 0.2)  # a lane inside a bend turns tighter
        # In a steady bend the centre's velocity leads the body by the slip asin(k L / 2); taking it from
        # the lane's curvature, not from the last command, keeps the loop from oscillating.
        slip = math.asin(max(-1.0, min(1.0, k_lane * ego.LENGTH / 2)))
        heading_error = _wrap(geometry.heading_at(ego.s) - (ego.heading + slip))
        curvature = k_lane + 2 * (aim - ego.d) / lookahead**2 + 2 * heading_error / lookahead
        # highway-env: heading rate = v sin(beta) / (L/2) with slip beta = atan(tan(steer) / 2).
        beta = math.asin(max(-1.0, min(1.0, curvature * ego.LENGTH / 2)))
        steer = math.atan(2 * math.tan(beta))
        return np.array([np.clip(steer / ego.max_steer + self.noise, -1, 1)], dtype=np.float32)

    def _band(self, env, centre: float) -> tuple[float, float]:
        """How far (``d``) the aim may go on either side of the lane centre: to 0.15 m short of the
        markings where no vehicle is alongside in the next lane, else keeping the body in the lane; and
        always keeping the body 0.5 m off the barriers."""
        ego, layout = env.ego, env.layout
        inside = layout.lane_width / 2 - ego.WIDTH / 2 - 0.1
        free = layout.lane_width / 2 - 0.15
        wall = layout.barrier_offset - ego.WIDTH / 2 - 0.5
        low = centre - (free if self._side_is_free(env, centre - layout.lane_width) else inside)
        high = centre + (free if self._side_is_free(env, centre + layout.lane_width) else inside)
        return max(low, -wall), min(high, wall)

    def _side_is_free(self, env, centre: float) -> bool:
        """No vehicle near alongside in the lane centred at ``centre`` (beyond the road: free)."""
        ego = env.ego
        for vehicle in _vehicles(env):
            if vehicle is not ego and abs(vehicle.d - centre) < 0.75 * env.layout.lane_width:
                if abs(vehicle.s - ego.s) < ego.LENGTH + 6.0:
                    return False
        return True

    def _pick_lane(self, env) -> int:
        """At a lane-change opportunity: the lane (this one or a neighbour with room) with the nearest
        vehicle ahead, so the ego often drives behind someone and the gap ahead varies; a random
        neighbour with room when no lane has anyone within 60 m ahead."""
        lanes = [self.target] + [
            lane for lane in (self.target - 1, self.target + 1)
            if 0 <= lane < env.layout.lanes and self._lane_has_room(env, lane)
        ]
        ahead = {lane: self._nearest_ahead(env, lane) for lane in lanes}
        best = min(lanes, key=lambda lane: ahead[lane])
        if ahead[best] < 60.0:
            return best
        return int(self.rng.choice(lanes[1:])) if len(lanes) > 1 else self.target

    def _nearest_ahead(self, env, lane: int) -> float:
        """Metres (centre to centre) to the nearest vehicle ahead in ``lane``; inf when none."""
        ego, centre = env.ego, env.layout.lane_offsets[lane]
        gaps = [v.s - ego.s for v in _vehicles(env)
                if v is not ego and abs(v.d - centre) < 0.75 * env.layout.lane_width and v.s > ego.s]
        return min(gaps, default=math.inf)

    def _lane_has_room(self, env, lane: int) -> bool:
        """No vehicle in ``lane`` close ahead, or close behind given how fast it is catching up."""
        ego, layout = env.ego, env.layout
        centre = layout.lane_offsets[lane]
        for vehicle in _vehicles(env):
            if vehicle is ego or abs(vehicle.d - centre) >= 0.75 * layout.lane_width:
                continue
            ahead = vehicle.s - ego.s
            closing = vehicle.speed - ego.speed
            if -(10.0 + 3.0 * max(closing, 0.0)) < ahead < 12.0 + 3.0 * max(-closing, 0.0):
                return False
        return True


def _vehicles(env) -> list:
    """Every vehicle of a recorder's env: the highway env's live on its highway-env road, the bullet
    env keeps a plain list."""
    return env.cars if hasattr(env, "cars") else env.road.vehicles


@functools.cache
def corpus_routes() -> list:
    """``(route file, Route)`` of every packaged route, parsed once per process."""
    return [(f, r) for f in ROUTE_FILES for r in load_routes(packaged_route_file(f)).values()]


def in_domain_route(setting: InDomain, rng: np.random.Generator) -> tuple[str, Any]:
    """``(route file name, Route)``: one of the suite's routes, drawn from ``rng``, for an in-domain video
    (the file by name: a path would make ``corpus.json`` depend on where the repository sits)."""
    routes = load_routes(setting.route_file)
    missing = [r for r in setting.route_ids if r not in routes]
    if missing:
        raise ValueError(f"in-domain corpus: route ids {missing} are not in {setting.route_file}")
    route_id = setting.route_ids[int(rng.integers(len(setting.route_ids)))]
    return Path(setting.route_file).name, routes[route_id]


def in_domain_options(setting: InDomain, plan: VideoPlan) -> dict[str, Any]:
    """The suite's env options for an in-domain video, with the corpus' frame size and frame interval
    (an env option of the suite that disagrees with them is an error: the frames would not be the RL
    env's)."""
    options = dict(setting.env_options)
    for key, value in (("image_size", plan.image_size), ("dt", 1.0 / plan.fps)):
        if key in options and not math.isclose(float(options[key]), value):
            raise ValueError(f"in-domain corpus: the suite's env option {key} is {options[key]!r}, the corpus' "
                             f"{value!r} (image_size, and dt = 1/fps); set the corpus block to match")
        options[key] = value
    return options


def warmup_steps(plan: VideoPlan) -> int:
    """Unrecorded steps before a video's first frame: none for a quarter of the videos (they show the
    spawn, often off-centre and turned, and the recovery), else 3-15 s, in which the ego catches up with
    the traffic ahead (it spawns with its lane clear for 30 m, so a video from the spawn on would rarely
    show anyone close ahead)."""
    rng = plan.rng
    seconds = 0.0 if rng.random() < 1 / 4 else rng.uniform(3.0, 15.0)
    plan.meta["warmup_seconds"] = round(seconds, 3)
    return round(seconds * plan.fps)


def drive(
    env: Any, plan: VideoPlan, warmup: int, targets: Callable[[Any, dict[str, float]], dict[str, float]]
) -> Iterator[FrameRecord]:
    """Drive a labelled env with :class:`LaneKeepingAutopilot`: ``warmup`` steps unrecorded, then
    ``plan.frames`` frames (fewer when a crash or the route's end stops it: ``plan.ended`` says which),
    each with the ground truth, ``targets(env, state)`` (the probe's, in the recorder's image units)
    included; the env is closed at the end."""
    rng = plan.rng
    frame, _ = env.reset(seed=int(rng.integers(2**31)))
    driver = LaneKeepingAutopilot(rng)

    def record(frame: np.ndarray) -> FrameRecord:
        state = env.driving_state()
        state.update(targets(env, state))
        state["gap_ahead"] = min(state["gap_ahead"], GAP_CAP)
        labels = env.labels
        return FrameRecord(frame, labels.drivable, labels.lanes, labels.boxes, state)

    try:
        for _ in range(warmup):
            frame, _, terminated, truncated, _ = env.step(driver(env))
            if terminated or truncated:  # nothing recorded: make-videos discards the video
                plan.ended = "collision" if terminated else "route_end"
                return
        yield record(frame)
        for step in range(1, plan.frames):
            frame, _, terminated, truncated, _ = env.step(driver(env))
            if terminated:  # a crash: the footage ends before it
                plan.ended = "collision"
                return
            yield record(frame)
            if truncated and step < plan.frames - 1:
                plan.ended = "route_end"
                return
    finally:
        env.close()  # the bullet env's pybullet client; a no-op for highway
