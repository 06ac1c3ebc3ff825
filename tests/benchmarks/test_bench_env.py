"""Env throughput: the ``highway`` env against highway-env's own ``rgb_array`` rendering at the same size.

Skipped by default (``--benchmark-skip`` in pyproject); run with::

    .venv/bin/python -m pytest tests/benchmarks/test_bench_env.py --benchmark-only

Every env does the same work per step: 0.1 s of simulation with traffic, then one RGB frame of the image
size, with action 0 and a reset whenever an episode ends. Ours runs its defaults (routes 31, 35, 46, one
traffic car per 100 m of lane: about 15 cars around the ego). The baselines are highway-env 1.12.1's
``highway-v0`` (3 lanes, 15 cars) and ``racetrack-v0`` (its default traffic), both set to one 10 Hz
simulation step per env step, continuous steering, the cheap ``Kinematics`` observation, a screen of the
image size, and ``render()`` after each step. ``test_speed_ratio`` times ours and each baseline
interleaved in one process, so machine noise hits all alike, and asserts the goal: at least 1.5x the
faster baseline.
"""

from __future__ import annotations

import os
import statistics
import time

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")  # pygame's "dummy" driver renders black

import gymnasium  # noqa: E402
import highway_env  # noqa: E402, F401  (registers highway-v0, racetrack-v0)
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from offenc_bench_plugins.envs.highway import HighwayDrivingEnv  # noqa: E402

SIZES = (64, 128)
STEPS = 100  # env steps per timed round
GOAL = 1.5
BASELINES = {
    "highway-v0": {"lanes_count": 3, "vehicles_count": 15},
    "racetrack-v0": {},
}


class HighwayEnvRgb:
    """A highway-env env stepped like ours: ``step`` then ``render()`` for the RGB frame."""

    def __init__(self, env_id: str, size: int) -> None:
        config = {
            "screen_width": size,
            "screen_height": size,
            "simulation_frequency": 10,
            "policy_frequency": 10,
            "observation": {"type": "Kinematics"},
            "action": {"type": "ContinuousAction", "longitudinal": False, "lateral": True},
            **BASELINES[env_id],
        }
        self.env = gymnasium.make(env_id, render_mode="rgb_array", config=config)
        self.env.reset(seed=0)
        self.frame = self.env.render()
        assert self.frame.shape == (size, size, 3)

    def step(self, action: np.ndarray) -> tuple[bool, bool]:
        _, _, terminated, truncated, _ = self.env.step(action)
        self.frame = self.env.render()
        return terminated, truncated

    def reset(self) -> None:
        self.env.reset()
        self.frame = self.env.render()


class Ours:
    """The ``highway`` env with its defaults; the observation is the frame."""

    def __init__(self, size: int) -> None:
        self.env = HighwayDrivingEnv(image_size=size)
        self.frame, _ = self.env.reset(seed=0)

    def step(self, action: np.ndarray) -> tuple[bool, bool]:
        self.frame, _, terminated, truncated, _ = self.env.step(action)
        return terminated, truncated

    def reset(self) -> None:
        self.frame, _ = self.env.reset()


def run_steps(env: Ours | HighwayEnvRgb, steps: int = STEPS) -> None:
    action = np.zeros(1, np.float32)
    for _ in range(steps):
        terminated, truncated = env.step(action)
        if terminated or truncated:
            env.reset()


def _record(benchmark) -> None:
    stats = getattr(benchmark, "stats", None)
    if stats is not None:  # absent under --benchmark-disable
        benchmark.extra_info["steps_per_s"] = round(STEPS / stats.stats.median, 1)


@pytest.mark.parametrize("size", SIZES)
def test_ours_steps(benchmark, size):
    env = Ours(size)
    run_steps(env, 20)  # warm up
    benchmark.pedantic(run_steps, args=(env,), rounds=5)
    _record(benchmark)


@pytest.mark.parametrize("env_id", list(BASELINES))
@pytest.mark.parametrize("size", SIZES)
def test_highway_env_rgb_steps(benchmark, size, env_id):
    env = HighwayEnvRgb(env_id, size)
    run_steps(env, 5)
    benchmark.pedantic(run_steps, args=(env,), rounds=3)
    _record(benchmark)


@pytest.mark.parametrize("size", SIZES)
def test_speed_ratio(benchmark, size):
    envs = {"ours": Ours(size), **{env_id: HighwayEnvRgb(env_id, size) for env_id in BASELINES}}
    times: dict[str, list[float]] = {name: [] for name in envs}

    def rounds() -> None:
        for name, env in envs.items():
            start = time.perf_counter()
            run_steps(env)
            times[name].append(time.perf_counter() - start)

    for env in envs.values():  # warm up outside the recorded rounds
        run_steps(env, 10)
    benchmark.pedantic(rounds, rounds=3)
    steps_per_s = {name: STEPS / statistics.median(t) for name, t in times.items()}
    ratios = {name: steps_per_s["ours"] / sps for name, sps in steps_per_s.items() if name != "ours"}
    benchmark.extra_info.update(
        size=size,
        **{f"{name}_steps_per_s": round(sps, 1) for name, sps in steps_per_s.items()},
        **{f"ratio_vs_{name}": round(r, 2) for name, r in ratios.items()},
    )
    print(
        f"\n{size} px: ours {steps_per_s['ours']:.0f} steps/s; "
        + "; ".join(f"{name} {steps_per_s[name]:.0f} steps/s (ratio {r:.1f}x)" for name, r in ratios.items())
    )
    worst = min(ratios, key=ratios.get)
    assert ratios[worst] >= GOAL, f"only {ratios[worst]:.2f}x faster than {worst} at {size} px (goal {GOAL}x)"
