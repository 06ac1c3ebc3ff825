"""Frozen inference: onnxruntime vs torch on the same encoder at batch 10 (one batched env step).

Skipped by default; run with ``.venv/bin/python -m pytest tests/benchmarks/test_bench_onnx.py --benchmark-only -s``.
The faster backend is the default of the frozen path (torch on CPU: measured on the 2-core machine at 0.4-0.9x for
onnxruntime); this benchmark is what that choice rests on, so rerun it on new hardware.
"""

from __future__ import annotations

import time

import pytest
import torch

from offenc_bench.plugins import get_registry
from offenc_bench.pretrain.onnx_io import export_encoder, load_onnx_encoder

SIZES = [(16, 64), (64, 128)]  # (width, px): the CPU suite size and the paper's backbone width


def _rate(encoder, clips, calls: int) -> float:
    with torch.inference_mode():
        encoder(clips)
        start = time.perf_counter()
        for _ in range(calls):
            encoder(clips)
    return clips.shape[0] * calls / (time.perf_counter() - start)


@pytest.mark.parametrize(("width", "px"), SIZES)
def test_onnxruntime_vs_torch_batch_10(benchmark, tmp_path, width, px):
    torch_encoder = get_registry().get("encoder", "random").build(width=width).eval()
    ort_encoder = load_onnx_encoder(export_encoder(torch_encoder, tmp_path / "e.onnx", image_size=px))
    clips = torch.rand(10, 3, 4, px, px)
    calls = 20 if width <= 16 else 3
    rates = {"torch": [], "onnxruntime": []}

    def round_() -> None:  # interleaved so machine noise hits both alike
        rates["torch"].append(_rate(torch_encoder, clips, calls))
        rates["onnxruntime"].append(_rate(ort_encoder, clips, calls))

    benchmark.pedantic(round_, rounds=3)
    t, o = (sorted(rates[k])[1] for k in ("torch", "onnxruntime"))
    benchmark.extra_info.update(torch_clips_per_s=round(t, 1), onnxruntime_clips_per_s=round(o, 1),
                                ratio=round(o / t, 2))
    print(f"\nwidth {width}, {px} px, batch 10: torch {t:.0f} clips/s, onnxruntime {o:.0f} clips/s "
          f"(onnxruntime/torch {o / t:.2f}x)")
    assert o > 0 and t > 0
