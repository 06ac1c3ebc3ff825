"""The ``bullet`` env plugin: spaces, gymnasium and plugin integration, driving semantics, the picture,
seeding, appearance randomisation, labels, options.

Semantics are checked on a straight 1 km route built here (nothing random but the spawn and the lane once
traffic and spawn jitter are off); the packaged routes check traffic, the scene and the default setup.
Images are small (16-64 px) so the whole file runs in seconds.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from driving_helpers import run, straight_route
from offenc_bench_plugins.envs.bullet import BulletDrivingEnv, make_env
from offenc_bench_plugins.envs.bullet.look import Appearance, paint_atlas, sample_appearance
from offenc_bench_plugins.envs.bullet.scene import SceneBuilder
from offenc_bench_plugins.envs.bullet.sheet import pure_pursuit
from offenc_bench_plugins.envs.bullet.traffic import Car

from offenc_bench import RewardCoefficients

QUIET = {"traffic": 0.0, "spawn_jitter": 0.0}
BARE = {**QUIET, "parked": 0.0, "roadside": 0.0}
INFO_KEYS = {
    "lane_invasion",
    "collision",
    "route_id",
    "route_completion",
    "distance_m",
    "speed",
    "collision_with",
    "outside_lanes_m",
}
STATE_KEYS = {"lateral_offset", "heading_error", "curvature_ahead", "gap_ahead", "lane", "s", "d", "speed", "steering"}


def wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def keep_lane(env: BulletDrivingEnv) -> np.ndarray:
    """Lane keeping with privileged state: steer the heading towards the lane centre (a straight road)."""
    ego, layout = env.ego, env.layout
    offset = layout.lane_offsets[layout.lane_at(ego.d)]
    heading_error = wrap(ego.heading - env.geometry.heading_at(ego.s))
    return np.array([np.clip(-0.15 * (ego.d - offset) - 0.8 * heading_error, -1, 1)], np.float32)


def no_steering(env: BulletDrivingEnv) -> np.ndarray:
    return np.zeros(1, np.float32)


def reset_in_lane(env: BulletDrivingEnv, lane: int) -> None:
    """Reset with the first seed that spawns the ego in ``lane``."""
    for seed in range(50):
        env.reset(seed=seed)
        if env.layout.lane_at(env.ego.d) == lane:
            return
    raise AssertionError(f"no seed below 50 spawns in lane {lane}")


# -- spaces, gymnasium, plugin -----------------------------------------------------------------------------


# -- driving semantics on a straight road ------------------------------------------------------------------


@pytest.mark.parametrize(("seed", "policy"), [(2, keep_lane)])  # no steering: tests/test_route_envs.py
def test_driving_the_lane_centre_is_clean_for_400_steps(seed, policy):
    env = BulletDrivingEnv(routes=[straight_route()], max_steps=400, image_size=16, **QUIET)
    env.reset(seed=seed)
    rewards, infos, terminated, truncated = run(env, policy, 500)
    assert len(rewards) == 400 and truncated and not terminated
    assert sum(rewards) == 0.0
    assert sum(i["lane_invasion"] for i in infos) == 0 and sum(i["collision"] for i in infos) == 0
    assert infos[-1]["distance_m"] == pytest.approx(8.0 * 0.1 * 400, rel=1e-3)
    assert infos[-1]["route_completion"] == pytest.approx(320.0 / 1000.0, rel=1e-2)
    assert infos[-1]["outside_lanes_m"] == 0.0 and infos[-1]["collision_with"] is None


def test_keeping_the_lane_with_spawn_noise_is_clean():
    env = BulletDrivingEnv(
        routes=[straight_route()], max_steps=200, image_size=16, traffic=0.0, spawn_jitter=0.5
    )
    env.reset(seed=3)
    rewards, _, terminated, truncated = run(env, keep_lane, 200)
    assert truncated and not terminated and sum(rewards) == 0.0
    assert abs(env.driving_state()["lateral_offset"]) < 0.1


@pytest.mark.parametrize("speed", [8.0, 15.0])
def test_autopilot_never_hits_a_stopped_vehicle_ahead(speed):
    env = BulletDrivingEnv(
        routes=[straight_route()],
        max_steps=300,
        image_size=16,
        speed=speed,
        stopped_vehicle_ahead=40.0,
        **QUIET,
    )
    env.reset(seed=5)
    stopped = next(c for c in env.cars if c.kind == "stopped")
    assert stopped.d == pytest.approx(env.ego.d) and stopped.s - env.ego.s == pytest.approx(40.0, abs=0.1)
    _, infos, terminated, truncated = run(env, no_steering, 300)
    assert truncated and not terminated and sum(i["collision"] for i in infos) == 0
    assert infos[-1]["speed"] < 0.05
    bumper_gap = stopped.s - env.ego.s - (stopped.LENGTH + env.ego.LENGTH) / 2
    assert 1.0 < bumper_gap < 15.0
    assert env.driving_state()["gap_ahead"] == pytest.approx(bumper_gap, abs=0.05)


def test_driving_into_a_car_is_a_collision():
    env = BulletDrivingEnv(routes=[straight_route()], image_size=16, **QUIET)
    env.reset(seed=0)
    ego = env.ego
    # A car that cuts in 0.2 m ahead of the ego's bumper: no brakes stop 8 m/s within one step.
    env.cars.append(Car(env.geometry, ego.s + ego.LENGTH + 0.2, ego.d, 2.0, "traffic"))
    rewards, infos, terminated, _ = run(env, no_steering, 5)
    assert terminated and len(infos) == 1 and infos[-1]["collision"] == 1 and rewards[-1] == -30.0
    assert infos[-1]["collision_with"] == "vehicle"


# -- the picture ---------------------------------------------------------------------------------------------


def test_frame_sky_above_road_below_and_not_mirrored():
    env = BulletDrivingEnv(routes=[straight_route()], image_size=64, labels=True, **BARE)
    reset_in_lane(env, 0)  # the rightmost lane: the right barrier is near, the left one far
    obs = env._frame.astype(int)
    look = env.appearance
    assert obs[0, :, 2].mean() > obs[0, :, 0].mean() + 40  # a blue sky at the top
    bottom = obs[-8:, 24:40].reshape(-1, 3).mean(axis=0)
    assert np.abs(bottom - np.asarray(look.asphalt)).max() < 25  # asphalt below the car's nose
    labels = env.labels
    assert labels.drivable[-1, 32] and not labels.drivable[:20].any()
    row = labels.drivable[36]  # the road about 7 m ahead
    assert row[:32].sum() > row[32:].sum() + 12  # more road to the left of the rightmost lane
    drawn = env._renderer.drawn[32:]
    assert drawn[:, 32:].sum() > drawn[:, :32].sum()  # the near (right) barrier looks bigger
    # Lane paint is where the labels say, bright against the asphalt.
    paint = obs[labels.lanes].mean(axis=0)
    assert labels.lanes.sum() > 20 and paint.mean() > bottom.mean() + 60
    # The dashes come towards the camera as the car drives on.
    before = labels.lanes.copy()
    env.step(np.zeros(1, np.float32))
    assert not np.array_equal(before, env.labels.lanes)


def test_a_stopped_car_ahead_is_drawn_and_boxed():
    env = BulletDrivingEnv(
        routes=[straight_route()], image_size=64, labels=True, stopped_vehicle_ahead=15.0, **BARE
    )
    env.reset(seed=1)
    boxes = env.labels.boxes
    assert boxes.shape == (1, 5) and boxes[0, 0] == 0.0
    cx, cy, w, h = boxes[0, 1:]
    # Straight ahead; 2 m wide at 11.5 m (bumper to camera) is 2 / 11.5 / (2 tan 45 deg) of the width.
    assert abs(cx - 0.5) < 0.05 and 0.45 < cy < 0.7
    assert w == pytest.approx(2.0 / 11.5 / 2, abs=0.025) and 0.03 < h < 0.15
    # The box is the car: drawn pixels in it, and it hides the road it stands on.
    r0, r1 = int((cy - h / 2) * 64), int((cy + h / 2) * 64)
    c0, c1 = int((cx - w / 2) * 64), int((cx + w / 2) * 64)
    assert env._renderer.drawn[r0:r1, c0:c1].mean() > 0.6 and not env.labels.drivable[r0:r1, c0:c1].any()


def test_real_route_scene_has_roadside_structure_and_traffic():
    env = BulletDrivingEnv(image_size=32, traffic=3.0)
    env.reset(seed=0, options={"route_id": "35"})
    scene = env._active.scene
    built = [scene.chunk(i) for i in range(0, scene.count, max(scene.count // 12, 1))]
    assert sum(len(c.meshes["props"]) for c in built) > 400 and sum(len(c.parked) for c in built) > 0
    assert len(env.cars) > 5
    # A lane keeper drives the real route's bends among the traffic without a collision.
    _, infos, terminated, _ = run(env, pure_pursuit, 120)
    assert not terminated and infos[-1]["distance_m"] > 60.0
    assert all(c.speed >= 0 for c in env.cars)
    assert env._renderer.drawn.mean() > 0.05  # barriers, buildings, trees, cars in view


def test_scene_chunks_are_the_same_whatever_the_build_order():
    env = BulletDrivingEnv(image_size=16)
    env.reset(seed=0, options={"route_id": "31"})
    geometry, layout = env.geometry, env.layout
    a = SceneBuilder(geometry, layout, "Town04/31", 1.0, 3.0).build()
    b = SceneBuilder(geometry, layout, "Town04/31", 1.0, 3.0).build()
    first = [a.chunk(i).meshes["props"].vertices for i in (5, 6, 7)]
    second = [b.chunk(i).meshes["props"].vertices for i in (7, 6, 5)][::-1]
    assert first == second and len(first[0]) > 0


# -- seeding and appearance ----------------------------------------------------------------------------------


def episode(seed: int, steps: int = 40, **options) -> tuple[list[np.ndarray], list[dict]]:
    env = BulletDrivingEnv(image_size=32, **options)
    obs, info = env.reset(seed=seed)
    frames, infos = [obs], [info]
    actions = np.random.default_rng(7).uniform(-0.2, 0.2, (steps, 1)).astype(np.float32)
    for action in actions:
        obs, _, terminated, truncated, info = env.step(action)
        frames.append(obs)
        infos.append(info)
        if terminated or truncated:
            break
    env.close()
    return frames, infos


def test_same_seed_same_frames_and_info():
    frames_a, infos_a = episode(11, traffic=2.0, randomize_appearance=1)
    frames_b, infos_b = episode(11, traffic=2.0, randomize_appearance=1)
    assert len(frames_a) == len(frames_b) and infos_a == infos_b
    assert all(np.array_equal(a, b) for a, b in zip(frames_a, frames_b, strict=True))
    frames_c, _ = episode(12, steps=1, traffic=2.0, randomize_appearance=1)
    assert not np.array_equal(frames_a[0], frames_c[0])


def test_appearance_randomisation_changes_the_frames_not_the_driving():
    plain, plain_infos = episode(5, steps=10)
    varied, varied_infos = episode(5, steps=10, randomize_appearance=1)
    assert plain_infos == varied_infos  # the same spawn and the same driving
    assert all(np.abs(a.astype(int) - b.astype(int)).mean() > 5 for a, b in zip(plain, varied, strict=True))

    env = BulletDrivingEnv(routes=[straight_route()], image_size=32, randomize_appearance=1, **BARE)
    looks, skies = set(), []
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        looks.add(env.appearance)
        skies.append(obs[0].astype(float).mean(axis=0))
    assert len(looks) == 4
    assert min(np.abs(a - b).max() for i, a in enumerate(skies) for b in skies[i + 1 :]) > 3
    fixed = BulletDrivingEnv(routes=[straight_route()], image_size=32, **BARE)
    top = [fixed.reset(seed=seed)[0][0].astype(float).mean(axis=0) for seed in range(3)]
    assert all(np.abs(t - top[0]).max() < 1.0 for t in top)  # off: one look (the sky does not change)
    assert fixed.appearance == Appearance()


def test_sampled_appearances_are_valid_and_paint_an_atlas():
    rng = np.random.default_rng(0)
    for _ in range(20):
        look = sample_appearance(rng)
        for name in ("sky_zenith", "sky_horizon", "asphalt", "marking", "ground", "barrier"):
            colour = getattr(look, name)
            assert len(colour) == 3 and all(0 <= c <= 255 for c in colour)
        assert 0 <= look.texture <= 0.3 and look.light_direction[2] > 0
    atlas = paint_atlas(look)
    assert atlas.shape == (256, 256, 3) and atlas.dtype == np.uint8 and atlas.std() > 10


def test_a_custom_appearance_is_used():
    look = Appearance(sky_zenith=(200, 40, 40), sky_horizon=(220, 60, 60), haze=0.0, clouds=0.0)
    env = BulletDrivingEnv(routes=[straight_route()], image_size=32, appearance=look, **BARE)
    obs, _ = env.reset(seed=0)
    assert obs[0, :, 0].mean() > obs[0, :, 2].mean() + 100  # a red sky


def test_reset_can_pick_the_route_and_the_start():
    env = BulletDrivingEnv(image_size=16)
    assert env.reset(seed=0, options={"route_id": "35"})[1]["route_id"] == "35"
    env.reset(seed=0, options={"route_id": "35", "spawn_s": 0.0})
    assert env.ego.s == pytest.approx(0.0, abs=0.6)
    with pytest.raises(ValueError, match=r"spawn_s must be a distance along the route in \[0, 2773\) m"):
        env.reset(options={"route_id": "35", "spawn_s": 5000.0})
    with pytest.raises(ValueError, match="route_id '99' is not one of"):
        env.reset(options={"route_id": "99"})
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"weather": "rain"})


# -- options and arguments ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"image_size": 8}, "bullet option 'image_size' must be an integer in [16, 512], got 8"),
        ({"image_size": 32.5}, "bullet option 'image_size' must be an integer in [16, 512], got 32.5"),
        ({"fov": 150}, "bullet option 'fov' must be a number in [30, 120], got 150"),
        ({"camera_height": 0.1}, "bullet option 'camera_height' must be a number in [0.5, 5], got 0.1"),
        ({"camera_pitch": -30}, "bullet option 'camera_pitch' must be a number in [-10, 45], got -30"),
        ({"view_distance": 5}, "bullet option 'view_distance' must be a number in [20, 500], got 5"),
        ({"lanes": 0}, "bullet option 'lanes' must be an integer in [1, 6], got 0"),
        ({"traffic": -1}, "bullet option 'traffic' must be a number in [0, 8], got -1"),
        ({"parked": 30}, "bullet option 'parked' must be a number in [0, 20], got 30"),
        ({"roadside": "many"}, "bullet option 'roadside' must be a number in [0, 4], got 'many'"),
        ({"speed": "fast"}, "bullet option 'speed' must be a number in [1, 30], got 'fast'"),
        ({"dt": float("nan")}, "bullet option 'dt' must be a number in [0.02, 0.5], got nan"),
        ({"max_steer": True}, "bullet option 'max_steer' must be a number in [0.05, 1.047], got True"),
        ({"spawn_jitter": 3}, "bullet option 'spawn_jitter' must be a number in [0, 2], got 3"),
        ({"randomize_appearance": 0.5}, "bullet option 'randomize_appearance' must be an integer in [0, 1], got 0.5"),
        ({"imagesize": 64}, "unknown bullet option 'imagesize'; did you mean 'image_size'?"),
    ],
)
def test_bad_options_name_the_option_and_range(options, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        BulletDrivingEnv(**options)
    with pytest.raises(ValueError, match=re.escape(message)):
        make_env(routes=[straight_route()], max_steps=10, reward=RewardCoefficients(), **options)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"appearance": "sunny"}, "appearance must be a bullet.look.Appearance")],  # the shared ones: test_route_envs
)
def test_bad_arguments(kwargs, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        BulletDrivingEnv(**kwargs)


def test_close_and_reset_again():
    env = BulletDrivingEnv(routes=[straight_route()], image_size=16)
    first, _ = env.reset(seed=0)
    env.close()
    env.close()  # twice is harmless
    again, _ = env.reset(seed=0)  # a new pybullet client
    assert np.array_equal(first, again)

