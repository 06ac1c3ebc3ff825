"""The linear probe's two reference rows: what the clips show to a linear read-out, and what the backbone
can learn of the targets at all.

A probe R^2 means something only between two rows computed with the same probe (:mod:`offenc_bench.run.probe.linear`)
on the same clips:

* ``pixels`` (the floor any encoder should clear): the 4-frame clip itself, area-averaged to
  :data:`PIXEL_SIZE` px square per frame and flattened (``3 x 4 x 12 x 12 = 1728`` numbers);
* ``supervised`` (the ceiling for this backbone at this size): the 3D-ResNet18 of the suite's width
  (built by the ``random`` encoder plugin, found through the registry, with GroupNorm and seed
  :data:`SUPERVISED_SEED`) trained to regress the standardised targets on the probe's training split (a
  linear layer on the time-averaged, flattened ``fmap`` the probe reads; AdamW, warm-up and
  cosine decay, :data:`SUPERVISED_STEPS` steps of :data:`SUPERVISED_BATCH` fresh clips of the train split,
  colour-jittered and flipped but never cropped), then frozen and probed like any encoder on ``fmap``.

Both depend on the corpus, the probe's clips, the image size, the width and the supervised steps, not on
the encoder, so
:func:`cached_references` computes them once per combination and caches them beside the encoders'
probes; every result's ``probe.references`` carries them. A suite whose budget cannot train the ceiling
leaves it out (``probe.supervised_steps: 0``): the quick suite's 150 steps read the heading error at
R^2 -11, far below the training mean, which is no ceiling at all.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from offenc_bench.content_key import content_key
from offenc_bench.locking import exclusive
from offenc_bench.run.probe.linear import (
    PROBE_TARGETS,
    RULE,
    ProbeData,
    clip_diagnostics,
    encode,
    load_probe_data,
    score_taps,
)

#: Pixels per side of each frame of the ``pixels`` reference (area average of the whole frame).
PIXEL_SIZE = 12
#: The supervised reference's training (short and seeded: about 3 CPU minutes at width 8 and 48 px; a
#: suite's ``probe.supervised_steps`` sets the steps). 150 steps left it below raw pixels on the heading.
SUPERVISED_STEPS = 600
SUPERVISED_BATCH = 32
SUPERVISED_LR = 2e-3
SUPERVISED_SEED = 0
#: The backbone width when neither the suite's encoder options nor the encoder say (a third-party encoder).
DEFAULT_WIDTH = 16
#: Bumped when what the references compute changes (a cache key field). 2: the untrained backbone's
#: feature diagnostics (``untrained``).
VERSION = 2


def pixel_features(clips: torch.Tensor, size: int = PIXEL_SIZE) -> np.ndarray:
    """Clips ``(B, 3, T, H, W)`` area-averaged to ``(3, T, size, size)`` and flattened: ``(B, 3 T size^2)``."""
    pooled = nn.functional.adaptive_avg_pool3d(clips.float(), (clips.shape[2], size, size))
    return pooled.flatten(1).double().numpy()


def encoder_width(options: Mapping[str, Any], encoder: nn.Module | None = None) -> int:
    """The width of the supervised reference's backbone: the suite entry's ``width`` option, else the
    encoder's resolved one (ResNet3d ``options``), else :data:`DEFAULT_WIDTH`."""
    width = options.get("width") or getattr(encoder, "options", {}).get("width")
    return int(width) if width else DEFAULT_WIDTH


class _Regressor(nn.Module):
    """The backbone plus a linear read-out of the probe's ``fmap`` features (time mean, flattened)."""

    def __init__(self, backbone: nn.Module, features: int, targets: int) -> None:
        super().__init__()
        self.backbone, self.readout = backbone, nn.Linear(features, targets)

    def forward(self, clips: torch.Tensor) -> torch.Tensor:
        return self.readout(self.backbone(clips)["fmap"].mean(dim=2).flatten(1))


def _training_batches(data: str | Path, image_size: int, batch: int, seed: int,
                      stride: int) -> Iterator[dict[str, Any]]:
    """Endless labelled batches of the corpus' train split, colour-jittered and flipped (targets mirrored),
    never cropped (a crop would move the pixel-unit targets)."""
    from offenc_bench.data import AugmentConfig, make_loader, open_source

    return iter(make_loader(open_source(data), "labelled", image_size=image_size, batch_size=batch,
                            num_workers=0, seed=seed, augment=AugmentConfig(crop_scale=None), hflip=True,
                            split="train", targets=True, stride=stride))


def reference_backbone(width: int, seed: int = SUPERVISED_SEED) -> nn.Module:
    """The untrained 3D-ResNet18 of ``width`` (GroupNorm, ``seed``) that the supervised row trains: the
    ``random`` encoder plugin's backbone, found through the plugin registry like any other encoder."""
    from offenc_bench.plugins import get_registry

    return get_registry().get("encoder", "random").build(width=width, norm="group", seed=seed)


def train_supervised(
    data: str | Path, probe: ProbeData, width: int, image_size: int, steps: int | None = None,
    batch: int = SUPERVISED_BATCH, seed: int = SUPERVISED_SEED, batches: Iterator[dict[str, Any]] | None = None,
    device: str | torch.device | None = None,
) -> nn.Module:
    """The backbone of ``width`` trained to regress the targets (standardised by the probe's training
    clips) from fresh clips of the corpus' train split (see the module docstring; ``batches``: other
    labelled batches instead, with ``clips`` and ``probe_<target>``) on ``device`` (default the CPU);
    returned in eval mode, on that device."""
    device = torch.device(device or "cpu")
    steps = SUPERVISED_STEPS if steps is None else steps
    mean, std = probe.train_y.mean(0), np.maximum(probe.train_y.std(0), 1e-8)
    backbone = reference_backbone(width, seed)
    with torch.no_grad():
        features = backbone(probe.train_clips[0][:1])["fmap"].mean(dim=2).flatten(1).shape[1]
    with torch.random.fork_rng(devices=[]):  # the read-out's init must not shift the run's random streams
        torch.manual_seed(seed)
        model = _Regressor(backbone, features, len(PROBE_TARGETS))
    model.to(device)
    optimiser = torch.optim.AdamW(model.parameters(), lr=SUPERVISED_LR, weight_decay=1e-4)
    warmup = max(1, steps // 10)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda k: min(1.0, (k + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * min(k, steps) / steps)))
    batches = batches or _training_batches(data, image_size, batch, seed, probe.stride)
    model.train()
    for _ in range(steps):
        sample = next(batches)
        y = np.column_stack([sample[f"probe_{t}"].numpy() for t in PROBE_TARGETS])
        target = torch.as_tensor((y - mean) / std, dtype=torch.float32, device=device)
        loss = nn.functional.mse_loss(model(sample["clips"].to(device)), target)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        schedule.step()
    return backbone.eval()


def reference_probes(
    data: str | Path, probe: ProbeData, width: int, image_size: int, steps: int | None = None,
    batches: Iterator[dict[str, Any]] | None = None, device: str | torch.device | None = None,
) -> dict[str, Any]:
    """Both reference rows on ``probe``'s clips (of the corpus ``data``), each ``{"features", "r2", "ci",
    "ridges", "ridge_at_edge"}`` like an encoder's probe (the supervised one also with ``width``, ``steps``;
    ``batches``: see :func:`train_supervised`). ``steps=0``: the raw-pixel row alone."""
    steps = SUPERVISED_STEPS if steps is None else steps
    train_y, train_videos = probe.train_y, probe.train_videos
    test_y, test_videos = probe.test_y, probe.test_videos
    pixels = score_taps(
        "raw pixels (reference)", {"pixels": np.concatenate([pixel_features(b) for b in probe.train_clips])},
        train_y, {"pixels": np.concatenate([pixel_features(b) for b in probe.test_clips])}, test_y,
        train_videos, test_videos,
    )
    from offenc_bench.plugins import get_registry

    untrained = get_registry().get("encoder", "random").build(width=width)
    diagnostics = clip_diagnostics(encode(untrained, probe.train_clips), encode(untrained, probe.test_clips), probe)
    references: dict[str, Any] = {
        "pixels": {"features": f"each frame of the clip area-averaged to {PIXEL_SIZE}x{PIXEL_SIZE} px, "
                               "flattened", **pixels},
        "untrained": {"features": f"the `random` encoder of width {width} (seed 0, no training): the floor of "
                                  "the feature diagnostics' collapse test",
                      "diagnostics": diagnostics},
    }
    if steps == 0:
        return references
    model = train_supervised(data, probe, width, image_size, steps, batches=batches, device=device)
    train_x, test_x = encode(model, probe.train_clips), encode(model, probe.test_clips)
    supervised = score_taps("the supervised reference", {"fmap": train_x["fmap"]}, train_y,
                            {"fmap": test_x["fmap"]}, test_y, train_videos, test_videos)
    return {
        **references,
        "supervised": {
            "features": f"fmap (time mean) of a width-{width} 3D-ResNet18 trained on the train split to "
                        f"regress the targets ({steps} AdamW steps of {SUPERVISED_BATCH} colour-jittered "
                        f"clips, seed {SUPERVISED_SEED})",
            "width": width, "steps": steps, **supervised,
        },
    }


def cached_references(
    data: str | Path, clips: int, image_size: int, width: int, cache: Path, fingerprint: str | None = None,
    steps: int | None = None, frame_interval: float | None = None, device: str | torch.device | None = None,
) -> dict[str, Any]:
    """:func:`reference_probes` for a corpus, clip count, image size, width and supervised training steps
    (default :data:`SUPERVISED_STEPS`), computed once and cached in ``cache`` (``references-<hash>.json``)
    under the corpus' fingerprint and those settings (``frame_interval``: see :func:`load_probe_data`;
    ``device``: where the supervised reference trains, the run's device; not part of the key)."""
    steps = SUPERVISED_STEPS if steps is None else steps
    from offenc_bench.data import open_source
    from offenc_bench.results.checked_json import read_checked_json, write_checked_json

    fingerprint = fingerprint or open_source(data).fingerprint()
    key = {"data": fingerprint, "clips": clips, "image_size": image_size, "width": width,
                      "rule": RULE, "version": VERSION, "pixel_size": PIXEL_SIZE, "steps": steps,
                      "batch": SUPERVISED_BATCH, "lr": SUPERVISED_LR, "seed": SUPERVISED_SEED,
                      "frame_interval": frame_interval}
    file = Path(cache) / f"references-{content_key(key, 12)}.json"
    cached = read_checked_json(file, "the cached probe references")
    if cached is not None:
        return cached
    # one process computes them; another that needs them meanwhile (a shard, a Ray run) waits, then reads
    with exclusive(file, f"probe references {file.name}"):
        cached = read_checked_json(file, "the cached probe references")
        if cached is not None:
            return cached
        probe = load_probe_data(data, clips, image_size, frame_interval)
        references = reference_probes(data, probe, width, image_size, steps, device=device)
        file.parent.mkdir(parents=True, exist_ok=True)
        write_checked_json(file, references)
    return references
