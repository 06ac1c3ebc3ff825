"""Data throughput: rendering the corpus (frames/s) and loading pairs from it (pairs/s), 64 and 128 px.

Skipped by default (``--benchmark-skip`` in pyproject); run with::

    .venv/bin/python -m pytest tests/benchmarks/test_bench_data.py --benchmark-only -s

The corpus is rendered once (two minutes of ``make-videos`` footage at 128 px, 10 fps), then each case
draws batches of 32 ``"pair"`` samples (two 4-frame clips, stride 2, the default SSL augmentation, as
MoCo and BYOL train) from a warm loader: workers started and one batch taken before the clock runs. A
pair is two clips through the encoder, so the loader keeps up with training when pairs/s x 2 exceeds
the training clips/s (measured before on the 2-core CPU: width 16 at 64 px trains ~132 clips/s, width 32 ~42).
Numbers land in ``extra_info`` and are printed.
"""

from __future__ import annotations

import time

import pytest

from offenc_bench.data import make_loader, open_source
from offenc_bench.data.corpus import make_videos

BATCH = 32
BATCHES = 6  # per timed round


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench-corpus")
    make_videos(root, hours=2 / 60, image_size=128, fps=10, seed=0, video_seconds=30, progress=False)
    return open_source(root)


def test_render_corpus(benchmark, tmp_path):
    """make-videos at 128 px: simulate, render with labels, encode H.264, save labels."""
    counter = iter(range(100))

    def render() -> float:
        summary = make_videos(
            tmp_path / f"c{next(counter)}", hours=30 / 3600, image_size=128, seed=1, progress=False
        )
        return summary.frames_per_second

    fps = benchmark.pedantic(render, rounds=3, iterations=1)
    benchmark.extra_info["frames_per_s"] = round(fps, 1)
    print(f"\nmake-videos 128 px: {fps:.0f} frames/s")


@pytest.mark.parametrize("workers", [0, 2])
@pytest.mark.parametrize("size", [64, 128])
def test_load_pairs(benchmark, corpus, size, workers):
    loader = make_loader(corpus, "pair", image_size=size, batch_size=BATCH, num_workers=workers, seed=0)
    batches = iter(loader)
    next(batches)  # workers up, containers open

    def draw() -> None:
        for _ in range(BATCHES):
            batch = next(batches)
            assert batch["clips"].shape == (BATCH, 3, 4, size, size)

    start = time.perf_counter()
    benchmark.pedantic(draw, rounds=4, iterations=1)
    stats = getattr(benchmark, "stats", None)
    seconds = stats.stats.median if stats is not None else (time.perf_counter() - start) / 4
    pairs_per_s = BATCH * BATCHES / seconds
    benchmark.extra_info.update(pairs_per_s=round(pairs_per_s, 1), clips_per_s=round(2 * pairs_per_s, 1))
    print(f"\npairs {size} px, {workers} workers: {pairs_per_s:.0f} pairs/s ({2 * pairs_per_s:.0f} clips/s)")
