"""Synthetic probe data for the probe tests: frames whose targets are plainly visible, except one.

Each clip's frames (32 px, 4 identical frames) show a vertical stripe whose column is the lateral offset
(lighter than the background in some videos, darker in others, so no single linear map of the pixels
reads it), a horizontal bar whose row is the heading error, a corner patch whose brightness is the gap
ahead; the road offset is pure noise, nothing in the frame. Every video has its own background colour
and texture; train and val videos differ.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from offenc_bench.run.probe.linear import PROBE_TARGETS, ProbeData

SIZE = 32


def _looks(rng: np.random.Generator, videos: int) -> list[dict]:
    return [{"background": rng.uniform(0.2, 0.6, 3), "stripe": rng.choice([-1, 1]) * rng.uniform(0.25, 0.4),
             "texture": rng.uniform(-0.05, 0.05, (SIZE, SIZE))} for _ in range(videos)]


def _clips(look: dict, rng: np.random.Generator, count: int) -> tuple[torch.Tensor, np.ndarray]:
    lateral, bar = rng.uniform(-6, 6, count), rng.uniform(-6, 6, count)
    shade, noise = rng.uniform(0, 1, count), rng.normal(size=count)
    axis = np.arange(SIZE) + 0.5 - SIZE / 2
    stripe = np.clip(1.5 - np.abs(axis[None] - lateral[:, None]), 0, 1)[:, None, :]  # (n, 1, W), ~3 px wide
    rows = np.clip(1.5 - np.abs(axis[None] - bar[:, None]), 0, 1)[:, :, None]  # (n, H, 1)
    image = (look["background"][None, :, None, None] + look["texture"][None, None]
             + look["stripe"] * stripe[:, None] + 0.3 * rows[:, None])
    image[:, :, :6, :6] += 0.4 * shade[:, None, None, None]
    clips = torch.as_tensor(np.clip(image, 0, 1), dtype=torch.float32)[:, :, None].expand(-1, -1, 4, -1, -1)
    return clips.contiguous(), np.column_stack([lateral, bar, shade, noise])


def synthetic_probe(
    train_videos: int = 40, val_videos: int = 20, per_video: int = 8, seed: int = 0
) -> ProbeData:
    """A :class:`ProbeData` of ``per_video`` clips from each of the train and val videos."""
    rng = np.random.default_rng(seed)
    parts = {}
    for split, videos, first in (("train", train_videos, 0), ("val", val_videos, 1000)):
        clips, targets, ids = [], [], []
        for k, look in enumerate(_looks(rng, videos)):
            c, y = _clips(look, rng, per_video)
            clips.append(c)
            targets.append(y)
            ids += [first + k] * per_video
        parts[split] = (list(torch.cat(clips).split(32)), np.concatenate(targets), np.array(ids))
    return ProbeData(*parts["train"], *parts["val"], units={t: "px" for t in PROBE_TARGETS})


def synthetic_batches(batch: int = 16, videos: int = 24, seed: int = 1) -> Iterator[dict[str, torch.Tensor]]:
    """Endless labelled batches (``clips`` and ``probe_<target>``) of fresh clips of ``videos`` looks,
    for the supervised reference's training."""
    rng = np.random.default_rng(seed)
    looks = _looks(rng, videos)
    while True:
        clips, y = _clips(looks[int(rng.integers(videos))], rng, batch)
        yield {"clips": clips, **{f"probe_{t}": torch.as_tensor(y[:, i]) for i, t in enumerate(PROBE_TARGETS)}}
