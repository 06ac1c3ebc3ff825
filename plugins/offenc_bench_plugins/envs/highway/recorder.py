"""The ``highway`` env's corpus recorder (``make-videos --env highway``): the top-down view driven by the
lane-keeping autopilot under a look of its own per video (biome colours, textures, light, shadows) and its
own view range, never the RL env's."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np

from offenc_bench.plugin_utils import CorpusRecorder, FrameRecord, VideoPlan
from offenc_bench.route_env.recording import (
    corpus_routes,
    drive,
    hsv_colour,
    in_domain_options,
    in_domain_route,
    jitter,
    sample_road,
    warmup_steps,
)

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


def sample_appearance(rng: np.random.Generator):
    """A random look for one video (never the RL env's): biome colours, textures, light, shadows."""
    from offenc_bench.route_env.topdown import Appearance

    biome = str(rng.choice(sorted(BIOMES)))
    palette = {key: jitter(value, rng, 14) for key, value in BIOMES[biome].items()}
    white = jitter((240, 240, 236), rng, 12)
    yellow = jitter((236, 190, 40), rng, 14)
    night = rng.random() < 0.15
    level = rng.uniform(0.45, 0.6) if night else rng.uniform(0.8, 1.2)
    warmth = rng.uniform(-0.1, 0.1)  # colour temperature: warm light boosts red and cuts blue
    gain = (level * (1 + warmth), level, level * (1 - warmth) * (1.15 if night else 1.0))
    look = Appearance(
        **palette,
        marking=white,
        edge_marking=yellow if rng.random() < 0.5 else white,
        windscreen=jitter((30, 36, 44), rng, 10),
        ego=hsv_colour(rng),
        traffic=tuple(hsv_colour(rng) for _ in range(6)),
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


def sample_highway_options(rng: np.random.Generator, image_size: int, fps: int,
                           look_rng: np.random.Generator | None = None) -> dict[str, Any]:
    """Road, traffic and camera for one video; the view range differs from the RL env's 28 m / 12 m. A
    shared look (``look_rng``) fixes the view range for all its videos; without one the draws keep their
    old order (the same corpus bytes as before shared looks existed)."""
    view = look_rng if look_rng is not None else rng
    options = {
        **sample_road(rng, image_size),
        "speed": round(float(rng.uniform(6.0, 14.0)), 3),
        "dt": 1.0 / fps,
        "view_ahead": round(float(view.uniform(32.0, 44.0)), 3),
        "view_behind": round(float(view.uniform(6.0, 10.0)), 3),
    }
    options["spawn_jitter"] = round(float(rng.uniform(0.3, 1.5)), 3)  # some start off-centre and turned
    return options


def record_highway(plan: VideoPlan) -> Iterator[FrameRecord]:
    """The ``highway`` env driven by :class:`LaneKeepingAutopilot` with a corpus appearance, or, for an
    in-domain plan, in the suite's options and routes and the env's own look."""
    from offenc_bench_plugins.envs.highway import HighwayDrivingEnv

    rng = plan.rng
    if plan.in_domain is not None:  # the RL env itself: the suite's options and routes, its own look
        route_file, route = in_domain_route(plan.in_domain, rng)
        options, (biome, look) = in_domain_options(plan.in_domain, plan), (None, None)
    else:
        routes = corpus_routes()
        route_file, route = routes[int(rng.integers(len(routes)))]
        options = sample_highway_options(rng, plan.image_size, plan.fps, plan.look_rng)
        biome, look = sample_appearance(plan.look_stream)
    plan.meta.update(
        route_file=route_file,
        route_id=route.route_id,
        town=route.town,
        biome=biome,
        env_options=options,
        appearance=None if look is None else look.as_dict(),
    )
    warmup = warmup_steps(plan)
    env = HighwayDrivingEnv(routes=[route], max_steps=plan.frames + warmup, appearance=look, labels=True,
                            **options)
    yield from drive(env, plan, warmup, highway_probe_targets)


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


PROBE_UNITS: dict[str, tuple[str, str]] = {
    "probe_lateral_offset": ("px", "px of the frame the ego's centre sits left of its lane's centre "
                             "line (lateral_offset / metres per px of the video's view range)"),
    "probe_heading_error": ("px", "px the road's direction, drawn from the ego's centre to the top "
                            "edge, leans right of the car's axis: tan(heading_error) * rows above the "
                            "ego, clipped to half the frame (positive = car turned left)"),
    "probe_gap_ahead": ("px", "px bumper to bumper to the vehicle in the ego's path, capped at "
                        f"{GAP_CAP_FRACTION:g} x the frame height (inside the view ahead in every video)"),
    "probe_road_offset": ("px", "px of the frame the ego's centre sits left of the road's centre line "
                          "(d / metres per px)"),
}


def _rl_appearance() -> dict[str, Any]:
    from offenc_bench.route_env.topdown import Appearance

    return Appearance().as_dict()


def _recorder() -> CorpusRecorder:
    from offenc_bench.route_env.topdown import BOX_CLASSES

    return CorpusRecorder(record=record_highway, probe_units=PROBE_UNITS, box_classes=tuple(BOX_CLASSES),
                          rl_appearance=_rl_appearance, in_domain=True,
                          appearance_note="every video draws its own look and camera range, none the RL env's "
                                          "(rl_appearance, view 28 m ahead / 12 m behind)")


RECORDER = _recorder()
