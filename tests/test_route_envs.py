"""What every route-driving env must do, one test each, run over every registered env.

The episode semantics (reward, lane invasions, collisions, truncation, ``info``), the gymnasium and plugin
integration, and the checks of arguments and actions are :class:`RouteDrivingEnv`'s, so they hold for
every simulator built on it; each env's own file tests what its simulator adds (traffic, the picture,
scenery). An env not built on the base (``carla``, needing a server) is listed and skipped with the reason.
Semantics are checked on a straight 1 km route built here, with traffic and spawn jitter off.
"""

from __future__ import annotations

import importlib
import re

import gymnasium
import numpy as np
import pytest
from driving_helpers import run, straight_route
from gymnasium.utils.env_checker import check_env as gymnasium_check_env

from offenc_bench import RewardCoefficients
from offenc_bench.plugin_utils import STATE_KEYS
from offenc_bench.plugins import build_registry, get_registry
from offenc_bench.route_env.base import RouteDrivingEnv
from offenc_bench.route_env.common import RouteEnvMaker
from offenc_bench.testing import check_env

QUIET = {"traffic": 0.0, "spawn_jitter": 0.0}
INFO_KEYS = {"lane_invasion", "collision", "route_id", "route_completion", "distance_m", "speed",
             "collision_with", "outside_lanes_m", "driving_state"}


def _route_env_class(name: str) -> type[RouteDrivingEnv] | None:
    make = get_registry().get("env", name).make
    if isinstance(make, RouteEnvMaker) and issubclass(make.env_class, RouteDrivingEnv):
        return make.env_class
    return None


ENVS = [pytest.param(name, marks=() if _route_env_class(name) else pytest.mark.skip(
    reason=f"env {name!r} is not built on RouteDrivingEnv (carla: needs a server; see its own test file)"))
    for name in get_registry().names("env")]


@pytest.fixture(params=ENVS)
def env_name(request) -> str:
    return request.param


def make(name: str, **kwargs) -> RouteDrivingEnv:
    return _route_env_class(name)(**{"image_size": 16, **kwargs})


def no_steering(env: RouteDrivingEnv) -> np.ndarray:
    return np.zeros(1, np.float32)


# -- spaces, gymnasium, plugin -----------------------------------------------------------------------------


def test_the_list_covers_every_registered_env():
    assert [p.values[0] for p in ENVS] == get_registry().names("env")
    assert {"highway", "bullet"} <= {p.values[0] for p in ENVS if not p.marks}


def test_spaces_observation_and_info(env_name):
    env = make(env_name, image_size=32)
    assert env.action_space == gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)
    assert env.observation_space.shape == (32, 32, 3) and env.observation_space.dtype == np.uint8
    obs, info = env.reset(seed=0)
    assert obs.shape == (32, 32, 3) and obs.dtype == np.uint8 and obs in env.observation_space
    assert INFO_KEYS <= set(info) and info["route_id"] in {"31", "35", "46"}
    obs, reward, _, _, info = env.step(np.zeros(1, np.float32))
    assert obs in env.observation_space and isinstance(reward, float)
    assert isinstance(info["lane_invasion"], int) and info["collision"] in (0, 1)
    assert 0.0 <= info["route_completion"] <= 1.0 and info["distance_m"] > 0
    assert len(info["driving_state"]) == len(STATE_KEYS)
    state = env.driving_state()
    assert set(STATE_KEYS) <= set(state) and abs(state["lateral_offset"]) < env.layout.lane_width / 2
    env.close()


def test_gymnasium_and_our_env_checkers_pass(env_name):
    gymnasium_check_env(make(env_name, image_size=32), skip_render_check=True)
    module = importlib.import_module(_route_env_class(env_name).__module__)
    env = gymnasium.make(module.ENV_ID, image_size=32, render_mode="rgb_array")  # with a spec: render too
    gymnasium_check_env(env.unwrapped, skip_render_check=False)
    assert check_env(get_registry().get("env", env_name), {"image_size": 32}) == []


def test_gymnasium_make(env_name):
    module = importlib.import_module(_route_env_class(env_name).__module__)
    env = gymnasium.make(module.ENV_ID, image_size=16, max_steps=5, traffic=0.5)
    assert env.spec.id == module.ENV_ID
    env.reset(seed=3)
    for step in range(1, 6):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated:
            break
    assert terminated or (truncated and step == 5)


def test_registered_through_the_plugin_hook(env_name):
    module = importlib.import_module(_route_env_class(env_name).__module__)
    registry = build_registry([(module, env_name, "offenc-bench", "0.1.0")])
    env = registry.get("env", env_name).make(routes=[straight_route()], max_steps=3, reward=RewardCoefficients(),
                                             image_size=16, **QUIET)
    assert isinstance(env, _route_env_class(env_name)) and env.max_steps == 3
    env.reset(seed=0)
    # The installed entry point (pyproject) finds the same plugin.
    assert get_registry(refresh=True).get("env", env_name).make is module.make_env


# -- driving semantics on a straight road ------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1])
def test_straight_road_with_no_steering_is_clean_for_400_steps(env_name, seed):
    env = make(env_name, routes=[straight_route()], max_steps=400, **QUIET)
    env.reset(seed=seed)
    rewards, infos, terminated, truncated = run(env, no_steering, 500)
    assert len(rewards) == 400 and truncated and not terminated
    assert sum(rewards) == 0.0
    assert sum(i["lane_invasion"] for i in infos) == 0 and sum(i["collision"] for i in infos) == 0
    assert infos[-1]["distance_m"] == pytest.approx(8.0 * 0.1 * 400, rel=1e-3)
    assert infos[-1]["route_completion"] == pytest.approx(320.0 / 1000.0, rel=1e-2)
    assert infos[-1]["outside_lanes_m"] == 0.0 and infos[-1]["collision_with"] is None


@pytest.mark.parametrize("steer", [1.0, -1.0])
@pytest.mark.parametrize("coefficients", [RewardCoefficients(), RewardCoefficients(-0.5, -7.0)])
def test_hard_steer_invades_lanes_then_hits_the_barrier(env_name, steer, coefficients):
    env = make(env_name, routes=[straight_route()], reward=coefficients, **QUIET)
    env.reset(seed=4)
    rewards, infos, terminated, truncated = run(env, lambda e: np.array([steer], np.float32), 200)
    invasions = sum(i["lane_invasion"] for i in infos)
    assert terminated and not truncated
    assert [i["collision"] for i in infos] == [0] * (len(infos) - 1) + [1]
    # Rising edges: each marking or edge line is counted once however long the footprint overlaps it.
    assert 1 <= invasions <= len(env.layout.marking_offsets)
    assert sum(rewards) == pytest.approx(coefficients.lane_invasion * invasions + coefficients.collision)
    # The collision is the barrier: the footprint reached it, shoulder metres beyond the edge line.
    lo, hi = env.ego.footprint_d
    assert max(-lo, hi) >= env.layout.barrier_offset
    assert infos[-1]["collision_with"] == "layout" and infos[-1]["outside_lanes_m"] > 0
    assert all(i["collision_with"] is None for i in infos[:-1])


def test_a_lane_change_is_one_invasion(env_name):
    env = make(env_name, routes=[straight_route()], lanes=2, **QUIET)
    for seed in (0, 2):
        env.reset(seed=seed)
        target = env.layout.lane_offsets[1 - env.layout.lane_at(env.ego.d)]

        def change_lane(e: RouteDrivingEnv, target: float = target) -> np.ndarray:
            return np.array([np.clip(0.08 * (target - e.ego.d) - 0.8 * e.ego.heading, -1, 1)], np.float32)

        rewards, infos, terminated, _ = run(env, change_lane, 120)
        assert not terminated and sum(i["lane_invasion"] for i in infos) == 1
        assert sum(rewards) == -2.0 and env.ego.d == pytest.approx(target, abs=0.05)


def test_reaching_the_route_end_truncates(env_name):
    env = make(env_name, routes=[straight_route(80.0)], max_steps=400, **QUIET)
    env.reset(seed=0)
    spawn = env.ego.s
    rewards, infos, terminated, truncated = run(env, no_steering, 400)
    assert truncated and not terminated and len(rewards) < 100
    assert env.ego.s >= 80.0 - env.ego.LENGTH / 2
    assert infos[-1]["route_completion"] == pytest.approx((env.ego.s - spawn) / 80.0, abs=1e-6)


def test_same_seed_same_episode(env_name):
    episodes = []
    for _ in range(2):
        env = make(env_name, max_steps=30)
        frames = [env.reset(seed=7)[0]]
        infos = []
        for _ in range(30):
            frame, _, terminated, truncated, info = env.step(np.array([0.3], np.float32))
            frames.append(frame)
            infos.append({k: v for k, v in info.items() if k != "driving_state"})
            if terminated or truncated:
                break
        episodes.append((np.stack(frames), infos))
    assert np.array_equal(episodes[0][0], episodes[1][0]) and episodes[0][1] == episodes[1][1]


# -- arguments, options and actions --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"max_steps": 0}, "max_steps must be an integer >= 1"),
        ({"routes": []}, "routes must be a non-empty sequence"),
        ({"reward": (-2, -30)}, "reward must be a RewardCoefficients"),
        ({"route_ids": ["999"]}, "route ids ['999'] not in the file"),
        ({"render_mode": "human"}, "render_mode must be None or 'rgb_array'"),
    ],
)
def test_bad_arguments(env_name, kwargs, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        make(env_name, **kwargs)


def test_unknown_and_bad_options_name_the_env_and_the_option(env_name):
    with pytest.raises(ValueError, match=rf"^unknown {env_name} option 'imagesize'; did you mean 'image_size'\?"):
        make(env_name, imagesize=64)
    with pytest.raises(ValueError, match=rf"^{env_name} option 'image_size' must be an integer in \[16, "):
        make(env_name, image_size=8)
    with pytest.raises(ValueError, match=rf"^{env_name} option 'speed' must be a number in \[.*, got 'fast'$"):
        make(env_name, speed="fast")


def test_bad_actions_are_refused_and_step_needs_reset(env_name):
    env = make(env_name, routes=[straight_route()])
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros(1, np.float32))
    env.reset(seed=0)
    for action in ([np.nan], [0.1, 0.2]):
        with pytest.raises(ValueError, match="action must be one finite steering value"):
            env.step(action)


def test_module_docstring_documents_every_option_with_its_default(env_name):
    module = importlib.import_module(_route_env_class(env_name).__module__)
    table = {}
    for line in module.__doc__.splitlines():
        match = re.match(r"``(\w+)``\s+(\S+)\s", line)
        if match:
            try:
                table[match[1]] = float(match[2])
            except ValueError:  # a choice, e.g. a renderer's name
                table[match[1]] = match[2]
    assert table == {name: option.default if isinstance(option.default, str) else float(option.default)
                     for name, option in module.OPTIONS.items()}
