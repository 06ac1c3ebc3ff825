"""Synthetic driving-free "videos" for pretraining tests: coloured blobs moving on a torus.

Each video has an identity (background colour, blob colour, radius, velocity) and a start position; a
clip is 4 frames of it at some time, its positive (pair sampling) the same video at a later time, so
the only thing two clips of a pair share is the identity: what temporal persistency should learn.
Every batch is drawn from a generator seeded by ``(seed, step)``, so ``blob_batches(..., start=n)``
yields exactly what the uninterrupted iterator yields from step n on (for resume tests).
"""

from __future__ import annotations

from collections.abc import Iterator

import torch


def render(identity: dict[str, torch.Tensor], times: torch.Tensor, size: int, frames: int = 4) -> torch.Tensor:
    """Clips ``(B, 3, T, H, W)`` in [0, 1] of each video at ``times`` (B,) and the next frames."""
    b = times.shape[0]
    t = times[:, None] + torch.arange(frames, dtype=torch.float32)[None]  # (B, T)
    centre = (identity["start"][:, None, :] + identity["velocity"][:, None, :] * t[..., None]) % 1.0  # (B,T,2)
    axis = (torch.arange(size, dtype=torch.float32) + 0.5) / size
    dy = (axis[None, None, :, None] - centre[..., 1, None, None] + 0.5) % 1.0 - 0.5
    dx = (axis[None, None, None, :] - centre[..., 0, None, None] + 0.5) % 1.0 - 0.5
    dist = (dx.pow(2) + dy.pow(2)).sqrt()  # (B, T, H, W)
    mask = torch.sigmoid((identity["radius"][:, None, None, None] - dist) * size * 0.7)[:, None]
    bg = identity["background"][:, :, None, None, None]
    fg = identity["colour"][:, :, None, None, None]
    clips = bg * (1 - mask) + fg * mask
    return clips.expand(b, 3, frames, size, size)


def draw_identities(b: int, g: torch.Generator) -> dict[str, torch.Tensor]:
    return {
        "background": torch.rand(b, 3, generator=g) * 0.35,
        "colour": 0.45 + torch.rand(b, 3, generator=g) * 0.55,
        "radius": 0.12 + torch.rand(b, generator=g) * 0.14,
        "start": torch.rand(b, 2, generator=g),
        "velocity": (torch.rand(b, 2, generator=g) - 0.5) * 0.08,
    }


def blob_batch(step: int, sampling: str = "pair", batch_size: int = 16, size: int = 32, seed: int = 0,
               noise: float = 0.02) -> dict[str, torch.Tensor]:
    """The batch of ``step`` (deterministic in ``seed`` and ``step``)."""
    g = torch.Generator().manual_seed(seed * 1_000_003 + step)
    identity = draw_identities(batch_size, g)
    t0 = torch.randint(0, 30, (batch_size,), generator=g).float()

    def clip(times: torch.Tensor) -> torch.Tensor:
        x = render(identity, times, size)
        return (x + noise * torch.randn(x.shape, generator=g)).clamp(0, 1)

    batch = {"clips": clip(t0)}
    if sampling == "pair":
        batch["positives"] = clip(t0 + torch.randint(4, 16, (batch_size,), generator=g).float())
    return batch


def blob_batches(sampling: str = "pair", batch_size: int = 16, size: int = 32, seed: int = 0,
                 start: int = 0) -> Iterator[dict[str, torch.Tensor]]:
    """The endless iterator of :func:`blob_batch` from step ``start`` on."""
    step = start
    while True:
        yield blob_batch(step, sampling, batch_size, size, seed)
        step += 1


def write_frame_folders(root, videos: int = 4, frames: int = 32, size: int = 32, seed: int = 0):
    """A data folder of ``videos`` frame folders (``root/video{i}/{j:03d}.png``) of moving blobs."""
    from pathlib import Path

    import numpy as np
    from PIL import Image

    root = Path(root)
    g = torch.Generator().manual_seed(seed)
    identity = draw_identities(videos, g)
    for i in range(videos):
        one = {k: v[i : i + 1] for k, v in identity.items()}
        clip = render(one, torch.zeros(1), size, frames)[0]  # (3, frames, H, W)
        folder = root / f"video{i}"
        folder.mkdir(parents=True, exist_ok=True)
        pixels = (clip.permute(1, 2, 3, 0).numpy() * 255).round().astype(np.uint8)
        for j, frame in enumerate(pixels):
            Image.fromarray(frame).save(folder / f"{j:03d}.png")
    return root
