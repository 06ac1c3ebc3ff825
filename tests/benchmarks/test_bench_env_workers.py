"""``env_workers``: env steps/s of the adapter with its envs stepped in 0 (this process), 1, 2 and 4 forked
subprocesses, on the first-person ``bullet`` env at 64 and 128 px.

Skipped by default (``--benchmark-skip`` in pyproject); run with::

    .venv/bin/python -m pytest tests/benchmarks/test_bench_env_workers.py --benchmark-only -s

Setup: 8 envs, the frozen ``random`` encoder at width 8 encoding all 8 clips in one call, random steering,
auto-reset included; 48 adapter steps (384 env steps) per setting after one warm-up step, each setting on
fresh envs. Each process runs torch on one thread. On a machine with fewer cores than workers + 1 the
workers only add overhead; the gain is for many-core nodes (the paper suite's).
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from offenc_bench import RewardCoefficients
from offenc_bench.plugins import build_registry
from offenc_bench.rl.vecenv import EncodedVecEnv
from offenc_bench.suite.routes import load_routes, packaged_route_file

NUM_ENVS, STEPS = 8, 48


def loop_rate(image_size: int, workers: int) -> float:
    registry = build_registry()
    routes = load_routes(packaged_route_file())
    env_spec = registry.get("env", "bullet")
    envs = [env_spec.make(routes=[routes["31"], routes["35"]], max_steps=400, reward=RewardCoefficients(),
                          image_size=image_size) for _ in range(NUM_ENVS)]
    torch.manual_seed(0)
    encoder = registry.get("encoder", "random").build(width=8)
    vec = EncodedVecEnv(envs, encoder, registry.get("head", "avg2d_s"), seeds=list(range(NUM_ENVS)),
                        env_workers=workers)
    rng = np.random.default_rng(0)
    try:
        with torch.inference_mode():
            vec.step(torch.zeros(NUM_ENVS, 1))
            start = time.perf_counter()
            for _ in range(STEPS):
                vec.step(torch.from_numpy(rng.uniform(-0.3, 0.3, (NUM_ENVS, 1)).astype(np.float32)))
            return STEPS * NUM_ENVS / (time.perf_counter() - start)
    finally:
        vec.close()


@pytest.mark.parametrize("image_size", [64, 128])
def test_env_workers_steps_per_second(benchmark, image_size):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rates = {w: loop_rate(image_size, w) for w in (0, 1, 2, 4)}
    finally:
        torch.set_num_threads(threads)
    benchmark.extra_info.update({f"workers_{w}": round(r, 1) for w, r in rates.items()})
    benchmark.pedantic(lambda: None, rounds=1)
    print(f"\nbullet {image_size} px, {NUM_ENVS} envs, env steps/s by env_workers: "
          + ", ".join(f"{w}: {r:.0f}" for w, r in rates.items()))
    assert all(r > 0 for r in rates.values())
