"""Full RL loop throughput against its two parts: the env alone and the frozen encoder alone.

Skipped by default (``--benchmark-skip`` in pyproject); run with::

    .venv/bin/python -m pytest tests/benchmarks/test_bench_rl_loop.py --benchmark-only -s

Setup: the quick-suite size, the real ``highway`` env at 64 px and the ``random`` encoder at width 16,
10 envs in-process, ``avg1d_s`` head, the paper's PPO (10 x 64 = 640 steps per iteration, 3 epochs x 5
minibatches). Rates are env steps per second (over all envs):

* env alone: the 10 envs stepped with random actions (auto-reset included);
* encoder alone: one batched call on 10 clips + ``head.reduce``, times 10 envs;
* loop: whole PPO iterations (rollout with frame stacking, encoder, actor and critic, then the update),
  setup excluded.

The three are timed interleaved, round by round, so machine noise hits them alike. The loop runs the env
and the encoder one after the other (the next frames need the actions the features give), so its ceiling
is the *sequential bound* ``1 / (1/env + 1/encoder)``; how close it gets measures the adapter's and
PPO's own overhead, which is what the assertion checks. The ratio to the slower part (goal 0.8x) is
recorded too: in this synchronous loop it cannot exceed the sequential bound's own ratio (~0.6-0.7x
when the env runs 2-3x faster than the encoder). Overlapping env stepping with encoding (a thread stepping
half of the envs while the other half is encoded) measured no gain on 2 cores, where the encoder already
uses both.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from offenc_bench_plugins.algorithms import ppo

from offenc_bench import Budget, RewardCoefficients
from offenc_bench.plugins import build_registry
from offenc_bench.rl.vecenv import EncodedVecEnv
from offenc_bench.suite.routes import load_routes, packaged_route_file

NUM_ENVS, WIDTH, IMAGE, HEAD = 10, 16, 64, "avg1d_s"
ROUTE_IDS = ("31", "35", "46")
ENV_STEPS_PER_ROUND = 64  # steps per env in the env-alone and encoder-alone rounds


@pytest.fixture(scope="module")
def parts():
    registry = build_registry()
    routes = load_routes(packaged_route_file())
    env_spec = registry.get("env", "highway")

    def make_env(i: int):
        return env_spec.make(
            routes=[routes[r] for r in ROUTE_IDS],
            max_steps=400,
            reward=RewardCoefficients(),
            image_size=IMAGE,
        )

    encoder = registry.get("encoder", "random").build(width=WIDTH)
    return make_env, encoder, registry.get("head", HEAD)


def env_alone(envs, rng: np.random.Generator, steps: int) -> float:
    start = time.perf_counter()
    for _ in range(steps):
        for env in envs:
            _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 1).astype(np.float32))
            if terminated or truncated:
                env.reset()
    return len(envs) * steps / (time.perf_counter() - start)


def encoder_alone(encoder, head, clips: torch.Tensor, calls: int) -> float:
    start = time.perf_counter()
    with torch.inference_mode():
        for _ in range(calls):
            head.reduce(encoder(clips))
    return clips.shape[0] * calls / (time.perf_counter() - start)


def loop_iteration(alg, vec: EncodedVecEnv) -> float:
    """One whole PPO iteration (640 env steps and an update)."""
    start_steps, start = vec.total_steps, time.perf_counter()
    ppo.learn(alg, vec, Budget(env_steps=vec.total_steps + 1))
    return (vec.total_steps - start_steps) / (time.perf_counter() - start)


def test_rl_loop_vs_env_and_encoder(benchmark, parts, tmp_path: Path):
    make_env, encoder, head = parts
    torch.manual_seed(0)
    opts = ppo.resolve_options({"tensorboard": False})
    vec = EncodedVecEnv([make_env(i) for i in range(NUM_ENVS)], encoder, head, seeds=range(NUM_ENVS))
    alg = ppo.build_algorithm(ppo.rsl_rl_config(opts, NUM_ENVS), vec, head, None, True, "cpu")
    envs = [make_env(i) for i in range(NUM_ENVS)]
    for i, env in enumerate(envs):
        env.reset(seed=100 + i)
    rng = np.random.default_rng(0)
    clips = torch.rand(NUM_ENVS, 3, 4, IMAGE, IMAGE, generator=torch.Generator().manual_seed(0))
    rates: dict[str, list[float]] = {"env": [], "encoder": [], "loop": []}

    def round_() -> None:
        rates["env"].append(env_alone(envs, rng, ENV_STEPS_PER_ROUND))
        rates["encoder"].append(encoder_alone(encoder.eval(), head, clips, ENV_STEPS_PER_ROUND))
        rates["loop"].append(loop_iteration(alg, vec))

    encoder_alone(encoder.eval(), head, clips, 3)  # warm up outside the recorded rounds
    env_alone(envs, rng, 3)
    benchmark.pedantic(round_, rounds=3)
    vec.close()

    env_rate, enc_rate, loop_rate = (statistics.median(rates[k]) for k in ("env", "encoder", "loop"))
    sequential = 1.0 / (1.0 / env_rate + 1.0 / enc_rate)
    slower = min(env_rate, enc_rate)
    benchmark.extra_info.update(
        threads=torch.get_num_threads(),
        env_steps_per_s=round(env_rate),
        encoder_steps_per_s=round(enc_rate),
        loop_steps_per_s=round(loop_rate),
        sequential_bound_steps_per_s=round(sequential),
        ratio_to_slower=round(loop_rate / slower, 2),
        ratio_to_sequential_bound=round(loop_rate / sequential, 2),
    )
    print(
        f"\nenv {env_rate:.0f}, encoder {enc_rate:.0f}, loop {loop_rate:.0f} steps/s; "
        f"loop/slower {loop_rate / slower:.2f}x (goal 0.8), "
        f"loop/sequential bound {loop_rate / sequential:.2f}x"
    )
    # Loose enough not to flake on a shared machine; a per-env encoder call or a copy of every frame in the
    # storage would fall far below it.
    assert loop_rate >= 0.7 * sequential, f"the loop reaches only {loop_rate / sequential:.2f}x its bound"


# -- old vs new pipeline at paper-cpu size ---------------------------------------------------------------------

#: suites/paper-cpu.yaml's RL loop: highway 48 px, steering lock 0.35, random width 8, avg2d_s, 10 envs.
PAPER_CPU = {"image_size": 48, "max_steer": 0.35, "width": 8, "head": "avg2d_s", "lr": 1e-3, "std": 0.3}


def paper_cpu_loop(pipeline: str, threads: int | None):
    """A fresh seeded PPO loop at paper-cpu size; ``threads=None`` keeps torch's default (today's code)."""
    registry = build_registry()
    routes = load_routes(packaged_route_file())
    env_spec = registry.get("env", "highway")
    envs = [env_spec.make(routes=[routes[r] for r in ROUTE_IDS], max_steps=400, reward=RewardCoefficients(),
                          image_size=PAPER_CPU["image_size"], max_steer=PAPER_CPU["max_steer"])
            for _ in range(NUM_ENVS)]
    torch.manual_seed(0)
    encoder = registry.get("encoder", "random").build(width=PAPER_CPU["width"])
    head = registry.get("head", PAPER_CPU["head"])
    opts = ppo.resolve_options({"tensorboard": False, "learning_rate": PAPER_CPU["lr"],
                                "init_noise_std": PAPER_CPU["std"]})
    kw = {"pipeline": "overlapped", "threads": threads} if pipeline == "overlapped" else {}
    vec = EncodedVecEnv(envs, encoder, head, seeds=range(NUM_ENVS), **kw)
    alg = ppo.build_algorithm(ppo.rsl_rl_config(opts, NUM_ENVS), vec, head, None, True, "cpu")
    return vec, alg


#: (label, pipeline, torch threads): today's code (torch's default threads), today's code on one thread
#: (separates the thread effect from the overlap), and the overlapped pipeline (one thread per process).
IMPLS = [("old", "sequential", None), ("old-1thread", "sequential", 1), ("new", "overlapped", 1)]


def test_rl_loop_old_vs_new_pipeline_paper_cpu(benchmark):
    """Whole PPO iterations (640 env steps + update) per implementation, interleaved round by round."""
    default_threads = torch.get_num_threads()
    rates: dict[str, list[float]] = {label: [] for label, *_ in IMPLS}
    loops = {}
    try:
        for label, pipeline, threads in IMPLS:
            torch.set_num_threads(threads or default_threads)
            loops[label] = paper_cpu_loop(pipeline, threads)

        def round_() -> None:
            for label, pipeline, threads in IMPLS:
                vec, alg = loops[label]
                torch.set_num_threads(threads or default_threads)  # this process's threads for this impl
                rates[label].append(loop_iteration(alg, vec))

        benchmark.pedantic(round_, rounds=2)
    finally:
        for vec, _ in loops.values():
            vec.close()
        torch.set_num_threads(default_threads)
    med = {label: statistics.median(r) for label, r in rates.items()}
    benchmark.extra_info.update({f"{label}_steps_per_s": round(v) for label, v in med.items()})
    benchmark.extra_info["speedup_new_vs_old"] = round(med["new"] / med["old"], 2)
    print("\n" + ", ".join(f"{label} {v:.0f}" for label, v in med.items()) + " env steps/s; "
          f"new/old {med['new'] / med['old']:.2f}x, new/old-1thread {med['new'] / med['old-1thread']:.2f}x")
    # The loops share torch's global generator round by round, so their episodes differ here;
    # tests/test_pipeline.py shows that old and new give the same episodes when each runs alone.
