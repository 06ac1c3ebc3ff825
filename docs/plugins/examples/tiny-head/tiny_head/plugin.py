"""The ``max1d_s`` and ``max1d_xl`` heads: ``fmap`` max-pooled over (T', H', W'), then an MLP.

A head has two parts (``offenc_bench.contracts.HeadSpec``):

* ``reduce(taps)``: parameter-free, run once per env step on the frozen encoder's taps; it reads only
  its own tap (``HeadSpec.tap``, here ``"fmap"`` ``(B, C, T', H', W')``) and returns ``(B, C)``. The
  rollout stores these reduced features, never frames.
* ``build(feature_shape, output_dim)``: the trainable network ``(B, *feature_shape) -> (B, output_dim)``,
  called once for the actor (``output_dim`` = what its action distribution needs, 2 for ppo's mean and
  log-std of the steering) and once for the critic (``output_dim`` = 1). It ends in an ``nn.Linear``,
  which an algorithm may re-draw at its own init gain.

Heads take no options: each size is its own name (``_s``, ``_xl``), as for the built-in heads.
"""

from __future__ import annotations

from functools import partial

import torch
from torch import nn

from offenc_bench import HeadSpec, hookimpl
from offenc_bench.plugin_utils import FeatureTaps

#: Hidden layer sizes of each head size.
SIZES: dict[str, tuple[int, ...]] = {"s": (64,), "xl": (256, 64)}

#: Scale of the output layer's init: the first policy's mean steering is ~0 whatever the features.
OUTPUT_GAIN = 0.01


def reduce(taps: FeatureTaps) -> torch.Tensor:
    """``fmap`` ``(B, C, T', H', W')`` -> ``(B, C)``: the strongest response of each channel anywhere."""
    fmap = taps["fmap"]
    if fmap.dim() != 5:
        raise ValueError(f"max1d reads the 'fmap' tap (B, C, T', H', W'), got shape {tuple(fmap.shape)}")
    return fmap.float().amax(dim=(2, 3, 4))


class MaxHead(nn.Module):
    """An MLP on the reduced features: Linear + ReLU per hidden size, then a linear output layer."""

    def __init__(self, feature_shape: tuple[int, ...], output_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        if len(feature_shape) != 1:
            raise ValueError(f"max1d needs a feature vector (C,), got feature shape {tuple(feature_shape)}")
        layers: list[nn.Module] = []
        width = feature_shape[0]
        for size in hidden:
            layers += [nn.Linear(width, size), nn.ReLU()]
            width = size
        layers.append(nn.Linear(width, output_dim))
        self.net = nn.Sequential(*layers)
        for layer in self.net:
            if isinstance(layer, nn.Linear):
                nn.init.kaiming_normal_(layer.weight, nonlinearity="relu")
                nn.init.zeros_(layer.bias)
        with torch.no_grad():
            self.net[-1].weight.mul_(OUTPUT_GAIN)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)


def build(feature_shape: tuple[int, ...], output_dim: int, *, size: str) -> MaxHead:
    """``HeadSpec.build`` for one size of :data:`SIZES`."""
    return MaxHead(tuple(feature_shape), output_dim, SIZES[size])


@hookimpl
def register_heads(register) -> None:
    for size, hidden in SIZES.items():
        register(HeadSpec(
            name=f"max1d_{size}",
            reduce=reduce,
            build=partial(build, size=size),  # a partial of a module-level function pickles, a lambda not
            description=f"fmap max-pooled over time and space -> MLP {'/'.join(map(str, hidden))}",
            tap="fmap",
        ))
