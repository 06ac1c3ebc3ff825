"""Rates measured on the machine at hand, for ``plan``: the encoder's FLOP rate on a device, and the
CPU's cost of encoding and decoding the corpus's video.

``smoke`` measures them on the machine it checks (``--out DIR`` keeps them as ``DIR/calibration.json``),
so ``plan SUITE --calibration DIR/calibration.json`` predicts a GPU node's times from that node's own
numbers instead of assumed ones. ``plan`` without a file times the video codec here (a second or two) and
assumes the GPU's rate (:data:`offenc_bench.run.tools.plan.GPU_TFLOPS`), and says which numbers are which.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from offenc_bench.contracts import CLIP_FRAMES

#: The paper's clip: 4 RGB frames of 128 px through a width-64 3D-ResNet18 (about 28 GFLOP).
PAPER_IMAGE_SIZE = 128
PAPER_WIDTH = 64
#: Frames in the synthetic video the codec is timed on (10 s at 10 fps).
CODEC_FRAMES = 100
#: The file smoke writes into its ``--out``.
CALIBRATION_FILE = "calibration.json"
#: Format of calibration.json.
CALIBRATION_FORMAT = "offenc-bench-calibration-1"


@dataclasses.dataclass(frozen=True)
class Calibration:
    """What was measured, where: the encoder's rate on ``device`` and the video codec's cost on one core."""

    device: str  #: as smoke shows it: ``cpu`` or ``cuda:0 (NVIDIA H100 ...)``
    encoder_tflops: float  #: a paper-size encoder's forward pass, batched, on ``device``
    encoder_batch: int
    image_size: int
    encode_ms_per_frame: float  #: H.264 encoding (make-videos), one core
    decode_ms_per_clip: float  #: decoding one clip of CLIP_FRAMES frames at a random start (the loader's work)
    host: str
    when: str

    @property
    def on_gpu(self) -> bool:
        return self.device.startswith("cuda")

    def write(self, path: Path) -> None:
        from offenc_bench.results.atomic import write_bytes_atomic

        write_bytes_atomic(path, json.dumps({"format": CALIBRATION_FORMAT, **dataclasses.asdict(self)}, indent=2).encode() + b"\n")


class CalibrationError(ValueError):
    """A calibration file that is not one."""


def read_calibration(path: Path) -> Calibration:
    """Load ``calibration.json`` (what ``smoke --out DIR`` wrote)."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise CalibrationError(f"{path}: cannot read it ({err}); write one with `offenc-bench smoke --out DIR` "
                               "on the machine to plan for") from None
    fields = {f.name for f in dataclasses.fields(Calibration)}
    if not isinstance(data, dict) or data.get("format") != CALIBRATION_FORMAT or not fields <= set(data):
        raise CalibrationError(f"{path}: not an offenc-bench calibration (format {CALIBRATION_FORMAT!r} with "
                               f"{', '.join(sorted(fields))}); write one with `offenc-bench smoke --out DIR`")
    return Calibration(**{name: data[name] for name in fields})


def flops_of(module: torch.nn.Module, inputs: torch.Tensor) -> float:
    """FLOPs of one forward pass (torch's counter: 2 per multiply-add of convolutions and matmuls)."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter, torch.inference_mode():
        module(inputs)
    return float(counter.get_total_flops())


def encoder_tflops(device: str, image_size: int = PAPER_IMAGE_SIZE, width: int = PAPER_WIDTH,
                   batch: int | None = None) -> tuple[float, int]:
    """TFLOP/s of a ``random`` encoder's batched forward pass on ``device`` (and the batch): a GPU runs
    a batch of 32 clips, the CPU one clip (a paper-size forward takes about a second there)."""
    from offenc_bench.plugins import get_registry

    target = torch.device(device)
    batch = batch or (32 if target.type == "cuda" else 1)
    encoder = get_registry().get("encoder", "random").build(width=width).eval()
    clips = torch.rand(batch, 3, CLIP_FRAMES, image_size, image_size)
    flop = flops_of(encoder, clips[:1]) * batch
    encoder, clips = encoder.to(target), clips.to(target)
    repeats = 5 if target.type == "cuda" else 1

    def sync() -> None:
        if target.type == "cuda":
            torch.cuda.synchronize(target)

    with torch.inference_mode():
        encoder(clips)  # warm-up: kernels chosen, memory allocated
        sync()
        start = time.perf_counter()
        for _ in range(repeats):
            encoder(clips)
        sync()
    seconds = (time.perf_counter() - start) / repeats
    return flop / seconds / 1e12, batch


def _synthetic_frames(size: int, count: int) -> list[np.ndarray]:
    """A road-like moving scene: smooth bands that scroll, with grain (neither flat nor noise, which would
    flatter or punish the codec)."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size
    frames = []
    for t in range(count):
        phase = t / 10.0
        base = np.stack([np.sin(6 * (y + phase)) * 60 + 100 + 40 * x,
                         np.sin(4 * (x - 0.3 * phase)) * 50 + 110,
                         np.cos(5 * (x + y + phase)) * 40 + 90], axis=-1)
        grain = rng.normal(0, 6, base.shape)
        frames.append(np.clip(base + grain, 0, 255).astype(np.uint8))
    return frames


def codec_cost(image_size: int = PAPER_IMAGE_SIZE, frames: int = CODEC_FRAMES, clips: int = 20) -> tuple[float, float]:
    """(ms per frame encoded, ms per clip decoded) on this core, with make-videos' writer and the
    loader's reader on a synthetic video of ``image_size`` px."""
    from offenc_bench.data.corpus import VideoWriter, video_codec
    from offenc_bench.data.sources import Box, FrameReader, open_source

    pictures = _synthetic_frames(image_size, frames)
    with tempfile.TemporaryDirectory(prefix="offenc-bench-codec-") as tmp:
        folder = Path(tmp, "videos")
        folder.mkdir()
        writer = VideoWriter(folder / "calibration.mp4", image_size, 10, video_codec())
        start = time.perf_counter()
        for picture in pictures:
            writer.write(picture)
        writer.close()
        encode_ms = (time.perf_counter() - start) / frames * 1e3
        video = open_source(folder).videos[0]
        reader = FrameReader()
        whole = Box(0.0, 0.0, 1.0, 1.0)
        starts = np.random.default_rng(0).integers(0, video.frames - CLIP_FRAMES, clips)
        try:
            reader.read(video, range(CLIP_FRAMES), whole, image_size)  # warm-up: the container opened
            start = time.perf_counter()
            for first in starts:
                reader.read(video, range(int(first), int(first) + CLIP_FRAMES), whole, image_size)
            decode_ms = (time.perf_counter() - start) / clips * 1e3
        finally:
            reader.close()
    return encode_ms, decode_ms


def calibrate(device: str, shown: str | None = None) -> Calibration:
    """Measure every rate ``plan`` reads, on ``device`` (the codec on this machine's CPU)."""
    import platform
    from datetime import datetime, timezone

    # the CPU times a 64 px clip (a quarter of the FLOPs; a convolution's rate barely depends on the size)
    size = PAPER_IMAGE_SIZE if torch.device(device).type == "cuda" else PAPER_IMAGE_SIZE // 2
    tflops, batch = encoder_tflops(device, image_size=size)
    encode_ms, decode_ms = codec_cost()
    return Calibration(device=shown or device, encoder_tflops=tflops, encoder_batch=batch, image_size=size, encode_ms_per_frame=encode_ms, decode_ms_per_clip=decode_ms,
                       host=platform.node(), when=datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"))


def describe(calibration: Calibration) -> dict[str, Any]:
    """The calibration's numbers as plan prints them."""
    return {"encoder": f"{calibration.encoder_tflops:.2f} TFLOP/s on {calibration.device} (batch "
                       f"{calibration.encoder_batch}, {calibration.image_size} px)",
            "codec": f"encode {calibration.encode_ms_per_frame:.2f} ms/frame, decode "
                     f"{calibration.decode_ms_per_clip:.2f} ms/clip",
            "measured": f"on {calibration.host}, {calibration.when}"}
