"""``make-videos``: a labelled driving-video corpus rendered from our simulators, for offline pretraining.

An autopilot drives the simulator (:class:`LaneKeepingAutopilot`: lane keeping with curvature
feed-forward and pure-pursuit feedback, weaving across the lane, lapses it recovers from, lane changes
towards traffic when there is room, steering noise; some videos start off-centre and turned, the others
after an unrecorded warm-up; a collision ends a video early) while a camera whose **appearance
differs from the RL environment's** records: every video draws its own scene look (ground, asphalt,
barrier and marking colours from one of several "biomes", car colours, world-fixed noise textures, light
level and colour, vignette, car shadows) and its own camera range (metres seen ahead of and behind the
car: the top-down view's "camera height"), none of them the RL env's, plus its own road (2-4 lanes, lane
width, shoulder), traffic density and speed on a random CARLA route. An encoder pretrained here and used
in the RL env therefore transfers zero-shot, as from BDD100K to CARLA in the paper.

Written under ``out``:

* ``videos/<name>.mp4``: H.264 (libx264; MPEG-4 part 2 where the PyAV wheel lacks it), ``fps`` frames
  per second, square ``image_size`` frames, a keyframe every second so clips seek fast;
* ``labels/<name>.npz``, per frame ``i`` of the video:

  - ``drivable``, ``lanes``: the masks of :class:`~offenc_bench_plugins.envs.topdown_render.SceneLabels`
    (road between the edge lines / lane paint, not under a vehicle), bit-packed along the last axis with
    ``np.packbits``: uint8 ``(N, H, ceil(W / 8))``; ``mask_size`` = ``(H, W)``;
  - ``boxes``: float32 ``(N, K, 5)``: class (0 vehicle, 1 ego), cx, cy, w, h in [0, 1]; class -1 pads;
  - ground truth, float32 ``(N,)``: ``lateral_offset`` (m from the lane centre, positive left),
    ``heading_error`` (rad, positive left), ``gap_ahead`` (m bumper to bumper to the vehicle in the
    ego's path, capped at :data:`GAP_CAP`), ``speed`` (m/s), ``steering`` (command in [-1, 1]), ``s`` (m
    along the route); int8 ``lane`` (0 = rightmost);
  - the linear probe's targets (:data:`PROBE_LABELS`), float32 ``(N,)``, in units the frame shows:
    ``probe_lateral_offset``, ``probe_heading_error``, ``probe_gap_ahead``, ``probe_road_offset`` (from
    the road's centre line). ``highway``: pixels of the top-down frame (:func:`highway_probe_targets`;
    the gap capped at :data:`GAP_CAP_FRACTION` of the frame); ``bullet``: pixels of the first-person
    image but for the gap, in metres (:func:`bullet_probe_targets` says why). ``corpus.json`` describes
    each (``labels``) and gives its unit (``probe_units``);

* ``corpus.json``: what was rendered: format and version, env, seed, requested hours, size, fps, codec,
  label formats, the RL env's appearance for comparison, and per video its file, frames, split, route,
  seed, env options, appearance and why it ended. Written last: a folder without it is not a corpus.

Every 4th video (:data:`VAL_EVERY`; the last one of a corpus under four videos) is in split ``"val"``,
held out for probes. The whole corpus is a function of ``seed`` (and the package version).

Two simulators record (:data:`RECORDERS`, ``--env``): ``highway`` (the top-down view described above) and
``bullet``, the first-person camera of the pybullet env, mounted differently from the RL env's camera
(height, field of view, pitch) under its own randomised look: the dashcam setting of the paper. A
recorder turns a video's random stream into frames with labels; a new simulator adds its own.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from offenc_bench.data.sources import CORPUS_FORMAT

#: 2: the autopilot weaves, lapses, follows traffic and warms up; probe labels in image units; val 1 in 4.
CORPUS_VERSION = 2
#: ``gap_ahead`` is capped here (m): about the farthest the camera sees ahead.
GAP_CAP = 30.0
#: Videos cut short (a crash) below this many seconds are discarded.
MIN_VIDEO_SECONDS = 5.0
#: make-videos gives up after this many short videos in a row (a recorder that always crashes).
MAX_DISCARDS = 20
#: Every ``VAL_EVERY``-th video is held out as ``"val"``: a probe's confidence interval resamples held-out
#: videos, and needs some 20 of them (a suite's corpus of 90 short videos holds 22).
VAL_EVERY = 4
#: Route files whose routes the corpus drives (all of them: the look, not the road, is what differs).
ROUTE_FILES = ("routes_training.xml", "routes_devtest.xml")


@dataclass
class FrameRecord:
    """One rendered frame and what it shows."""

    frame: np.ndarray  # uint8 (H, W, 3)
    drivable: np.ndarray  # bool (H, W)
    lanes: np.ndarray  # bool (H, W)
    boxes: np.ndarray  # float32 (K, 5)
    truth: dict[str, float]


@dataclass
class VideoPlan:
    """What one video records: the recorder fills ``meta`` (route, options, appearance) and ``ended``."""

    name: str
    frames: int
    image_size: int
    fps: int
    rng: np.random.Generator
    meta: dict[str, Any] = field(default_factory=dict)
    ended: str = "length"


#: A recorder yields up to ``plan.frames`` records for one video, filling ``plan.meta`` and ``plan.ended``.
Recorder = Callable[[VideoPlan], Iterator[FrameRecord]]


# -- the highway recorder -----------------------------------------------------------------------------------

#: Scene palettes ("biomes"); each video jitters one. None is the RL env's grass green and grey asphalt.
BIOMES: dict[str, dict[str, tuple[int, int, int]]] = {
    "desert": {
        "ground": (196, 168, 118),
        "shoulder": (168, 150, 120),
        "asphalt": (112, 104, 100),
        "barrier": (150, 80, 60),
    },
    "snow": {
        "ground": (228, 232, 238),
        "shoulder": (170, 172, 178),
        "asphalt": (58, 60, 66),
        "barrier": (200, 60, 50),
    },
    "autumn": {
        "ground": (150, 96, 52),
        "shoulder": (120, 110, 100),
        "asphalt": (88, 84, 80),
        "barrier": (220, 220, 210),
    },
    "concrete": {
        "ground": (164, 164, 158),
        "shoulder": (132, 132, 128),
        "asphalt": (62, 66, 78),
        "barrier": (240, 200, 40),
    },
    "dry_grass": {
        "ground": (150, 150, 84),
        "shoulder": (128, 122, 104),
        "asphalt": (100, 100, 108),
        "barrier": (90, 90, 96),
    },
    "red_soil": {
        "ground": (156, 82, 58),
        "shoulder": (140, 110, 96),
        "asphalt": (72, 70, 74),
        "barrier": (210, 210, 200),
    },
}


def _jitter(colour: Sequence[int], rng: np.random.Generator, amount: int) -> tuple[int, int, int]:
    return tuple(int(np.clip(c + rng.integers(-amount, amount + 1), 0, 255)) for c in colour)


def _hsv_colour(rng: np.random.Generator) -> tuple[int, int, int]:
    import colorsys

    r, g, b = colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0.15, 0.95), rng.uniform(0.25, 0.98))
    return int(255 * r), int(255 * g), int(255 * b)


def sample_appearance(rng: np.random.Generator):
    """A random look for one video (never the RL env's): biome colours, textures, light, shadows."""
    from offenc_bench_plugins.envs.topdown_render import Appearance

    biome = str(rng.choice(sorted(BIOMES)))
    palette = {key: _jitter(value, rng, 14) for key, value in BIOMES[biome].items()}
    white = _jitter((240, 240, 236), rng, 12)
    yellow = _jitter((236, 190, 40), rng, 14)
    night = rng.random() < 0.15
    level = rng.uniform(0.45, 0.6) if night else rng.uniform(0.8, 1.2)
    warmth = rng.uniform(-0.1, 0.1)  # colour temperature: warm light boosts red and cuts blue
    gain = (level * (1 + warmth), level, level * (1 - warmth) * (1.15 if night else 1.0))
    look = Appearance(
        **palette,
        marking=white,
        edge_marking=yellow if rng.random() < 0.5 else white,
        windscreen=_jitter((30, 36, 44), rng, 10),
        ego=_hsv_colour(rng),
        traffic=tuple(_hsv_colour(rng) for _ in range(6)),
        texture=(
            rng.uniform(0.1, 0.3),
            rng.uniform(0.0, 0.1),
            rng.uniform(0.05, 0.2),
            rng.uniform(0.04, 0.14),
            rng.uniform(0.0, 0.1),
        ),
        texture_scale=rng.uniform(0.2, 0.6),
        texture_seed=int(rng.integers(2**31)),
        gain=tuple(round(g, 4) for g in gain),
        vignette=rng.uniform(0.0, 0.35),
        shadow=rng.uniform(0.2, 0.5) if rng.random() < 0.75 else 0.0,
        sun=rng.uniform(0, 2 * math.pi),
        shadow_length=rng.uniform(0.4, 1.5),
    )
    return biome, look


def _sample_road(rng: np.random.Generator, image_size: int) -> dict[str, Any]:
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


def sample_highway_options(rng: np.random.Generator, image_size: int, fps: int) -> dict[str, Any]:
    """Road, traffic and camera for one video; the view range differs from the RL env's 28 m / 12 m."""
    return {
        **_sample_road(rng, image_size),
        "speed": round(float(rng.uniform(6.0, 14.0)), 3),
        "dt": 1.0 / fps,
        "view_ahead": round(float(rng.uniform(32.0, 44.0)), 3),
        "view_behind": round(float(rng.uniform(6.0, 10.0)), 3),
        "spawn_jitter": round(float(rng.uniform(0.3, 1.5)), 3),  # some start off-centre and turned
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
def _corpus_routes() -> list:
    """``(route file, Route)`` of every packaged route, parsed once per process."""
    from offenc_bench.routes import load_routes, packaged_route_file

    return [(f, r) for f in ROUTE_FILES for r in load_routes(packaged_route_file(f)).values()]


def record_highway(plan: VideoPlan) -> Iterator[FrameRecord]:
    """The ``highway`` env driven by :class:`LaneKeepingAutopilot` with a corpus appearance."""
    from offenc_bench_plugins.envs.highway import HighwayDrivingEnv

    rng = plan.rng
    routes = _corpus_routes()
    route_file, route = routes[int(rng.integers(len(routes)))]
    options = sample_highway_options(rng, plan.image_size, plan.fps)
    biome, look = sample_appearance(rng)
    plan.meta.update(
        route_file=route_file,
        route_id=route.route_id,
        town=route.town,
        biome=biome,
        env_options=options,
        appearance=look.as_dict(),
    )
    warmup = _warmup_steps(plan)
    env = HighwayDrivingEnv(routes=[route], max_steps=plan.frames + warmup, appearance=look, labels=True,
                            **options)
    yield from _drive(env, plan, warmup, highway_probe_targets)


#: ``probe_gap_ahead`` of the top-down view is capped at this fraction of the frame height (px): inside
#: the view ahead of the ego's front bumper in every corpus video (at least 0.70 of the frame: 32 of at
#: most 42 m ahead, less half a car), so a capped value means "nobody within the cap", never "out of view".
GAP_CAP_FRACTION = 0.65


def highway_probe_targets(env: Any, state: dict[str, float]) -> dict[str, float]:
    """The probe's targets in pixels of the top-down frame (``metres_per_px`` of the video's view range).

    ``probe_lateral_offset``: px the ego's centre sits left of its lane's centre line (a lane is only 3-4
    px wide at 48 px, so this stays within about +-2 px); ``probe_road_offset``: px it sits left of the
    road's centre line (which lane it is in, and where in it); ``probe_heading_error``: px the road's
    direction, drawn from the ego's centre up to the top edge, leans right of the car's axis
    (``tan(heading error) * rows above the ego``, clipped to half the frame; positive = car turned left);
    ``probe_gap_ahead``: px bumper to bumper to the vehicle in the ego's path, capped at
    :data:`GAP_CAP_FRACTION` of the frame.
    """
    view = env.renderer
    half = view.size / 2
    return {
        "probe_lateral_offset": state["lateral_offset"] / view.metres_per_px,
        "probe_road_offset": state["d"] / view.metres_per_px,
        "probe_heading_error": min(max(math.tan(state["heading_error"]) * view.ego_row, -half), half),
        "probe_gap_ahead": min(state["gap_ahead"] / view.metres_per_px, GAP_CAP_FRACTION * view.size),
    }


def _warmup_steps(plan: VideoPlan) -> int:
    """Unrecorded steps before a video's first frame: none for a quarter of the videos (they show the
    spawn, often off-centre and turned, and the recovery), else 3-15 s, in which the ego catches up with
    the traffic ahead (it spawns with its lane clear for 30 m, so a video from the spawn on would rarely
    show anyone close ahead)."""
    rng = plan.rng
    seconds = 0.0 if rng.random() < 1 / 4 else rng.uniform(3.0, 15.0)
    plan.meta["warmup_seconds"] = round(seconds, 3)
    return round(seconds * plan.fps)


def _drive(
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


def sample_bullet_options(rng: np.random.Generator, image_size: int, fps: int) -> dict[str, Any]:
    """Road, traffic and camera for one ``bullet`` video; the camera's mount differs from the RL env's
    (1.6 m high, 90 degrees, pitched 4 degrees down)."""
    return {
        **_sample_road(rng, image_size),
        "parked": round(float(rng.uniform(0.0, 8.0)), 3),
        "roadside": round(float(rng.uniform(0.4, 2.0)), 3),
        "speed": round(float(rng.uniform(6.0, 14.0)), 3),
        "dt": 1.0 / fps,
        # Narrower or wider than the RL camera, lower or higher: never its mount.
        "fov": round(float(rng.uniform(70.0, 85.0) if rng.random() < 0.5 else rng.uniform(95.0, 110.0)), 3),
        "camera_height": round(
            float(rng.uniform(1.2, 1.45) if rng.random() < 0.5 else rng.uniform(1.75, 2.4)), 3
        ),
        "camera_pitch": round(float(rng.uniform(0.0, 10.0)), 3),
        "spawn_jitter": round(float(rng.uniform(0.3, 1.5)), 3),  # some start off-centre and turned
    }


def record_bullet(plan: VideoPlan) -> Iterator[FrameRecord]:
    """The first-person ``bullet`` env driven by :class:`LaneKeepingAutopilot` with a random look
    (:func:`offenc_bench_plugins.envs.bullet_look.sample_appearance`: never the RL env's default).

    Labels as :func:`record_highway`'s: drivable area and lane paint of the visible ground, and the
    visible vehicles' image boxes (class 0; the first-person camera never shows the ego).
    """
    from offenc_bench_plugins.envs.bullet import BulletDrivingEnv
    from offenc_bench_plugins.envs.bullet_look import sample_appearance as sample_bullet_appearance

    rng = plan.rng
    routes = _corpus_routes()
    route_file, route = routes[int(rng.integers(len(routes)))]
    options = sample_bullet_options(rng, plan.image_size, plan.fps)
    look = sample_bullet_appearance(rng)
    plan.meta.update(
        route_file=route_file,
        route_id=route.route_id,
        town=route.town,
        env_options=options,
        appearance=look.as_dict(),
    )
    warmup = _warmup_steps(plan)
    env = BulletDrivingEnv(routes=[route], max_steps=plan.frames + warmup, appearance=look, labels=True,
                           **options)
    yield from _drive(env, plan, warmup, bullet_probe_targets)


def bullet_probe_targets(env: Any, state: dict[str, float]) -> dict[str, float]:
    """The probe's targets for the first-person camera, in its image (px from the centre column,
    positive right, through the video's field of view, height and pitch).

    ``probe_lateral_offset``: where the ego lane's centre line crosses the bottom image row (the nearest
    ground the camera sees, 1-4 m ahead; the crossing may lie beyond the frame's sides): positive when
    the car is left of the lane centre; ``probe_road_offset``: the same for the road's centre line;
    ``probe_heading_error``: the column of the vanishing point of the road's direction at the ego
    (positive = car turned left); ``probe_gap_ahead`` stays in metres (capped at :data:`GAP_CAP`): a
    perspective camera shows distance only through ``1 / distance`` (a car 30 m ahead sits a pixel or two
    below the horizon at 48 px), so no image row measures it evenly.
    """
    from offenc_bench_plugins.envs.bullet_render import CAMERA_FORWARD

    o, ego, geometry = env.options, env.ego, env.geometry
    size, half = o["image_size"], math.tan(math.radians(o["fov"]) / 2)
    pitch = math.radians(o["camera_pitch"])
    # The bottom row's ray (1, 0, up) in the camera frame meets the ground `depth` m along the optical axis.
    up = (-1 + 1 / size) * half
    depth = o["camera_height"] / (math.sin(pitch) - up * math.cos(pitch))
    ahead = (math.cos(pitch) + up * math.sin(pitch)) * depth  # metres ahead of the camera, on the ground
    c, s = math.cos(ego.heading), math.sin(ego.heading)
    eye = np.asarray(ego.position, float) + CAMERA_FORWARD * np.array([c, s])

    def column(d: float) -> float:
        """Px right of the centre column where the line ``d`` (Frenet) crosses the bottom row."""
        points = np.array([geometry.position(ego.s + k, d) for k in np.arange(-2.0, ahead + 8.0, 0.5)]) - eye
        forward, left = points @ np.array([c, s]), points @ np.array([-s, c])
        return -float(np.interp(ahead, forward, left)) / (depth * half) * size / 2

    return {
        "probe_lateral_offset": column(float(env.layout.lane_offsets[state["lane"]])),
        "probe_road_offset": column(0.0),
        "probe_heading_error": math.tan(state["heading_error"]) / (math.cos(pitch) * half) * size / 2,
        "probe_gap_ahead": min(state["gap_ahead"], GAP_CAP),
    }


#: Env name -> recorder. A new simulator adds its own (same frames, labels and ground truth).
RECORDERS: dict[str, Recorder] = {"bullet": record_bullet, "highway": record_highway}

#: The label arrays that hold the linear probe's targets (:mod:`offenc_bench.probe`), in the units the
#: recorder's frame shows them in; every recorder writes them.
PROBE_LABELS = ("probe_lateral_offset", "probe_heading_error", "probe_gap_ahead", "probe_road_offset")
#: Env name -> what each probe label means, with its unit (corpus.json ``labels`` and ``probe_units``).
PROBE_LABEL_DOCS: dict[str, dict[str, tuple[str, str]]] = {
    "highway": {
        "probe_lateral_offset": ("px", "px of the frame the ego's centre sits left of its lane's centre "
                                 "line (lateral_offset / metres per px of the video's view range)"),
        "probe_heading_error": ("px", "px the road's direction, drawn from the ego's centre to the top "
                                "edge, leans right of the car's axis: tan(heading_error) * rows above the "
                                "ego, clipped to half the frame (positive = car turned left)"),
        "probe_gap_ahead": ("px", "px bumper to bumper to the vehicle in the ego's path, capped at "
                            f"{GAP_CAP_FRACTION:g} x the frame height (inside the view ahead in every video)"),
        "probe_road_offset": ("px", "px of the frame the ego's centre sits left of the road's centre line "
                              "(d / metres per px)"),
    },
    "bullet": {
        "probe_lateral_offset": ("px", "px right of the centre column where the ego lane's centre line "
                                 "crosses the bottom image row (positive = car left of the lane centre)"),
        "probe_heading_error": ("px", "px right of the centre column of the vanishing point of the road's "
                                "direction at the ego (positive = car turned left)"),
        "probe_gap_ahead": ("m", f"m bumper to bumper to the vehicle in the ego's path, <= {GAP_CAP:g} (a "
                            "perspective camera shows distance only as 1/distance: no pixel unit is even)"),
        "probe_road_offset": ("px", "px right of the centre column where the road's centre line crosses the "
                              "bottom image row (positive = car left of the road centre)"),
    },
}


# -- writing ---------------------------------------------------------------------------------------------


def video_codec() -> str:
    """The encoder used: libx264 when the PyAV wheel has it, else MPEG-4 part 2."""
    import av

    return "libx264" if "libx264" in av.codecs_available else "mpeg4"


class VideoWriter:
    """Encodes uint8 RGB frames into an MP4 with PyAV (a keyframe every second for fast seeking)."""

    def __init__(self, path: Path, size: int, fps: int, codec: str) -> None:
        import av

        self._av = av
        self.container = av.open(str(path), "w")
        self.stream = self.container.add_stream(codec, rate=fps)
        self.stream.width = self.stream.height = size
        self.stream.pix_fmt = "yuv420p"
        self.stream.codec_context.gop_size = fps
        if codec == "libx264":
            self.stream.options = {"crf": "18", "preset": "veryfast"}
        else:
            self.stream.codec_context.bit_rate = 40 * size * size * fps // 10
        self.frames = 0

    def write(self, frame: np.ndarray) -> None:
        # Convert here with one swscale thread: a process holding swscale's worker threads must not fork
        # (the DataLoader's workers would hang).
        video_frame = self._av.VideoFrame.from_ndarray(frame, format="rgb24").reformat(
            format="yuv420p", threads=1
        )
        video_frame.pts = self.frames
        for packet in self.stream.encode(video_frame):
            self.container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def _save_labels(path: Path, records: list[FrameRecord]) -> None:
    n = len(records)
    k = max(1, max(len(r.boxes) for r in records))
    boxes = np.zeros((n, k, 5), dtype=np.float32)
    boxes[:, :, 0] = -1
    for i, r in enumerate(records):
        boxes[i, : len(r.boxes)] = r.boxes
    truth = {
        key: np.array([r.truth[key] for r in records], dtype=np.float32)
        for key in ("lateral_offset", "heading_error", "gap_ahead", "speed", "steering", "s", *PROBE_LABELS)
    }
    drivable = np.stack([r.drivable for r in records])
    np.savez_compressed(
        path,
        drivable=np.packbits(drivable, axis=-1),
        lanes=np.packbits(np.stack([r.lanes for r in records]), axis=-1),
        mask_size=np.array(drivable.shape[1:], dtype=np.int32),
        boxes=boxes,
        lane=np.array([r.truth["lane"] for r in records], dtype=np.int8),
        **truth,
    )


@dataclass(frozen=True)
class CorpusSummary:
    """What :func:`make_videos` wrote."""

    out: Path
    videos: int
    frames: int
    seconds: float
    render_seconds: float

    @property
    def frames_per_second(self) -> float:
        """Rendering throughput (frames per wall-clock second, labels and encoding included)."""
        return self.frames / self.render_seconds if self.render_seconds > 0 else float("inf")


def _progress(enabled: bool):
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        ProgressColumn,
        TextColumn,
        TimeRemainingColumn,
    )
    from rich.text import Text

    class FramesPerSecond(ProgressColumn):
        def render(self, task) -> Text:
            return Text(f"{task.speed or 0:.0f} frames/s")

    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        FramesPerSecond(),
        TimeRemainingColumn(),
        disable=not enabled,
    )


def make_videos(
    out: str | os.PathLike,
    hours: float,
    image_size: int = 128,
    fps: int = 10,
    seed: int = 0,
    env: str = "highway",
    video_seconds: float = 60.0,
    overwrite: bool = False,
    progress: bool = True,
) -> CorpusSummary:
    """Render ``hours`` of labelled driving video into ``out`` (layout in the module docstring).

    Args:
        out: the corpus folder; created if missing.
        hours: footage to render (e.g. 0.05 = 3 minutes).
        image_size: frame height and width (px), even, in [16, 512].
        fps: frames per second; also the simulation rate (``dt = 1/fps``), in [2, 50].
        seed: the corpus' random stream: same seed, same corpus.
        env: which simulator renders (a key of :data:`RECORDERS`).
        video_seconds: length of each video; a crash or the route's end cut one short.
        overwrite: replace an existing corpus in ``out`` (else that is an error).
        progress: show a progress bar with frames/s.

    Returns:
        a :class:`CorpusSummary`; open the corpus with :func:`offenc_bench.data.open_source`.
    """
    out = Path(out)
    if env not in RECORDERS:
        raise ValueError(f"unknown env {env!r} for make-videos; available: {', '.join(sorted(RECORDERS))}")
    if not (isinstance(hours, (int, float)) and math.isfinite(hours) and hours > 0):
        raise ValueError(f"hours must be a positive number, got {hours!r}")
    if (
        isinstance(image_size, bool)
        or not isinstance(image_size, int)
        or not 16 <= image_size <= 512
        or image_size % 2
    ):
        raise ValueError(
            f"image_size must be an even integer in [16, 512] (H.264 needs even sizes), got {image_size!r}"
        )
    if isinstance(fps, bool) or not isinstance(fps, int) or not 2 <= fps <= 50:
        raise ValueError(f"fps must be an integer in [2, 50], got {fps!r}")
    if not video_seconds >= MIN_VIDEO_SECONDS:
        raise ValueError(f"video_seconds must be at least {MIN_VIDEO_SECONDS}, got {video_seconds!r}")
    existing = [p for p in (out / "corpus.json", out / "videos", out / "labels") if p.exists()]
    if existing and not overwrite:
        raise FileExistsError(
            f"{out} already holds a corpus ({existing[0].name}); pass overwrite=True "
            "(--overwrite) or choose another folder"
        )
    for path in existing:
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    (out / "videos").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(parents=True, exist_ok=True)

    from offenc_bench import __version__
    from offenc_bench_plugins.envs.topdown_render import BOX_CLASSES, Appearance

    recorder, codec = RECORDERS[env], video_codec()
    total = max(1, round(hours * 3600 * fps))
    per_video = max(round(video_seconds * fps), 2)
    min_frames = round(MIN_VIDEO_SECONDS * fps)
    entries: list[dict[str, Any]] = []
    done = index = discarded = 0
    started = time.perf_counter()
    with _progress(progress) as bar:
        task = bar.add_task(f"make-videos {env}", total=total)
        while done < total:
            name = f"{env}-{index:05d}"
            video_seed = np.random.SeedSequence([seed, index])
            plan = VideoPlan(
                name, min(per_video, total - done), image_size, fps, np.random.default_rng(video_seed)
            )
            plan.frames = max(plan.frames, min(min_frames, per_video))
            writer = VideoWriter(out / "videos" / f"{name}.mp4", image_size, fps, codec)
            records: list[FrameRecord] = []
            for record in recorder(plan):
                writer.write(record.frame)
                record.frame = None  # the video holds it; keep only the labels in memory
                records.append(record)
                bar.advance(task)
            writer.close()
            index += 1
            if len(records) < min_frames:  # a crash right after the start: not worth keeping
                (out / "videos" / f"{name}.mp4").unlink(missing_ok=True)  # none when nothing was written
                bar.advance(task, -len(records))
                discarded += 1
                if discarded >= MAX_DISCARDS:
                    raise RuntimeError(
                        f"{discarded} videos in a row ended within {MIN_VIDEO_SECONDS:g} s (last: "
                        f"{plan.ended}); the {env!r} recorder cannot drive this setup"
                    )
                continue
            discarded = 0
            _save_labels(out / "labels" / f"{name}.npz", records)
            done += len(records)
            entries.append(
                {
                    "name": name,
                    "file": f"{name}.mp4",
                    "frames": len(records),
                    "seed": [seed, index - 1],
                    "ended": plan.ended,
                    **plan.meta,
                }
            )
    elapsed = time.perf_counter() - started
    for k, entry in enumerate(entries):
        last_of_few = 2 <= len(entries) < VAL_EVERY and k == len(entries) - 1
        entry["split"] = "val" if k % VAL_EVERY == VAL_EVERY - 1 or last_of_few else "train"
    info = {
        "format": CORPUS_FORMAT,
        "version": CORPUS_VERSION,
        "generator": f"offenc-bench {__version__} make-videos",
        "env": env,
        "seed": seed,
        "hours_requested": hours,
        "image_size": image_size,
        "fps": fps,
        "video_seconds": video_seconds,
        "codec": codec,
        "frames": done,
        "seconds": done / fps,
        "labels": {
            "drivable": "uint8 (N, H, ceil(W/8)): np.packbits(axis=-1) of the bool road mask (no vehicle)",
            "lanes": "uint8 (N, H, ceil(W/8)): np.packbits(axis=-1) of the bool lane-paint mask",
            "mask_size": "(H, W)",
            "boxes": "float32 (N, K, 5): class, cx, cy, w, h in [0, 1] (x right, y down); class -1 pads",
            "box_classes": list(BOX_CLASSES),
            "lateral_offset": "float32 (N,) m from the lane centre, positive left",
            "heading_error": "float32 (N,) rad, body minus road heading, positive left",
            "gap_ahead": f"float32 (N,) m bumper to bumper to the vehicle in the ego's path, <= {GAP_CAP:g}",
            "speed": "float32 (N,) m/s",
            "steering": "float32 (N,) command in [-1, 1]",
            "s": "float32 (N,) m along the route",
            "lane": "int8 (N,) 0 = rightmost",
            **{key: f"float32 (N,) {text}" for key, (_, text) in PROBE_LABEL_DOCS[env].items()},
        },
        # The unit of each probe target (offenc_bench.probe reads it into its results).
        "probe_units": {key.removeprefix("probe_"): unit for key, (unit, _) in PROBE_LABEL_DOCS[env].items()},
        "appearance_note": "every video draws its own look and camera range, none the RL env's "
        "(rl_appearance, view 28 m ahead / 12 m behind)",
        "rl_appearance": Appearance().as_dict(),
        "videos": entries,
    }
    tmp = out / "corpus.json.tmp"
    tmp.write_text(json.dumps(info, indent=1))
    tmp.replace(out / "corpus.json")
    return CorpusSummary(out, len(entries), done, done / fps, elapsed)


# -- a contact sheet for the docs ------------------------------------------------------------------------


def save_contact_sheet(
    corpus: str | os.PathLike, png: str | os.PathLike, count: int = 6, scale: int = 2
) -> Path:
    """A PNG of ``count`` frames from different videos of a corpus over their drivable and lane masks
    (and vehicle boxes): one column per frame, rows frame / masks, each pixel ``scale`` times."""
    from PIL import Image, ImageDraw

    from offenc_bench.data.sources import Box, FrameReader, open_source

    source = open_source(corpus)
    videos = source.videos[:: max(1, len(source.videos) // count)][:count]
    reader, tiles = FrameReader(), []
    for video in videos:
        index = video.frames // 2
        frame, _ = reader.read(video, [index], Box(0, 0, 1, 1), video.width)
        with np.load(video.labels) as labels:
            width = int(labels["mask_size"][1])
            drivable = np.unpackbits(labels["drivable"][index], axis=-1, count=width).astype(bool)
            lanes = np.unpackbits(labels["lanes"][index], axis=-1, count=width).astype(bool)
            boxes = labels["boxes"][index]
        masks = np.zeros_like(frame[0])
        masks[drivable] = (60, 160, 60)
        masks[lanes] = (255, 255, 255)
        tile = Image.fromarray(np.concatenate([frame[0], masks], axis=0))
        tile = tile.resize((tile.width * scale, tile.height * scale), Image.NEAREST)
        draw = ImageDraw.Draw(tile)
        size = video.width * scale
        for cls, cx, cy, w, h in boxes[boxes[:, 0] >= 0]:
            x0, y0 = (cx - w / 2) * size, (cy - h / 2) * size + size
            draw.rectangle(
                [x0, y0, x0 + w * size, y0 + h * size], outline=(255, 80, 80) if cls == 0 else (80, 160, 255)
            )
        tiles.append(tile)
    sheet = Image.new("RGB", (sum(t.width for t in tiles) + 2 * (len(tiles) - 1), tiles[0].height), "white")
    x = 0
    for tile in tiles:
        sheet.paste(tile, (x, 0))
        x += tile.width + 2
    reader.close()
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(png)
    return png


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The command-line arguments of ``offenc-bench make-videos``."""
    parser.add_argument("--out", required=True, type=Path, help="corpus folder to write")
    parser.add_argument("--hours", required=True, type=float, help="hours of footage (0.05 = 3 minutes)")
    parser.add_argument("--image-size", type=int, default=128, help="frame size in px (default 128)")
    parser.add_argument("--fps", type=int, default=10, help="frames per second (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--env", default="highway", choices=sorted(RECORDERS), help="simulator")
    parser.add_argument("--video-seconds", type=float, default=60.0,
                        help=f"length of each video in s (default 60, at least {MIN_VIDEO_SECONDS:g})")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing corpus in --out")


def run_from_args(args: argparse.Namespace) -> int:
    """Render the corpus the parsed arguments describe and print what was written."""
    summary = make_videos(
        args.out,
        args.hours,
        image_size=args.image_size,
        fps=args.fps,
        seed=args.seed,
        env=args.env,
        video_seconds=args.video_seconds,
        overwrite=args.overwrite,
    )
    print(
        f"wrote {summary.videos} videos, {summary.frames} frames ({summary.seconds / 60:.1f} min) to "
        f"{summary.out} at {summary.frames_per_second:.0f} frames/s"
    )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m offenc_bench.data.corpus --out DIR --hours H`` (what ``offenc-bench make-videos`` runs)."""
    parser = argparse.ArgumentParser(prog="make-videos", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run_from_args(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
