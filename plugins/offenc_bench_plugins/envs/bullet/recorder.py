"""The ``bullet`` env's corpus recorder (``make-videos --env bullet``): the first-person camera driven by
the lane-keeping autopilot, mounted differently from the RL env's camera (height, field of view, pitch)
under a look of its own per video: the dashcam setting of the paper."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np

from offenc_bench.plugin_utils import GAP_CAP, CorpusRecorder, FrameRecord, VideoPlan
from offenc_bench.route_env.recording import (
    corpus_routes,
    drive,
    in_domain_options,
    in_domain_route,
    sample_road,
    warmup_steps,
)


def sample_mount(rng: np.random.Generator) -> dict[str, float]:
    """A camera mount unlike the RL env's (1.6 m high, 90 degrees, pitched 4 degrees down): narrower or
    wider, lower or higher, never its mount."""
    return {
        "fov": round(float(rng.uniform(70.0, 85.0) if rng.random() < 0.5 else rng.uniform(95.0, 110.0)), 3),
        "camera_height": round(
            float(rng.uniform(1.2, 1.45) if rng.random() < 0.5 else rng.uniform(1.75, 2.4)), 3
        ),
        "camera_pitch": round(float(rng.uniform(0.0, 10.0)), 3),
    }


def sample_bullet_options(rng: np.random.Generator, image_size: int, fps: int,
                          look_rng: np.random.Generator | None = None) -> dict[str, Any]:
    """Road, traffic and camera for one ``bullet`` video; the camera's mount (:func:`sample_mount`) is
    drawn from ``look_rng`` when the video's look is a shared one, else from ``rng`` in the same order as
    always (so a corpus without shared looks renders the same bytes as before they existed)."""
    options = {
        **sample_road(rng, image_size),
        "parked": round(float(rng.uniform(0.0, 8.0)), 3),
        "roadside": round(float(rng.uniform(0.4, 2.0)), 3),
        "speed": round(float(rng.uniform(6.0, 14.0)), 3),
        "dt": 1.0 / fps,
    }
    if look_rng is None:
        options.update(sample_mount(rng))
    options["spawn_jitter"] = round(float(rng.uniform(0.3, 1.5)), 3)  # some start off-centre and turned
    if look_rng is not None:
        options.update(sample_mount(look_rng))
    return options


def record_bullet(plan: VideoPlan) -> Iterator[FrameRecord]:
    """The first-person ``bullet`` env driven by :class:`LaneKeepingAutopilot` with a random look
    (:func:`offenc_bench_plugins.envs.bullet.look.sample_appearance`: never the RL env's default), or, for
    an in-domain plan, in the suite's options and routes and the env's own look (``appearance`` None in
    the video's entry: the default one, or the env's per-episode draw with ``randomize_appearance``).

    Labels as :func:`record_highway`'s: drivable area and lane paint of the visible ground, and the
    visible vehicles' image boxes (class 0; the first-person camera never shows the ego).
    """
    from offenc_bench_plugins.envs.bullet import BulletDrivingEnv
    from offenc_bench_plugins.envs.bullet.look import sample_appearance as sample_bullet_appearance

    rng = plan.rng
    if plan.in_domain is not None:  # the RL env itself: the suite's options and routes, its own look
        route_file, route = in_domain_route(plan.in_domain, rng)
        options, look = in_domain_options(plan.in_domain, plan), None
    else:
        routes = corpus_routes()
        route_file, route = routes[int(rng.integers(len(routes)))]
        options = sample_bullet_options(rng, plan.image_size, plan.fps, plan.look_rng)
        look = sample_bullet_appearance(plan.look_stream)
    plan.meta.update(
        route_file=route_file,
        route_id=route.route_id,
        town=route.town,
        env_options=options,
        appearance=None if look is None else look.as_dict(),
    )
    warmup = warmup_steps(plan)
    # TinyRenderer whatever the machine: a corpus is the same bytes on a GPU node and on a laptop
    env = BulletDrivingEnv(routes=[route], max_steps=plan.frames + warmup, appearance=look, labels=True,
                           **{**options, "renderer": "tiny"})
    yield from drive(env, plan, warmup, bullet_probe_targets)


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
    from offenc_bench_plugins.envs.bullet.render import CAMERA_FORWARD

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


PROBE_UNITS: dict[str, tuple[str, str]] = {
    "probe_lateral_offset": ("px", "px right of the centre column where the ego lane's centre line "
                             "crosses the bottom image row (positive = car left of the lane centre)"),
    "probe_heading_error": ("px", "px right of the centre column of the vanishing point of the road's "
                            "direction at the ego (positive = car turned left)"),
    "probe_gap_ahead": ("m", f"m bumper to bumper to the vehicle in the ego's path, <= {GAP_CAP:g} (a "
                        "perspective camera shows distance only as 1/distance: no pixel unit is even)"),
    "probe_road_offset": ("px", "px right of the centre column where the road's centre line crosses the "
                          "bottom image row (positive = car left of the road centre)"),
}


def _rl_appearance() -> dict[str, Any]:
    from offenc_bench_plugins.envs.bullet.look import Appearance

    return Appearance().as_dict()


def _recorder() -> CorpusRecorder:
    from offenc_bench.route_env.topdown import BOX_CLASSES

    return CorpusRecorder(record=record_bullet, probe_units=PROBE_UNITS, box_classes=tuple(BOX_CLASSES),
                          rl_appearance=_rl_appearance, in_domain=True,
                          appearance_note="every video draws its own look and camera mount (height, field "
                                          "of view, pitch), none the RL env's (rl_appearance; camera 1.6 m "
                                          "high, 90 degrees, pitched 4 degrees down)")


RECORDER = _recorder()
