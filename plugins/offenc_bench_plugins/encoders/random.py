"""The ``random`` baseline encoder: the 3D-ResNet18 backbone with seeded He init and no training.

The harness freezes it (eval mode, ``torch.inference_mode()``). Options are those of
:mod:`offenc_bench_plugins.encoders.backbones.resnet3d`; ``norm`` defaults to ``"batch"``, which in eval mode with
fresh running statistics is an identity, so the features are those of the He-initialised convs.
"""

from __future__ import annotations

from typing import Any

from torch import nn

from offenc_bench import EncoderSpec, hookimpl
from offenc_bench_plugins.encoders.backbones.resnet3d import build_resnet3d

#: This plugin's defaults (below presets and the suite's options).
DEFAULTS = {"norm": "batch"}


def build(**options: Any) -> nn.Module:
    """A randomly initialised (seed option, default 0) 3D-ResNet18; see ``resnet3d`` for the options."""
    return build_resnet3d(options, DEFAULTS)


@hookimpl
def register_encoders(register):
    register(
        EncoderSpec(
            name="random",
            build=build,
            description="3D-ResNet18 with seeded random (He) weights, frozen: the no-pretraining baseline",
            trainable=False,
        )
    )
