"""Pretraining throughput of the shared loop: clips/s per scheme at the CPU test size and the paper size.

Skipped by default (``--benchmark-skip`` in pyproject); run with::

    .venv/bin/python -m pytest tests/benchmarks/test_bench_pretrain.py --benchmark-only -s

Each case runs :func:`offenc_bench.pretrain.loop.pretrain` itself (the real loop: autocast where the device has
it, optimizer, EMA, queue, curves) on in-memory synthetic batches (blob videos for clips and pairs, moving
squares for DPC's sequences, rendered scenes with masks and boxes for YOLOPv2), so data loading is not
measured here (see ``test_bench_data.py`` for the loader). Clips/s counts every ``(3, T, H, W)`` clip a
step consumes: a pair sample is two clips, a DPC sequence ``blocks`` clips. The first steps (allocator and kernel warm-up) are left out of the rate, which is
read from the loop's own per-step clock in ``losses.csv``.

Sizes: ``cpu`` is the tests' width 8 at 32 px, batch 8; ``paper`` is width 64 (torchvision r3d_18) at
128 px, batch 8, a few steps only (a GPU-sized run: on 2 CPU cores each step takes seconds).
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import pytest
import torch

from offenc_bench.plugins import get_registry
from offenc_bench.pretrain.loop import pretrain

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from synthetic_video import blob_batches  # noqa: E402
from test_dpc import moving_squares  # noqa: E402
from test_yolopv2 import labelled_batch  # noqa: E402

SIZES = {
    "cpu": {"encoder": {"width": 8}, "image_size": 32, "batch_size": 8, "steps": 30, "warm": 5},
    "paper": {"encoder": {"width": 64}, "image_size": 128, "batch_size": 8, "steps": 4, "warm": 1},
}
SCHEMES = ("moco", "byol", "vae", "dpc", "yolopv2")

#: DPC's sequence length (its default ``blocks``).
DPC_BLOCKS = 8


def batches(sampling: str, s: dict, start: int):
    """Endless synthetic batches in the scheme's sampling format."""
    if sampling in ("clip", "pair"):
        yield from blob_batches(sampling, s["batch_size"], s["image_size"], 0, start)
        return
    generator = torch.Generator().manual_seed(start)
    while True:
        if sampling == "sequence":
            yield {"blocks": moving_squares(generator, s["batch_size"], DPC_BLOCKS, s["image_size"])}
        else:
            yield labelled_batch(generator, s["batch_size"], s["image_size"])


def measure(name: str, size: str, out: Path) -> dict[str, float]:
    """Run the loop and return clips/s after warm-up, plus the device and steps timed."""
    spec = get_registry().get("encoder", name)
    s = SIZES[size]
    sampling = spec.pretrain.sampling
    device = "cuda" if torch.cuda.is_available() else "cpu"
    config = {"steps": s["steps"], "batch_size": s["batch_size"], "image_size": s["image_size"],
              "checkpoint_every": 10**6, "device": device}
    scheme = {"queue_size": 256} if name == "moco" else {}
    pretrain(spec, s["encoder"], scheme, config, lambda start: batches(sampling, s, start), out, resume=False,
             progress=False)
    rows = list(csv.DictReader(out.with_name(out.stem + ".losses.csv").open()))
    times = [float(r["time_s"]) for r in rows]
    timed = len(times) - s["warm"]
    clips_per_step = s["batch_size"] * {"pair": 2, "sequence": DPC_BLOCKS}.get(sampling, 1)
    return {"clips_per_s": clips_per_step * timed / (times[-1] - times[s["warm"] - 1]), "steps_timed": timed,
            "device": device, "threads": torch.get_num_threads()}


@pytest.mark.parametrize("size", list(SIZES))
@pytest.mark.parametrize("name", SCHEMES)
def test_pretrain_throughput(benchmark, tmp_path, name, size):
    found: dict[str, float] = {}

    def once() -> None:
        found.update(measure(name, size, tmp_path / f"{name}.pt"))

    benchmark.pedantic(once, rounds=1, iterations=1)
    benchmark.extra_info.update({k: (round(v, 2) if isinstance(v, float) else v) for k, v in found.items()})
    print(f"\n{name} {size}: {found['clips_per_s']:.1f} clips/s on {found['device']} ({found['threads']} threads)")
    assert found["clips_per_s"] > 0
