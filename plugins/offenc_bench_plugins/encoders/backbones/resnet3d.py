"""The shared 3D-ResNet18 video backbone (torchvision ``r3d_18`` layout, plain torch).

Every ResNet-based encoder plugin (``random``, ``e2e`` and the pretraining schemes) builds its module here
with :func:`build_resnet3d`, so they differ only in how the weights are obtained. This module is not itself
a plugin.

Layout (``w`` = ``width``)::

    normalise (Kinetics-400 mean/std, inside the module so an exported file is self-contained)
    stem     Conv3d(3, w, k=(3,7,7), s=(1,2,2), p=(1,3,3)) + norm + ReLU   [+ MaxPool3d (1,3,3) s (1,2,2)]
    stage 1  2 x BasicBlock(w),   stride 1
    stage 2  2 x BasicBlock(2w),  stride 2 (time too)
    stage 3  2 x BasicBlock(4w),  stride 2
    stage 4  2 x BasicBlock(8w),  stride 2                              -> fmap (8w, T', H', W')
    [out     Conv3d 1x1x1 to ``out_channels`` + norm + ReLU]              -> fmap (out_channels, ...)
    proj     global average of fmap -> Linear(C, C) [+ BatchNorm1d] -> ReLU -> Linear(C, proj_dim)
                                                                                      -> proj (proj_dim,)
             (the projector MoCo and BYOL train; schemes that train none drop it: fmap only)

With T = 4 the time axis goes 4 -> 4 -> 2 -> 1 -> 1. At 128 px: ``width=64`` gives fmap (512, 1, 8, 8);
the ``paper`` preset (max-pool + 2048 output channels) gives (2048, 1, 4, 4), the paper's (4, 4, 2048).

Options (all validated; an unknown option or a bad value raises ``ValueError`` naming it and what is allowed):

- ``preset`` (default ``None``): ``"paper"`` = width 64, maxpool true, out_channels 2048, proj_dim 2048
  (the paper's "2048 features from the projection layer"); options given explicitly override the
  preset's fields.
- ``width`` (64): base channels; 64 is the standard r3d_18, CPU tests use 8-16.
- ``maxpool`` (false): stem max-pool (1,3,3) stride (1,2,2); halves H' and W', keeps time.
- ``out_channels`` (``None``): 1x1x1 conv (+ norm + ReLU) of fmap to this many channels; ``None`` keeps
  ``8 * width``.
- ``proj_dim`` (128): size of the ``proj`` vector (MoCo v2's projection size).
- ``proj_norm`` (``"none"``): ``"batch"`` puts a BatchNorm1d after the projector's hidden layer, as
  BYOL's and SimCLR's projectors have (the ``byol`` plugin's default); ``"none"`` is MoCo v2's MLP.
- ``norm`` (the plugin's default: ``random`` batch, ``e2e`` group): ``"batch"`` (BatchNorm3d) or
  ``"group"`` (GroupNorm, per sample: see :func:`group_count`).
- ``seed`` (0): seed of the He init, drawn from its own generator so the global RNG is untouched;
  ``None`` draws from torch's global RNG instead (then the caller's ``torch.manual_seed`` decides).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from offenc_bench.plugin_utils import (
    Option,
    check_value,
    choice_option,
    flag_option,
    int_option,
    unknown_option,
    validate_options,
)

#: Kinetics-400 RGB statistics (the dataset r3d_18 is usually trained on); clips arrive in [0, 1].
KINETICS_MEAN = (0.43216, 0.394666, 0.37645)
KINETICS_STD = (0.22803, 0.22145, 0.216989)

#: Built-in defaults; a plugin may override some (``e2e`` uses GroupNorm), then a preset, then the user.
DEFAULTS: dict[str, Any] = {
    "width": 64,
    "maxpool": False,
    "out_channels": None,
    "proj_dim": 128,
    "proj_norm": "none",
    "norm": "batch",
    "seed": 0,
}

#: Named option sets; options given explicitly override a preset's fields.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {"width": 64, "maxpool": True, "out_channels": 2048, "proj_dim": 2048},
}

NORMS = ("batch", "group")
PROJ_NORMS = ("none", "batch")
OPTIONS = ("preset", *DEFAULTS)

#: What each backbone option allows (the defaults are :data:`DEFAULTS`, below a plugin's and a preset's).
TABLE: dict[str, Option] = {
    # upper bounds far above the paper's (width 64, 2048 channels), so that a checkpoint or suite declaring
    # width 100000 is refused before anything is allocated
    "width": int_option(DEFAULTS["width"], 1, 1024),
    "maxpool": flag_option(DEFAULTS["maxpool"]),
    "out_channels": int_option(DEFAULTS["out_channels"], 1, 16384, nullable=True),
    "proj_dim": int_option(DEFAULTS["proj_dim"], 1, 16384),
    "proj_norm": choice_option(DEFAULTS["proj_norm"], PROJ_NORMS),
    "norm": choice_option(DEFAULTS["norm"], NORMS),
    "seed": int_option(DEFAULTS["seed"], nullable=True),
}


def resolve_options(options: Mapping[str, Any], defaults: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Validate ``options`` and merge them as built-in defaults < ``defaults`` < preset < ``options``.

    Returns the complete option dict (without ``preset``), which is what a result should record.
    """
    for name in options:
        if name not in OPTIONS:
            raise ValueError(unknown_option("encoder", name, OPTIONS))
    resolved = {**DEFAULTS, **(defaults or {})}
    preset = check_value("encoder", "preset", choice_option(None, sorted(PRESETS), nullable=True),
                         options.get("preset"))
    if preset is not None:
        resolved.update(PRESETS[preset])
    return validate_options("encoder", TABLE, {k: v for k, v in options.items() if k != "preset"}, resolved)


def group_count(channels: int) -> int:
    """GroupNorm groups: 32 as in Wu & He (2018), fewer for narrow layers so a group holds >= 4 channels."""
    return math.gcd(channels, min(32, max(1, channels // 4)))


def make_norm(kind: str, channels: int) -> nn.Module:
    """BatchNorm3d or GroupNorm over ``channels``."""
    if kind == "batch":
        return nn.BatchNorm3d(channels)
    return nn.GroupNorm(group_count(channels), channels)


class Normalize(nn.Module):
    """``(x - mean) / std`` per RGB channel, with constants as (non-persistent) buffers."""

    def __init__(
        self, mean: tuple[float, ...] = KINETICS_MEAN, std: tuple[float, ...] = KINETICS_STD
    ) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


class BasicBlock3d(nn.Module):
    """Two 3x3x3 convs with a residual; a 1x1x1 conv + norm on the shortcut when the shape changes."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, norm: str) -> None:
        super().__init__()
        self.conv1 = nn.Conv3d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)
        self.norm1 = make_norm(norm, out_ch)
        self.conv2 = nn.Conv3d(out_ch, out_ch, 3, padding=1, bias=False)
        self.norm2 = make_norm(norm, out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module = nn.Identity()
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(
                nn.Conv3d(in_ch, out_ch, 1, stride=stride, bias=False), make_norm(norm, out_ch)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        return self.relu(out + self.downsample(x))


class ResNet3d(nn.Module):
    """3D-ResNet18 encoder: clips ``(B, 3, T, H, W)`` in [0, 1] -> ``{"fmap", "proj"}`` (``{"fmap"}`` after
    :meth:`drop_projection`).

    Build it through :func:`build_resnet3d`, which validates options and initialises the weights.
    ``self.options`` holds the resolved options.
    """

    def __init__(self, width: int, maxpool: bool, out_channels: int | None, proj_dim: int, norm: str,
                 proj_norm: str = "none") -> None:
        super().__init__()
        self.normalize = Normalize()
        stem: list[nn.Module] = [
            nn.Conv3d(3, width, (3, 7, 7), stride=(1, 2, 2), padding=(1, 3, 3), bias=False),
            make_norm(norm, width),
            nn.ReLU(inplace=True),
        ]
        if maxpool:
            # Spatial only: pooling frames together before any temporal conv would only lose information.
            stem.append(nn.MaxPool3d((1, 3, 3), stride=(1, 2, 2), padding=(0, 1, 1)))
        self.stem = nn.Sequential(*stem)
        stages, in_ch = [], width
        for i, stride in enumerate((1, 2, 2, 2)):
            ch = width * 2**i
            stages.append(nn.Sequential(BasicBlock3d(in_ch, ch, stride, norm), BasicBlock3d(ch, ch, 1, norm)))
            in_ch = ch
        self.stages = nn.Sequential(*stages)
        self.out: nn.Module = nn.Identity()
        if out_channels is not None:
            self.out = nn.Sequential(
                nn.Conv3d(in_ch, out_channels, 1, bias=False),
                make_norm(norm, out_channels),
                nn.ReLU(inplace=True),
            )
            in_ch = out_channels
        self.fmap_channels = in_ch
        hidden: list[nn.Module] = [nn.Linear(in_ch, in_ch)]
        if proj_norm == "batch":
            hidden.append(nn.BatchNorm1d(in_ch))
        self.proj: nn.Module | None = nn.Sequential(*hidden, nn.ReLU(inplace=True), nn.Linear(in_ch, proj_dim))
        self.options: dict[str, Any] = {}

    def drop_projection(self) -> None:
        """Remove the projection MLP: for schemes that train none (DPC, YOLOPv2), whose ``proj`` would be
        an untrained random map. The encoder then returns ``fmap`` only, and ``proj`` heads refuse it."""
        self.proj = None
        self.options.pop("proj_dim", None)
        self.options.pop("proj_norm", None)

    def forward(self, clips: torch.Tensor) -> dict[str, torch.Tensor]:
        if clips.dim() != 5 or clips.shape[1] != 3:
            raise ValueError(f"expected clips (B, 3, T, H, W), got shape {tuple(clips.shape)}")
        if not clips.is_floating_point():
            raise ValueError(f"expected float clips in [0, 1], got dtype {clips.dtype} (divide uint8 by 255)")
        fmap = self.out(self.stages(self.stem(self.normalize(clips))))
        if self.proj is None:
            return {"fmap": fmap}
        return {"fmap": fmap, "proj": self.proj(fmap.mean(dim=(2, 3, 4)))}


def init_weights(module: nn.Module, generator: torch.Generator | None = None) -> None:
    """He-normal (fan_in) convs and hidden linears, norms to identity, zero biases, linear output layer.

    fan_in keeps the forward activation variance, which is what a frozen random encoder needs.
    """
    linears = [m for m in module.modules() if isinstance(m, nn.Linear)]
    for m in module.modules():
        if isinstance(m, nn.Conv3d | nn.Linear):
            last = bool(linears) and m is linears[-1]
            nn.init.kaiming_normal_(m.weight, nonlinearity="linear" if last else "relu", generator=generator)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm3d | nn.GroupNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def build_resnet3d(
    options: Mapping[str, Any] | None = None, defaults: Mapping[str, Any] | None = None
) -> ResNet3d:
    """Validate options (see the module docstring), build the backbone and He-initialise it.

    Args:
        options: the suite's encoder options.
        defaults: the calling plugin's defaults, applied below presets and options.
    """
    resolved = resolve_options(options or {}, defaults)
    seed = resolved["seed"]
    # torch's layer constructors draw their default init from the global RNG; with a seed, restore it
    # afterwards so building an encoder does not shift the run's other random streams.
    with torch.random.fork_rng(devices=[], enabled=seed is not None):
        model = ResNet3d(
            width=resolved["width"],
            maxpool=resolved["maxpool"],
            out_channels=resolved["out_channels"],
            proj_dim=resolved["proj_dim"],
            norm=resolved["norm"],
            proj_norm=resolved["proj_norm"],
        )
    init_weights(model, None if seed is None else torch.Generator().manual_seed(seed))
    model.options = resolved
    return model


def build_without_projection(
    scheme: str, options: Mapping[str, Any], defaults: Mapping[str, Any], saved: Mapping[str, Any] | None = None
) -> ResNet3d:
    """The backbone of a scheme that trains no projection (DPC's aggregator, YOLOPv2's and the oracle's task
    heads): ``fmap`` only, so the ``pro1d`` heads are refused on it; ``saved`` (a checkpoint's options)
    sits below the plugin's ``defaults``. A ``proj_dim`` option is an error that says why."""
    if "proj_dim" in options:
        raise ValueError(f"{scheme} has no option 'proj_dim': it trains no projection, so it has no proj tap; "
                         "set 'out_channels' to change fmap's C")
    backbone = build_resnet3d(options, {**defaults, **(saved or {})})
    backbone.drop_projection()  # an untrained random MLP would only add noise
    return backbone


def feature_shapes(
    module: nn.Module, image_size: int | tuple[int, int], frames: int = 4
) -> dict[str, tuple[int, ...]]:
    """Per-sample shapes of every tap, found by one forward pass of a zero clip (batch 1).

    Works for any encoder module (not only :class:`ResNet3d`). The module is run in eval mode so that
    BatchNorm running statistics are not touched, then put back in its previous mode.
    """
    h, w = (image_size, image_size) if isinstance(image_size, int) else image_size
    param = next(module.parameters(), None)
    device = param.device if param is not None else torch.device("cpu")
    was_training = module.training
    module.eval()
    try:
        with torch.no_grad():
            taps = module(torch.zeros(1, 3, frames, h, w, device=device))
    finally:
        module.train(was_training)
    return {name: tuple(t.shape[1:]) for name, t in taps.items()}
