"""Env throughput of the ``bullet`` env at 64 and 128 px: one env in this process, and a vector env of two
worker processes; the ``highway`` env is timed beside it, interleaved, so machine noise hits both alike.

Skipped by default (``--benchmark-skip`` in pyproject); run with::

    .venv/bin/python -m pytest tests/benchmarks/test_bench_bullet.py --benchmark-only -s

Every env does the same work per step: 0.1 s of simulation with its default traffic (one car per 100 m
of lane on routes 31, 35, 46), then one RGB frame of the image size, with action 0 and a reset whenever
an episode ends. The issue's goal is at least :data:`GOAL` steps/s at 128 px in one process;
``test_goal_at_128_px`` checks it (on a machine that other work does not share: the numbers drop
roughly in proportion to the load).
"""

from __future__ import annotations

import statistics
import time

import gymnasium
import numpy as np
import pytest
from offenc_bench_plugins.envs.bullet import BulletDrivingEnv
from offenc_bench_plugins.envs.highway import HighwayDrivingEnv

SIZES = (64, 128)
STEPS = 100  # env steps per timed round
GOAL = 200.0  # steps/s at 128 px, one process


def run_steps(env: gymnasium.Env, steps: int = STEPS) -> None:
    action = np.zeros(1, np.float32)
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()


def _record(benchmark, steps: int = STEPS) -> None:
    stats = getattr(benchmark, "stats", None)
    if stats is not None:  # absent under --benchmark-disable
        benchmark.extra_info["steps_per_s"] = round(steps / stats.stats.median, 1)


@pytest.mark.parametrize("size", SIZES)
def test_bullet_steps(benchmark, size):
    env = BulletDrivingEnv(image_size=size)
    env.reset(seed=0)
    run_steps(env, 30)  # warm up: the first chunks of the scene are built
    benchmark.pedantic(run_steps, args=(env,), rounds=5)
    _record(benchmark)
    env.close()


def _make(size: int):
    def make() -> gymnasium.Env:
        return BulletDrivingEnv(image_size=size)

    return make


@pytest.mark.parametrize("size", SIZES)
def test_bullet_vector_env_two_workers(benchmark, size):
    """gymnasium's AsyncVectorEnv, two worker processes (the two cores); steps/s counts env steps."""
    envs = gymnasium.vector.AsyncVectorEnv([_make(size), _make(size)])
    envs.reset(seed=0)
    actions = np.zeros((2, 1), np.float32)

    def rounds() -> None:
        for _ in range(STEPS // 2):
            envs.step(actions)  # autoreset: finished episodes restart inside the workers

    for _ in range(15):
        envs.step(actions)
    benchmark.pedantic(rounds, rounds=5)
    _record(benchmark)
    envs.close()


@pytest.mark.parametrize("size", SIZES)
def test_bullet_beside_highway(benchmark, size):
    envs = {"bullet": BulletDrivingEnv(image_size=size), "highway": HighwayDrivingEnv(image_size=size)}
    times: dict[str, list[float]] = {name: [] for name in envs}
    for env in envs.values():
        env.reset(seed=0)
        run_steps(env, 20)

    def rounds() -> None:
        for name, env in envs.items():
            start = time.perf_counter()
            run_steps(env)
            times[name].append(time.perf_counter() - start)

    benchmark.pedantic(rounds, rounds=5)
    steps_per_s = {name: STEPS / statistics.median(t) for name, t in times.items()}
    benchmark.extra_info.update(
        size=size, **{f"{n}_steps_per_s": round(v, 1) for n, v in steps_per_s.items()}
    )
    print(f"\n{size} px: " + "; ".join(f"{n} {v:.0f} steps/s" for n, v in steps_per_s.items()))
    envs["bullet"].close()


def test_goal_at_128_px(benchmark):
    env = BulletDrivingEnv(image_size=128)
    env.reset(seed=0)
    run_steps(env, 30)
    benchmark.pedantic(run_steps, args=(env,), rounds=7)
    steps_per_s = STEPS / benchmark.stats.stats.median
    benchmark.extra_info["steps_per_s"] = round(steps_per_s, 1)
    env.close()
    assert steps_per_s >= GOAL, f"{steps_per_s:.0f} steps/s at 128 px (goal {GOAL:.0f})"
