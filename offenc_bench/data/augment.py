"""Clip augmentations in plain torch: one random draw per clip, applied alike to all its frames.

A clip's augmentation is drawn once (:func:`draw`) and applied to every frame, so motion between frames is
untouched and only the clip's look changes; the two clips of a pair draw independently. In order:

1. **random resized crop** (cut by the frame reader while it resizes, see :class:`ClipAugment.box`);
2. **horizontal flip**, only where the scheme allows it (``hflip=True``); labels flip with the frames;
3. **colour jitter** with probability ``jitter_p``: brightness, contrast, saturation and hue, each by a
   random factor, in a random order (as torchvision's ``ColorJitter``); contrast uses the whole clip's
   mean, so every frame gets the same transform; hue turns the chroma plane in YIQ space (see
   :func:`adjust_hue`);
4. **random grayscale** with probability ``grayscale_p``.

Labels (drivable and lane masks, boxes) follow the crop and the flip, never the colours.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
import torch

from offenc_bench.data.sources import Box

#: Luma weights (ITU-R BT.601), as torchvision's grayscale.
LUMA = (0.299, 0.587, 0.114)


@dataclass(frozen=True)
class AugmentConfig:
    """How clips are augmented; the defaults are MoCo v2 / SimCLR-style settings for self-supervision.

    Attributes:
        crop_scale: area of the random crop as a fraction of the largest centred square (the frame's
            shorter side squared), drawn uniformly from this range; ``None``: no random crop, take the
            centred square of the shorter side (what evaluation sees). Default ``(0.35, 1.0)``: milder
            than ImageNet's 0.08, because lane markings at 64 px vanish in tiny crops.
        crop_ratio: width/height of the crop, drawn log-uniformly; default ``(3/4, 4/3)``.
        brightness, contrast, saturation: jitter strengths ``s``: factors uniform in ``[1-s, 1+s]``;
            default 0.4 each.
        hue: hue shift uniform in ``[-hue, hue]`` turns of the colour wheel, at most 0.5; default 0.1.
        jitter_p: probability that a clip is colour-jittered at all; default 0.8.
        grayscale_p: probability that a clip is turned gray; default 0.2.
        flip_p: probability of a horizontal flip where the scheme allows flips (``hflip=True``); 0.5.
    """

    crop_scale: tuple[float, float] | None = (0.35, 1.0)
    crop_ratio: tuple[float, float] = (3 / 4, 4 / 3)
    brightness: float = 0.4
    contrast: float = 0.4
    saturation: float = 0.4
    hue: float = 0.1
    jitter_p: float = 0.8
    grayscale_p: float = 0.2
    flip_p: float = 0.5

    def __post_init__(self) -> None:
        if self.crop_scale is not None:
            lo, hi = self.crop_scale
            if not 0 < lo <= hi <= 1:
                raise ValueError(
                    f"AugmentConfig.crop_scale must satisfy 0 < low <= high <= 1, got {self.crop_scale}"
                )
        lo, hi = self.crop_ratio
        if not 0 < lo <= hi:
            raise ValueError(f"AugmentConfig.crop_ratio must satisfy 0 < low <= high, got {self.crop_ratio}")
        for name in ("brightness", "contrast", "saturation"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"AugmentConfig.{name} must be in [0, 1], got {getattr(self, name)}")
        if not 0 <= self.hue <= 0.5:
            raise ValueError(f"AugmentConfig.hue must be in [0, 0.5], got {self.hue}")
        for name in ("jitter_p", "grayscale_p", "flip_p"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(
                    f"AugmentConfig.{name} is a probability in [0, 1], got {getattr(self, name)}"
                )

    @classmethod
    def none(cls) -> AugmentConfig:
        """No augmentation: centred square crop, no flips, colours untouched."""
        return cls(
            crop_scale=None,
            brightness=0,
            contrast=0,
            saturation=0,
            hue=0,
            jitter_p=0,
            grayscale_p=0,
            flip_p=0,
        )

    def as_dict(self) -> dict:
        """Plain values, for configs and cache keys."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class ClipAugment:
    """One clip's drawn augmentation.

    Attributes:
        box: the crop in fractions of the frame.
        flip: mirror left-right.
        jitter: the colour operations in the order applied, as ``(name, factor)``.
        gray: turn the clip gray last.
    """

    box: Box
    flip: bool = False
    jitter: tuple[tuple[str, float], ...] = ()
    gray: bool = False


def centre_box(width: int, height: int) -> Box:
    """The centred square of the shorter side."""
    side = min(width, height)
    return Box((width - side) / 2 / width, (height - side) / 2 / height, side / width, side / height)


def draw(cfg: AugmentConfig, rng: np.random.Generator, width: int, height: int, hflip: bool) -> ClipAugment:
    """Draw one clip's augmentation for frames of ``width`` x ``height`` pixels."""
    box = centre_box(width, height)
    if cfg.crop_scale is not None:
        short = min(width, height)
        log_lo, log_hi = math.log(cfg.crop_ratio[0]), math.log(cfg.crop_ratio[1])
        for _ in range(10):  # as torchvision: a few tries at an in-frame crop, else the centred square
            area = rng.uniform(*cfg.crop_scale) * short * short
            ratio = math.exp(rng.uniform(log_lo, log_hi))
            w, h = math.sqrt(area * ratio), math.sqrt(area / ratio)
            if w <= width and h <= height:
                x0, y0 = rng.uniform(0, width - w), rng.uniform(0, height - h)
                box = Box(x0 / width, y0 / height, w / width, h / height)
                break
    flip = bool(rng.random() < cfg.flip_p) and hflip
    jitter: list[tuple[str, float]] = []
    if rng.random() < cfg.jitter_p:
        for op in rng.permutation(4):
            name = ("brightness", "contrast", "saturation", "hue")[op]
            strength = getattr(cfg, name)
            if strength <= 0:
                continue
            factor = (
                rng.uniform(-strength, strength) if name == "hue" else rng.uniform(1 - strength, 1 + strength)
            )
            jitter.append((name, float(factor)))
    gray = bool(rng.random() < cfg.grayscale_p)
    return ClipAugment(box, flip, tuple(jitter), gray)


# -- colour --------------------------------------------------------------------------------------------------


def _luma(x: torch.Tensor) -> torch.Tensor:
    r, g, b = x[0], x[1], x[2]
    return (LUMA[0] * r + LUMA[1] * g + LUMA[2] * b).unsqueeze(0)


#: RGB -> YIQ (NTSC); hue rotation turns the (I, Q) chroma plane and keeps luma Y.
_YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
_YIQ_INV = torch.linalg.inv(_YIQ)


def adjust_hue(x: torch.Tensor, shift: float) -> torch.Tensor:
    """Rotate the hue of RGB ``x`` ``(3, ...)`` by ``shift`` turns of the colour wheel.

    The rotation is of the chroma plane in YIQ space: one 3x3 matrix per clip, several times cheaper
    than a round trip through HSV (torchvision's way), and it keeps each pixel's luma. Results may leave
    [0, 1]; the caller clamps.
    """
    angle = 2 * math.pi * shift
    c, s = math.cos(angle), math.sin(angle)
    rotate = torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    matrix = (_YIQ_INV @ rotate @ _YIQ).to(x.dtype)
    return torch.tensordot(matrix, x, dims=([1], [0]))


def apply_colour(clip: torch.Tensor, aug: ClipAugment) -> torch.Tensor:
    """Colour-jitter and gray a clip ``(3, T, H, W)`` float in [0, 1]; the same transform for every frame."""
    x = clip
    for name, factor in aug.jitter:
        if name == "brightness":
            x = x * factor
        elif name == "contrast":
            mean = _luma(x).mean()
            x = mean + factor * (x - mean)
        elif name == "saturation":
            gray = _luma(x)
            x = gray + factor * (x - gray)
        else:
            x = adjust_hue(x, factor)
        x = x.clamp(0, 1)
    if aug.gray:
        x = _luma(x).expand_as(x).contiguous()
    return x


# -- labels ------------------------------------------------------------------------------------------------


def crop_mask(mask: np.ndarray, box: Box, size: int, flip: bool) -> np.ndarray:
    """The region ``box`` of a ``(H, W)`` mask, resampled (nearest) to ``size`` x ``size``, maybe mirrored."""
    h, w = mask.shape
    centres = (np.arange(size) + 0.5) / size
    rows = np.clip(((box.y0 + centres * box.h) * h).astype(np.intp), 0, h - 1)
    cols = np.clip(((box.x0 + centres * box.w) * w).astype(np.intp), 0, w - 1)
    if flip:
        cols = cols[::-1]
    return mask[rows[:, None], cols[None, :]]


def crop_boxes(
    boxes: np.ndarray, box: Box, flip: bool, max_boxes: int, min_visible: float = 0.3, size: int = 64
) -> np.ndarray:
    """Boxes ``(K, 5)`` (class, cx, cy, w, h in frame fractions; class -1 = padding) seen through a crop.

    Each box is moved into the crop's coordinates and clipped to it; one left with less than
    ``min_visible`` of its area or under a pixel (of a ``size`` image) on a side is dropped. Returns
    float32 ``(max_boxes, 5)`` padded with class -1 (zeros elsewhere); extra boxes are cut off.
    """
    out = np.zeros((max_boxes, 5), dtype=np.float32)
    out[:, 0] = -1
    real = boxes[boxes[:, 0] >= 0]
    if len(real) == 0:
        return out
    cls, cx, cy, bw, bh = real.T
    x0, x1 = (cx - bw / 2 - box.x0) / box.w, (cx + bw / 2 - box.x0) / box.w
    y0, y1 = (cy - bh / 2 - box.y0) / box.h, (cy + bh / 2 - box.y0) / box.h
    area = (x1 - x0) * (y1 - y0)
    x0c, x1c, y0c, y1c = np.clip(x0, 0, 1), np.clip(x1, 0, 1), np.clip(y0, 0, 1), np.clip(y1, 0, 1)
    kept_area = (x1c - x0c) * (y1c - y0c)
    keep = (kept_area >= min_visible * area) & ((x1c - x0c) * size >= 1) & ((y1c - y0c) * size >= 1)
    cxn = (x0c + x1c) / 2
    if flip:
        cxn = 1 - cxn
    kept = np.stack([cls, cxn, (y0c + y1c) / 2, x1c - x0c, y1c - y0c], axis=1)[keep][:max_boxes]
    out[: len(kept)] = kept
    return out
