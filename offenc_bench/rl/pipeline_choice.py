"""``pipeline: auto`` decided by measurement: the faster of ``sequential`` and ``overlapped`` on this machine.

Which strategy wins depends on the CPU, the env, the image size and the encoder (measured: overlapped 565
against sequential 517 env steps/s on one 2-core machine, 208 against 256 on another), so no fixed rule
can pick it. Before a run whose envs could overlap, :func:`choose_by_measurement` steps a throwaway set of
the run's envs with each strategy for a few steps (zero steering, no learning), keeps the faster, and
caches the answer per machine and setting in ``$OFFENC_BENCH_CACHE`` (default
``~/.cache/offenc-bench/pipelines.json``), so each setting is measured once per machine. Both strategies
give the same episodes for a seed (``tests/test_pipeline.py``), and the calibration restores the process's
random generators, so the choice changes the speed of a run, never its results.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch

from offenc_bench.content_key import content_key
from offenc_bench.contracts import HeadSpec
from offenc_bench.machine import cpu_model
from offenc_bench.results.atomic import atomic_open
from offenc_bench.rl.resume import global_rng_state, set_global_rng_state
from offenc_bench.rl.stepping import PIPELINES
from offenc_bench.rl.vecenv import EncodedVecEnv

#: Steps each strategy takes before the timed ones (forking, first renders) and the timed ones.
WARMUP_STEPS, TIMED_STEPS = 5, 20
CACHE_ENV_VAR = "OFFENC_BENCH_CACHE"


def cache_file() -> Path:
    """Where measured choices are kept: ``$OFFENC_BENCH_CACHE/pipelines.json``, else the user's cache."""
    root = os.environ.get(CACHE_ENV_VAR)
    if not root:
        root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "offenc-bench"
    return Path(root) / "pipelines.json"


def machine() -> dict[str, Any]:
    """What the speed of the strategies depends on, besides the run: CPU model, cores, torch threads."""
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "threads": torch.get_num_threads(), "torch": torch.__version__}


def setting_key(setting: Mapping[str, Any]) -> str:
    """The cache key of a run's setting (env, image size, encoder, head, number of envs) on this machine."""
    return content_key({"machine": machine(), **setting}, 16)


def measure(make_envs: Callable[[], Sequence[gym.Env]], encoder: torch.nn.Module, head: HeadSpec, pipeline: str,
            observation: str = "frames") -> float:
    """Env steps per second of ``pipeline`` on fresh envs, zero steering, after a warm-up."""
    envs = list(make_envs())
    vec = EncodedVecEnv(envs, encoder, head, seeds=list(range(len(envs))), pipeline=pipeline, observation=observation)
    try:
        zeros = torch.zeros(vec.num_envs, vec.num_actions)
        for _ in range(WARMUP_STEPS):
            vec.step(zeros)
        start = time.perf_counter()
        for _ in range(TIMED_STEPS):
            vec.step(zeros)
        return TIMED_STEPS * vec.num_envs / (time.perf_counter() - start)
    finally:
        vec.close()


def choose_by_measurement(make_envs: Callable[[], Sequence[gym.Env]], encoder: torch.nn.Module, head: HeadSpec,
                          setting: Mapping[str, Any], observation: str = "frames",
                          cache: Path | None = None) -> tuple[str, dict[str, float], bool]:
    """``(the faster pipeline, env steps/s of each, whether it came from the cache)`` for this setting."""
    cache = cache or cache_file()
    key = setting_key(setting)
    try:
        known = json.loads(cache.read_text())
    except (OSError, ValueError):
        known = {}
    if isinstance(known.get(key), dict) and known[key].get("choice") in PIPELINES:
        return known[key]["choice"], dict(known[key].get("rates", {})), True
    saved = global_rng_state()  # env constructors and resets may draw from the global generators
    try:
        rates = {pipeline: measure(make_envs, encoder, head, pipeline, observation) for pipeline in PIPELINES}
    finally:
        set_global_rng_state(saved)
    choice = max(PIPELINES, key=lambda p: rates[p])  # ties go to sequential, listed first
    known[key] = {"choice": choice, "rates": {p: round(r, 1) for p, r in rates.items()},
                  "setting": json.loads(json.dumps(setting, default=str)), "machine": machine()}
    try:
        with atomic_open(cache) as handle:
            handle.write(json.dumps(known, indent=1, sort_keys=True))
    except OSError:  # a read-only home: measured again next time, nothing else changes
        pass
    return choice, rates, False
