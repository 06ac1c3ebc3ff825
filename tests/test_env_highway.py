"""The ``highway`` env plugin: spaces, gymnasium and plugin integration, driving semantics, seeding, options.

Semantics are checked on a straight 1 km route built here (nothing random but the spawn and the lane once
traffic and spawn jitter are off); the real packaged routes check geometry, traffic and the default setup.
Images are small (16-64 px) so the whole file runs in seconds.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from driving_helpers import run, straight_route
from offenc_bench_plugins.envs.highway import HighwayDrivingEnv, StoppedVehicle, make_env

from offenc_bench import RewardCoefficients
from offenc_bench.route_env.road import RoadLayout, RouteGeometry, RouteNetwork
from offenc_bench.route_env.topdown import EGO_COLOUR, GROUND, TRAFFIC_COLOURS
from offenc_bench.suite.routes import Route, load_routes, packaged_route_file

QUIET = {"traffic": 0.0, "spawn_jitter": 0.0}
INFO_KEYS = {"lane_invasion", "collision", "route_id", "route_completion", "distance_m"}


def wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def keep_lane(env: HighwayDrivingEnv) -> np.ndarray:
    """A lane-keeping driver with privileged state: curvature feed-forward plus lateral/heading feedback.

    In turns highway-env's bicycle (referenced at its centre) swings its nose out by about ``L^2/(8R)``, so
    it aims a little inside the lane centre; its velocity leads the body by the slip angle ``beta``.
    """
    ego, geometry, layout = env.ego, env._active.geometry, env.layout
    offset = layout.lane_offsets[layout.lane_at(ego.d)]
    k_ref = wrap(geometry.heading_at(ego.s + 2.5) - geometry.heading_at(ego.s + 0.5)) / 2.0
    k_ref /= max(1 - k_ref * offset, 0.2)  # curvature of the offset lane
    offset += k_ref * (ego.LENGTH / 2) ** 2 / 2.4
    beta = math.asin(max(-1.0, min(1.0, k_ref * ego.LENGTH / 2)))
    heading_error = wrap(ego.heading + beta - geometry.heading_at(ego.s))
    kappa = k_ref - 0.15 * (ego.d - offset) - 0.8 * heading_error
    slip = math.asin(max(-1.0, min(1.0, kappa * ego.LENGTH / 2)))
    return np.array([math.atan(2 * math.tan(slip)) / ego.max_steer], dtype=np.float32)


@pytest.fixture(scope="module")
def training_routes() -> dict[str, Route]:
    return load_routes(packaged_route_file())


# -- spaces, gymnasium, plugin -----------------------------------------------------------------------------


# -- driving semantics on a straight road ------------------------------------------------------------------


@pytest.mark.parametrize("speed", [8.0, 15.0])
def test_autopilot_stops_behind_a_stopped_vehicle(speed):
    env = HighwayDrivingEnv(
        routes=[straight_route()],
        max_steps=300,
        image_size=16,
        speed=speed,
        stopped_vehicle_ahead=40.0,
        **QUIET,
    )
    env.reset(seed=5)
    stopped = next(v for v in env.road.vehicles if isinstance(v, StoppedVehicle))
    assert stopped.d == pytest.approx(env.ego.d) and stopped.s - env.ego.s == pytest.approx(40.0, abs=0.1)
    rewards, infos, terminated, truncated = run(env, lambda e: np.zeros(1, np.float32), 300)
    assert truncated and not terminated and sum(i["collision"] for i in infos) == 0
    assert infos[-1]["speed"] < 0.05
    bumper_gap = stopped.s - env.ego.s - (stopped.LENGTH + env.ego.LENGTH) / 2
    assert 1.0 < bumper_gap < 15.0


# -- the picture ---------------------------------------------------------------------------------------------


def test_frame_shows_road_markings_ego_and_the_car_ahead():
    env = HighwayDrivingEnv(routes=[straight_route()], image_size=64, stopped_vehicle_ahead=15.0, **QUIET)
    obs, _ = env.reset(seed=1)
    r = env.renderer
    px, row0, col0 = r.metres_per_px, int(r.ego_row), int(r.ego_col)
    assert np.abs(obs[row0, col0].astype(int) - EGO_COLOUR).max() < 10  # the ego, pointing up
    ahead = int(r.ego_row - 15.0 / px)
    assert np.abs(obs[ahead, col0].astype(int) - TRAFFIC_COLOURS[1]).max() < 10  # the stopped car, above it
    assert np.abs(obs[:, :3].astype(int) - GROUND).max() < 10  # far to the left: ground
    rows = obs[:28].astype(int).sum(axis=2)  # above both cars
    asphalt = rows[:, col0]
    for k, mark in enumerate(env.layout.marking_offsets):
        col = int(r.ego_col - (mark - env.ego.d) / px)  # left of the ego is left in the image
        lit = (rows[:, col - 1 : col + 2].max(axis=1) > asphalt + 150).mean()
        if k in (0, env.layout.lanes):
            assert lit > 0.9, f"edge line {k} at column {col} is not solid"
        else:
            assert 0.15 < lit < 0.6, f"lane marking {k} at column {col} is not dashed"
    # Driving forward moves the dashes down the image.
    col = int(r.ego_col - (env.layout.marking_offsets[1] - env.ego.d) / px)
    before = obs[:28, col - 1 : col + 2].astype(float).mean(axis=(1, 2))
    obs, *_ = env.step(np.zeros(1, np.float32))
    after = obs[:28, col - 1 : col + 2].astype(float).mean(axis=(1, 2))
    shift = 0.8 / px  # metres per step over metres per pixel
    down = np.abs(after[2:] - np.interp(np.arange(2, 28) - shift, np.arange(28), before)).mean()
    up = np.abs(after[2:] - np.interp(np.arange(2, 28) + shift, np.arange(28), before)).mean()
    assert down < up


# -- real routes: geometry, traffic, seeding ---------------------------------------------------------------


def test_lane_geometry_round_trips_and_keeps_its_pass(training_routes):
    route = training_routes["46"]  # drives s ~ 100-600 and s ~ 1720-2190 over the same road
    geometry = RouteGeometry(route.centerline, route.arc_length)
    rng = np.random.default_rng(0)
    for s in rng.uniform(0, geometry.length, 200):
        d = float(rng.uniform(-5, 5))
        got_s, got_d, _ = geometry.project_near(geometry.position(s, d)[None], geometry.vertex_at(s))
        assert abs(got_s[0] - s) < 0.5 and abs(got_d[0] - d) < 0.1
    point = geometry.position(300.0, 0.0)
    assert abs(geometry.project(*point)[1]) < 0.1  # globally: some pass of the road is right there
    s_near, _, _ = geometry.project_near(point[None], geometry.vertex_at(290.0))
    assert s_near[0] == pytest.approx(300.0, abs=0.5)  # locally: still the first pass
    network = RouteNetwork(geometry, RoadLayout(lanes=3, lane_width=3.5))
    lane = network.get_lane(network.lane_index(2))
    s, lateral = lane.local_coordinates(lane.position(1000.0, 0.4))
    assert s == pytest.approx(1000.0, abs=0.3) and lateral == pytest.approx(0.4, abs=0.05)
    assert network.get_closest_lane_index(lane.position(1000.0, 0.0)) == network.lane_index(2)


def test_traffic_on_real_routes_with_a_lane_keeping_driver():
    env = HighwayDrivingEnv(image_size=16, traffic=2.0)
    seen = set()
    for seed in range(3):
        env.reset(seed=seed)
        assert len(env.road.vehicles) > 5
        rewards, infos, terminated, _ = run(env, keep_lane, 250)
        seen.add(infos[-1]["route_id"])
        assert not terminated and sum(i["collision"] for i in infos) == 0
        # Traffic moves along its lanes at IDM speeds; nobody drives backwards.
        assert all(v.speed >= 0 for v in env.road.vehicles)
        assert infos[-1]["distance_m"] > 0.5 * 8.0 * 0.1 * len(infos)
    assert len(seen) >= 2


def test_same_seed_same_episode_different_seeds_different_spawns():
    def episode(seed: int) -> tuple[list[np.ndarray], list[dict]]:
        env = HighwayDrivingEnv(image_size=32, traffic=1.5)
        obs, info = env.reset(seed=seed)
        frames, infos = [obs], [info]
        actions = np.random.default_rng(7).uniform(-0.2, 0.2, (60, 1)).astype(np.float32)
        for action in actions:
            obs, _, terminated, truncated, info = env.step(action)
            frames.append(obs)
            infos.append(info)
            if terminated or truncated:
                break
        return frames, infos

    frames_a, infos_a = episode(11)
    frames_b, infos_b = episode(11)
    assert len(frames_a) == len(frames_b) and infos_a == infos_b
    assert all(np.array_equal(a, b) for a, b in zip(frames_a, frames_b, strict=True))

    env = HighwayDrivingEnv(image_size=16)
    spawns = set()
    for seed in range(6):
        env.reset(seed=seed)
        spawns.add((env._active.route.route_id, round(env.ego.s, 3), round(env.ego.d, 3)))
    assert len(spawns) == 6
    first, _ = env.reset(seed=0)
    again, _ = env.reset(seed=0)
    assert np.array_equal(first, again)


def test_driving_into_a_car_is_a_vehicle_collision():
    env = HighwayDrivingEnv(routes=[straight_route()], image_size=16, **QUIET)
    env.reset(seed=0)
    ego, lane = env.ego, env.layout.lane_at(env.ego.d)
    # a stopped car 0.2 m ahead of the ego's bumper: no brakes stop 8 m/s within one step
    colour = env.renderer.appearance.traffic[0]
    env.road.vehicles.append(StoppedVehicle(env.road, lane, ego.s + ego.LENGTH + 0.2, 0.0, colour))
    rewards, infos, terminated, _ = run(env, lambda e: np.zeros(1, np.float32), 5)
    assert terminated and infos[-1]["collision"] == 1 and rewards[-1] == -30.0
    assert infos[-1]["collision_with"] == "vehicle"


def test_reset_can_pick_the_route():
    env = HighwayDrivingEnv(image_size=16)
    assert env.reset(seed=0, options={"route_id": "35"})[1]["route_id"] == "35"
    with pytest.raises(ValueError, match="route_id '99' is not one of"):
        env.reset(options={"route_id": "99"})


# -- options and arguments ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"image_size": 8}, "highway option 'image_size' must be an integer in [16, 512], got 8"),
        ({"image_size": 32.5}, "highway option 'image_size' must be an integer in [16, 512], got 32.5"),
        ({"lanes": 0}, "highway option 'lanes' must be an integer in [1, 6], got 0"),
        ({"traffic": -1}, "highway option 'traffic' must be a number in [0, 8], got -1"),
        ({"speed": "fast"}, "highway option 'speed' must be a number in [1, 30], got 'fast'"),
        ({"dt": float("nan")}, "highway option 'dt' must be a number in [0.02, 0.5], got nan"),
        ({"max_steer": True}, "highway option 'max_steer' must be a number in [0.05, 1.047], got True"),
        ({"spawn_jitter": 3}, "highway option 'spawn_jitter' must be a number in [0, 2], got 3"),
        ({"imagesize": 64}, "unknown highway option 'imagesize'; did you mean 'image_size'?"),
    ],
)
def test_bad_options_name_the_option_and_range(options, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        HighwayDrivingEnv(**options)
    with pytest.raises(ValueError, match=re.escape(message)):
        make_env(routes=[straight_route()], max_steps=10, reward=RewardCoefficients(), **options)

