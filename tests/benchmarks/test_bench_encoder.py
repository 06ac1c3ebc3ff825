"""Frozen encoder throughput: one call over 10 envs (B=10) against 10 single calls (B=1).

Skipped by default (``--benchmark-skip`` in pyproject); run with::

    .venv/bin/python -m pytest tests/benchmarks/test_bench_encoder.py --benchmark-only

The encoder is the CPU size the quick suites use (width 16, 64 px, T=4), frozen as the harness runs it
(eval mode, ``torch.inference_mode()``), at torch's default thread count (recorded in ``extra_info``).
``test_batching_speedup`` times both ways interleaved in one process, so machine noise hits both alike,
and records clips/s and the ratio; batching 10 envs was measured to be worth about 3-4x (README, Benchmarks).
"""

from __future__ import annotations

import statistics
import time

import pytest
import torch
from offenc_bench_plugins.encoders.random import build

NUM_ENVS = 10
WIDTH, IMAGE = 16, 64


@pytest.fixture(scope="module")
def encoder() -> torch.nn.Module:
    return build(width=WIDTH).eval()


@pytest.fixture(scope="module")
def clips() -> torch.Tensor:
    return torch.rand(NUM_ENVS, 3, 4, IMAGE, IMAGE, generator=torch.Generator().manual_seed(0))


def batched(encoder: torch.nn.Module, clips: torch.Tensor) -> None:
    with torch.inference_mode():
        encoder(clips)


def single_calls(encoder: torch.nn.Module, clips: torch.Tensor) -> None:
    with torch.inference_mode():
        for i in range(clips.shape[0]):
            encoder(clips[i : i + 1])


def _record(benchmark, clips_per_call: int) -> None:
    benchmark.extra_info["threads"] = torch.get_num_threads()
    stats = getattr(benchmark, "stats", None)
    if stats is not None:  # absent under --benchmark-disable
        benchmark.extra_info["clips_per_s"] = round(clips_per_call / stats.stats.median, 1)


def test_frozen_encoder_batched(benchmark, encoder, clips):
    benchmark(batched, encoder, clips)
    _record(benchmark, NUM_ENVS)


def test_frozen_encoder_single_calls(benchmark, encoder, clips):
    benchmark(single_calls, encoder, clips)
    _record(benchmark, NUM_ENVS)


def test_batching_speedup(benchmark, encoder, clips):
    times: dict[str, list[float]] = {"batched": [], "single": []}

    def pair() -> None:
        for name, fn in (("batched", batched), ("single", single_calls)):
            start = time.perf_counter()
            fn(encoder, clips)
            times[name].append(time.perf_counter() - start)

    for fn in (batched, single_calls):  # warm up outside the recorded rounds
        fn(encoder, clips)
    benchmark.pedantic(pair, rounds=15)
    b, s = statistics.median(times["batched"]), statistics.median(times["single"])
    ratio = s / b
    benchmark.extra_info.update(
        threads=torch.get_num_threads(),
        batched_clips_per_s=round(NUM_ENVS / b, 1),
        single_clips_per_s=round(NUM_ENVS / s, 1),
        ratio=round(ratio, 2),
    )
    print(f"\nbatched {NUM_ENVS / b:.0f} clips/s, single {NUM_ENVS / s:.0f} clips/s, ratio {ratio:.2f}x")
    # A loose floor that catches a regression (say, a per-sample loop) without flaking on a busy machine.
    assert ratio >= 3.0, f"batching 10 envs is only {ratio:.2f}x faster than 10 single calls"
