"""Shared builders for the head networks (not a plugin): the size table, MLP and conv stacks, He init.

A head network maps reduced features ``(B, *feature_shape)`` to ``(B, output_dim)``. Hidden layers are
ReLU with He-normal (``kaiming_normal_``, fan_in) weights and zero biases, as in the paper. The output
layer is linear; its He-normal weights (gain 1) are scaled by ``output_gain``, 0.01 by default: the
usual PPO choice for the policy (Andrychowicz et al. 2021; RLlib's ``normc_initializer(0.01)`` logits
layer), so the initial policy mean and log-std are ~their biases whatever the features and the first
updates are not dominated by large random actions. The head cannot tell actor from critic (``build`` gets
only ``feature_shape`` and ``output_dim``), so the critic's gain is the algorithm's: the ``ppo`` plugin
re-draws the critic's output layer the same way with gain 1 (the paper's; RLlib's value branch), see its
``critic_output_gain`` option and :class:`offenc_bench.rl.networks.HeadModel`'s ``output_gain``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import nn

from offenc_bench.plugin_utils import check_value, choice_option

#: Layer sizes of every head size. ``xl`` is the paper's table; ``s`` is our smaller CPU version.
#: ``conv`` is used only by ``avg2d`` (Conv2d kernel 2, stride 1, each followed by ReLU).
HEAD_SIZES: dict[str, dict[str, tuple[int, ...]]] = {
    "s": {"conv": (256, 128), "fc": (200, 50)},
    "xl": {"conv": (1024, 512), "fc": (400, 100)},
}

#: Default scale of the output layer's init: the actor's (see the module docstring).
OUTPUT_GAIN = 0.01


def he_init(module: nn.Module, output_gain: float = OUTPUT_GAIN) -> None:
    """He-normal init of every Conv2d/Linear in ``module``; the last Linear is the linear output layer."""
    layers = [m for m in module.modules() if isinstance(m, nn.Conv2d | nn.Linear)]
    for layer in layers[:-1]:
        nn.init.kaiming_normal_(layer.weight, nonlinearity="relu")
        nn.init.zeros_(layer.bias)
    out = layers[-1]
    nn.init.kaiming_normal_(out.weight, nonlinearity="linear")
    with torch.no_grad():
        out.weight.mul_(output_gain)
    nn.init.zeros_(out.bias)


def mlp(in_dim: int, hidden: Sequence[int], output_dim: int) -> nn.Sequential:
    """Linear + ReLU for each hidden size, then a linear output layer."""
    layers: list[nn.Module] = []
    for size in hidden:
        layers += [nn.Linear(in_dim, size), nn.ReLU()]
        in_dim = size
    layers.append(nn.Linear(in_dim, output_dim))
    return nn.Sequential(*layers)


def conv_stack(in_ch: int, channels: Sequence[int]) -> nn.Sequential:
    """Conv2d(kernel 2, stride 1) + ReLU for each channel count, then flatten."""
    layers: list[nn.Module] = []
    for ch in channels:
        layers += [nn.Conv2d(in_ch, ch, kernel_size=2, stride=1), nn.ReLU()]
        in_ch = ch
    layers.append(nn.Flatten())
    return nn.Sequential(*layers)


class HeadNetwork(nn.Module):
    """``body`` (conv stack or nothing) then an MLP; checks the input shape for a clear error."""

    def __init__(self, feature_shape: tuple[int, ...], body: nn.Module, fc: nn.Module) -> None:
        super().__init__()
        self.feature_shape = tuple(feature_shape)
        self.body = body
        self.fc = fc

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if tuple(x.shape[1:]) != self.feature_shape:
            raise ValueError(f"head built for features {self.feature_shape}, got input {tuple(x.shape)}")
        return self.fc(self.body(x))


def _size(size: str) -> Mapping[str, tuple[int, ...]]:
    check_value("head", "size", choice_option("s", sorted(HEAD_SIZES)), size)
    return HEAD_SIZES[size]


def build_fc_head(
    feature_shape: tuple[int, ...], output_dim: int, *, size: str, output_gain: float = OUTPUT_GAIN
) -> HeadNetwork:
    """FC layers of ``size`` on a feature vector ``(D,)`` (``pro1d``, ``avg1d``)."""
    if len(feature_shape) != 1:
        raise ValueError(f"this head needs a feature vector (D,), got feature shape {tuple(feature_shape)}")
    net = HeadNetwork(feature_shape, nn.Identity(), mlp(feature_shape[0], _size(size)["fc"], output_dim))
    he_init(net, output_gain)
    return net


def build_conv_head(
    feature_shape: tuple[int, ...], output_dim: int, *, size: str, output_gain: float = OUTPUT_GAIN
) -> HeadNetwork:
    """Two Conv2d(k 2, s 1) of ``size`` on a map ``(C, H, W)``, flatten, then its FC layers (``avg2d``)."""
    if len(feature_shape) != 3:
        raise ValueError(f"avg2d needs a feature map (C, H, W), got feature shape {tuple(feature_shape)}")
    channels = _size(size)["conv"]
    c, h, w = feature_shape
    need = len(channels) + 1  # each 2x2 conv with stride 1 removes one row and one column
    if h < need or w < need:
        raise ValueError(
            f"avg2d's feature map is too small: {h}x{w} (H'xW'), its {len(channels)} 2x2 convs need at least "
            f"{need}x{need}. Use a bigger image_size, or an encoder with fewer spatial strides "
            f"(for resnet3d: maxpool false), or the avg1d/pro1d heads"
        )
    flat = channels[-1] * (h - len(channels)) * (w - len(channels))
    net = HeadNetwork(feature_shape, conv_stack(c, channels), mlp(flat, _size(size)["fc"], output_dim))
    he_init(net, output_gain)
    return net


def tap(taps: Mapping[str, torch.Tensor], name: str, ndim: int) -> torch.Tensor:
    """``taps[name]`` checked to have ``ndim`` dims (batch included), with an error naming the contract."""
    if name not in taps:
        got = sorted(taps)
        raise ValueError(f"encoder output has no {name!r} tap (got {got}); encoders return fmap and proj")
    t = taps[name]
    if t.dim() != ndim:
        shape = tuple(t.shape)
        raise ValueError(f"encoder tap {name!r} should have {ndim} dims (batch first), got shape {shape}")
    return t

