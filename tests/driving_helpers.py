"""What the env tests share: a straight test route, and a loop that drives a policy through an episode."""

from __future__ import annotations

from typing import Any

import numpy as np

from offenc_bench.suite.routes import Route


def straight_route(length: float = 1000.0) -> Route:
    """A straight road along +x: two waypoints ``length`` metres apart with the same yaw."""
    return Route("straight", "test", np.array([[0.0, 0.0, 0.0], [length, 0.0, 0.0]]), "test")


def run(env: Any, policy, steps: int) -> tuple[list[float], list[dict], bool, bool]:
    """Step ``policy(env)`` until the episode ends or ``steps`` pass: (rewards, infos, terminated, truncated)."""
    rewards, infos = [], []
    terminated = truncated = False
    for _ in range(steps):
        _, reward, terminated, truncated, info = env.step(policy(env))
        rewards.append(reward)
        infos.append(info)
        if terminated or truncated:
            break
    return rewards, infos, terminated, truncated


#: A tiny valid suite (highway at 32 px, a width-8 `random` encoder, one seed, one episode): tests put
#: their encoder entry in place of ENCODER.
TINY_SUITE = """\
suite: SUITE
routes: {file: routes_training.xml, ids: ["31"]}
env: {name: highway, options: {image_size: 32}}
episode: {max_steps: 10}
encoders: [ENCODER]
heads: [avg1d_s]
algorithm: {name: ppo, options: {num_steps_per_env: 8}}
seeds: [0]
num_envs: 2
budget: {episodes: 1}
evaluation: {max_steps: 20}
"""
