"""The ``e2e`` baseline encoder: the 3D-ResNet18 backbone trained end to end by the RL loss.

``trainable=True`` tells the harness to store uint8 frames in the rollout and hand the encoder to the
algorithm, which runs encoder -> ``head.reduce`` -> head networks and back-propagates into the encoder.

``norm`` defaults to ``"group"``: with BatchNorm, PPO would collect rollouts in one mode (eval: running
statistics, or train: statistics of the 10 env clips of a step) and compute the new log-probabilities in
another (train: statistics of a 128-clip minibatch), so the same clip would give different actions and
the PPO ratio and KL would measure normalisation noise, not policy change; the running statistics would
also drift as the encoder learns. GroupNorm is per sample, so train and eval, any batch size, agree.
Pass ``norm: batch`` to get the torchvision layout exactly.
"""

from __future__ import annotations

from typing import Any

from torch import nn

from offenc_bench import EncoderSpec, hookimpl
from offenc_bench_plugins.encoders.backbones.resnet3d import build_resnet3d

#: This plugin's defaults (below presets and the suite's options).
DEFAULTS = {"norm": "group"}


def build(**options: Any) -> nn.Module:
    """A He-initialised 3D-ResNet18 (GroupNorm by default) for end-to-end RL training."""
    return build_resnet3d(options, DEFAULTS)


@hookimpl
def register_encoders(register):
    register(
        EncoderSpec(
            name="e2e",
            build=build,
            description="3D-ResNet18 (GroupNorm) trained end to end by the RL loss: the unfrozen baseline",
            trainable=True,
        )
    )
