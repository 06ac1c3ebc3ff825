"""The ``tiny`` encoder: one Conv3d layer over the 4-frame clip, and a learned projection.

The encoder contract (``offenc_bench.contracts``): ``forward(clips)`` takes float32 clips
``(B, 3, 4, H, W)`` in [0, 1], oldest frame first, and returns the feature taps

* ``fmap`` ``(B, C, T', H', W')``: the last conv stage; here ``(channels, 1, H // patch, W // patch)``,
  since the kernel spans all 4 frames and ``patch`` x ``patch`` pixels;
* ``proj`` ``(B, D)``: the output of a *learned* projection layer (here a Linear on the pooled map). An
  encoder without such a layer returns no ``proj``; a plain pooling of ``fmap`` is refused.

The harness freezes the encoder (eval mode, no gradients), so the weights are those of a seeded random
init: this is a floor to compare against, like the built-in ``random``.

Options (suite ``encoders: [{name: tiny, options: {...}}]``):

============  =======  ===================================================
option        default  meaning
============  =======  ===================================================
``channels``  16       channels C of ``fmap``, a positive integer
``patch``     8        spatial kernel and stride (px), an integer in [1, 64]
``proj_dim``  32       size D of ``proj``, a positive integer
``seed``      0        seed of the weight init, an integer >= 0
============  =======  ===================================================
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from offenc_bench import EncoderSpec, hookimpl
from offenc_bench.plugin_utils import CLIP_FRAMES, Option, int_option, validate_options

NAME = "tiny"

#: The option table; ``validate_options`` fills in defaults and rejects unknown names and bad values
#: with the same wording as every other plugin.
OPTIONS: dict[str, Option] = {
    "channels": int_option(16, 1),
    "patch": int_option(8, 1, 64),
    "proj_dim": int_option(32, 1),
    "seed": int_option(0, 0),
}

#: Rough mean and std of pixel values: normalisation belongs inside the encoder, so an exported ONNX
#: file is self-contained.
MEAN, STD = 0.5, 0.25


class TinyEncoder(nn.Module):
    """clips ``(B, 3, 4, H, W)`` in [0, 1] -> ``{"fmap": (B, C, 1, H/p, W/p), "proj": (B, D)}``."""

    def __init__(self, channels: int, patch: int, proj_dim: int, seed: int) -> None:
        super().__init__()
        kernel = (CLIP_FRAMES, patch, patch)  # all 4 frames at once: T' = 1
        self.conv = nn.Conv3d(3, channels, kernel_size=kernel, stride=kernel)
        self.proj = nn.Linear(channels, proj_dim)
        generator = torch.Generator().manual_seed(seed)  # the same weights on every machine
        for layer in (self.conv, self.proj):
            nn.init.kaiming_normal_(layer.weight, nonlinearity="relu", generator=generator)
            nn.init.zeros_(layer.bias)

    def forward(self, clips: torch.Tensor) -> dict[str, torch.Tensor]:
        fmap = torch.relu(self.conv((clips - MEAN) / STD))
        # Every op is per clip (no batch statistics), so a clip's features never depend on its batch.
        return {"fmap": fmap, "proj": self.proj(fmap.mean(dim=(2, 3, 4)))}


def build(**options: Any) -> TinyEncoder:
    """The encoder for a suite's ``options`` (validated against :data:`OPTIONS`)."""
    return TinyEncoder(**validate_options(NAME, OPTIONS, options))


#: The spec at module level: a suite may name it by class path (``tiny_encoder.plugin:SPEC``), and
#: ``build`` is a module-level function so the spec pickles (the Ray executor sends specs to workers).
SPEC = EncoderSpec(name=NAME, build=build,
                   description="one Conv3d layer (4 frames x patch) + a learned projection (example)")


@hookimpl
def register_encoders(register) -> None:
    register(SPEC)
