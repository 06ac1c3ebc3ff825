"""The ``tinyae`` encoder and its pretraining scheme: a one-layer denoising autoencoder of 4-frame clips.

Pretraining (``sampling="clip"``: each batch is ``{"clips": (B, 3, 4, H, W)}`` in [0, 1])::

    noisy = clamp(clips + noise * N(0, 1), 0, 1)
    fmap  = relu(Conv3d(noisy))                  (C, 1, H / patch, W / patch): the encoder, kept
    recon = sigmoid(ConvTranspose3d(fmap))       (3, 4, H, W): the decoder, dropped after pretraining
    loss  = mean squared error of recon against the clean clips

The shared loop (``offenc_bench.pretrain.loop``) owns the optimizer, schedule, checkpoints, resume and
loss curves; this module only says how samples are drawn and what the loss is. The checkpoint holds the
encoder's weights; ``build(checkpoint=PATH)`` loads them.

The encoder has no learned projection layer, so it returns ``fmap`` only: heads that read ``proj``
(``pro1d_*``) are refused on it, and ``fmap`` heads (``avg1d_s``, ``max1d_s``) read it.

Encoder options: ``channels`` (16), ``patch`` (8 px), ``seed`` (0). Scheme options (a suite's
``pretrain:`` block, beside the loop's ``steps``, ``batch_size``, ...): ``noise`` (0.1, the std of the
input noise in [0, 1]; 0 gives a plain autoencoder).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from offenc_bench import EncoderSpec, hookimpl
from offenc_bench.plugin_utils import (
    CLIP_FRAMES,
    Option,
    PretrainScheme,
    int_option,
    load_pretrained,
    number_option,
    validate_options,
)

NAME = "tinyae"

OPTIONS: dict[str, Option] = {
    "channels": int_option(16, 1),
    "patch": int_option(8, 1, 64),
    "seed": int_option(0, 0),
}
SCHEME_OPTIONS: dict[str, Option] = {"noise": number_option(0.1, 0, 1, note="(0: a plain autoencoder)")}
#: What ``PretrainScheme.defaults`` holds: the loop checks a block's scheme options against these names.
SCHEME_DEFAULTS: dict[str, Any] = {name: option.default for name, option in SCHEME_OPTIONS.items()}


class TinyAEEncoder(nn.Module):
    """clips ``(B, 3, 4, H, W)`` in [0, 1] -> ``{"fmap": (B, C, 1, H/p, W/p)}``."""

    def __init__(self, channels: int, patch: int, seed: int) -> None:
        super().__init__()
        #: The resolved options: the loop records them in the checkpoint, and loading compares them.
        self.options = {"channels": channels, "patch": patch, "seed": seed}
        kernel = (CLIP_FRAMES, patch, patch)
        self.conv = nn.Conv3d(3, channels, kernel_size=kernel, stride=kernel)
        generator = torch.Generator().manual_seed(seed)
        nn.init.kaiming_normal_(self.conv.weight, nonlinearity="relu", generator=generator)
        nn.init.zeros_(self.conv.bias)

    def forward(self, clips: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"fmap": torch.relu(self.conv((clips - 0.5) / 0.25))}


class DenoisingObjective(nn.Module):
    """The scheme's ``PretrainObjective``: the encoder being trained plus a decoder (mirror of its conv)."""

    def __init__(self, encoder: TinyAEEncoder, options: Mapping[str, Any]) -> None:
        super().__init__()
        if not isinstance(encoder, TinyAEEncoder):
            raise TypeError(f"the tinyae scheme trains a TinyAEEncoder, got {type(encoder).__name__}")
        self.noise = validate_options(NAME, SCHEME_OPTIONS, options)["noise"]
        self.encoder = encoder  # the module build() made: the checkpoint holds its weights
        conv = encoder.conv
        self.decoder = nn.ConvTranspose3d(conv.out_channels, 3, conv.kernel_size, stride=conv.stride)

    def forward(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        clips = batch["clips"]
        noisy = (clips + self.noise * torch.randn_like(clips)).clamp(0.0, 1.0)
        recon = torch.sigmoid(self.decoder(self.encoder(noisy)["fmap"]))
        if recon.shape != clips.shape:  # an image size the patch does not divide: match it
            recon = F.interpolate(recon, size=clips.shape[2:], mode="trilinear", align_corners=False)
        loss = F.mse_loss(recon.float(), clips.float())
        return loss, {"mse": float(loss.detach())}

    def after_step(self, step: int) -> None:
        """No EMA target or queue to update between steps."""


def build_objective(encoder: nn.Module, options: Mapping[str, Any]) -> DenoisingObjective:
    """``PretrainScheme.build_objective``: the loss module for an encoder that :func:`build` made."""
    return DenoisingObjective(encoder, options)


def _from_options(given: Mapping[str, Any], saved: Mapping[str, Any]) -> TinyAEEncoder:
    # Options the suite does not give default to the checkpoint's (``saved``), then to the table's.
    return TinyAEEncoder(**validate_options(NAME, OPTIONS, given, defaults=saved))


def build(checkpoint: str | None = None, **options: Any) -> TinyAEEncoder:
    """An untrained encoder, or with ``checkpoint=PATH`` the weights the scheme wrote there."""
    return load_pretrained(checkpoint, NAME, options, _from_options)


SPEC = EncoderSpec(
    name=NAME,
    build=build,
    description="one-layer Conv3d encoder pretrained as a denoising autoencoder (example scheme)",
    pretrain=PretrainScheme(
        sampling="clip", build_objective=build_objective, defaults=SCHEME_DEFAULTS, hflip=True
    ),
)


@hookimpl
def register_encoders(register) -> None:
    register(SPEC)
