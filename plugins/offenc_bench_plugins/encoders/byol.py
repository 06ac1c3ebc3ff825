"""The ``byol`` encoder: Bootstrap Your Own Latent (Grill et al. 2020) with temporal persistency.

Pretraining (``sampling="pair"``): a batch holds ``clips`` and ``positives``, two clips of the same
video at different times (Feichtenhofer et al. 2021)::

    online:  z = encoder(clips).proj        (the backbone and its proj MLP are BYOL's encoder + projector:
                                             Linear(C, C) -> BatchNorm1d -> ReLU -> Linear(C, D), the
                                             standard BYOL projector; ``proj_norm: none`` drops the BN)
             p = predictor(z)               Linear(D, H) -> BatchNorm1d -> ReLU -> Linear(H, D)
    target:  z' = target(positives).proj    no gradient; target = EMA of encoder (backbone + projector)
    loss   = || p/|p| - z'/|z'| ||^2 = 2 - 2 cos(p, z')

With ``symmetric`` (default, as in the paper) the clips swap roles too and the loss is the mean over
both directions (so it lies in [0, 4]; 0 is perfect agreement). After every optimizer step the target
moves towards the online encoder with ``momentum``. Only the online encoder is exported; ``proj`` is
the projector output ``z``. The logged ``proj_std`` is the mean per-dimension standard deviation of the
normalised ``z`` over the batch: about ``1/sqrt(D)`` for well-spread features, 0 when they collapse to
one point, the failure BYOL's predictor and EMA target exist to prevent.

Normalisation: ``norm`` defaults to ``"batch"`` (torchvision layout). BYOL has no negatives, so there is
nothing for batch statistics to leak to; BatchNorm in the projector (``proj_norm: batch``, the default
since 2026-12-24; a checkpoint written before loads without it) and the predictor helps keep the features
from collapsing at the small batches of a CPU run: without it the top principal component of the
published head board's ``proj`` held 75% of its variance. ``norm: group`` also works (Richemond et al. 2020).

Horizontal flips are off (``hflip=False``): the two clips are augmented independently, and an encoder
taught that a flipped clip is the same clip cannot tell a left curve from a right one.

Build options: ``checkpoint`` (a byol checkpoint; options not given default to its) and the backbone
options of :mod:`offenc_bench_plugins.encoders.backbones.resnet3d`. Scheme options: :data:`SCHEME_DEFAULTS`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from offenc_bench import EncoderSpec, hookimpl
from offenc_bench.plugin_utils import (
    Option,
    PretrainScheme,
    ema_copy,
    ema_update,
    flag_option,
    int_option,
    load_pretrained,
    number_option,
    validate_options,
)
from offenc_bench_plugins.encoders.backbones.resnet3d import build_resnet3d, feature_shapes

NAME = "byol"

#: Backbone defaults of this plugin (below presets and the suite's options).
DEFAULTS: dict[str, Any] = {"norm": "batch", "proj_norm": "batch"}
#: What a checkpoint written before the projector had BatchNorm (its options lack ``proj_norm``) was.
LEGACY_PROJ_NORM = "none"

#: Scheme options: EMA momentum of the target (the paper's 0.996 suits long runs; 0.99 keeps up in a
#: short one), the predictor's hidden width (the paper's 4096 for D = 256; 4 x D here), and the
#: symmetric loss.
SCHEME_OPTIONS: dict[str, Option] = {
    "momentum": number_option(0.99, 0, 1),
    "predictor_hidden": int_option(512, 1),
    "symmetric": flag_option(True),
}
SCHEME_DEFAULTS: dict[str, Any] = {name: option.default for name, option in SCHEME_OPTIONS.items()}


def normalized_mse(predictions: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Per-row ``|| p/|p| - t/|t| ||^2 = 2 - 2 cos(p, t)`` in float32, shape (B,)."""
    p = F.normalize(predictions.float(), dim=1)
    t = F.normalize(targets.float(), dim=1)
    return (p - t).pow(2).sum(dim=1)


def resolve_scheme_options(options: Mapping[str, Any]) -> dict[str, Any]:
    """Validate BYOL's scheme options against :data:`SCHEME_OPTIONS`; errors name the option and the range."""
    return validate_options(NAME, SCHEME_OPTIONS, options)


class BYOLObjective(nn.Module):
    """The BYOL loss module (a ``PretrainObjective``): online encoder + predictor, EMA target."""

    def __init__(self, encoder: nn.Module, options: Mapping[str, Any]) -> None:
        super().__init__()
        resolved = resolve_scheme_options(options)
        self.encoder = encoder
        self.target = ema_copy(encoder)
        self.momentum = float(resolved["momentum"])
        self.symmetric: bool = resolved["symmetric"]
        dim, hidden = feature_shapes(encoder, 32)["proj"][0], resolved["predictor_hidden"]
        self.predictor = nn.Sequential(
            nn.Linear(dim, hidden), nn.BatchNorm1d(hidden), nn.ReLU(inplace=True), nn.Linear(hidden, dim)
        )

    def forward(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        clips, positives = batch["clips"], batch["positives"]
        if clips.shape != positives.shape:
            raise ValueError(
                f"byol expects batch['clips'] and batch['positives'] of one shape (B, 3, T, H, W), got "
                f"{tuple(clips.shape)} and {tuple(positives.shape)}"
            )
        online = torch.cat([clips, positives]) if self.symmetric else clips
        z = self.encoder(online)["proj"]
        predictions = self.predictor(z)
        with torch.no_grad():
            targets = self.target(torch.cat([positives, clips]) if self.symmetric else positives)["proj"]
        loss = normalized_mse(predictions, targets).mean()
        with torch.no_grad():
            spread = F.normalize(z.float(), dim=1).std(dim=0).mean()
        return loss, {"proj_std": float(spread)}

    def after_step(self, step: int) -> None:
        """Move the target towards the online encoder."""
        ema_update(self.target, self.encoder, self.momentum)


def build_objective(encoder: nn.Module, options: Mapping[str, Any]) -> BYOLObjective:
    """The BYOL ``PretrainObjective`` for an encoder made by :func:`build`."""
    return BYOLObjective(encoder, options)


def build(checkpoint: Any = None, **options: Any) -> nn.Module:
    """A 3D-ResNet18 (BatchNorm by default); with ``checkpoint=PATH`` the weights of a byol checkpoint."""
    def make(given: Mapping[str, Any], saved: Mapping[str, Any]) -> nn.Module:
        legacy = {"proj_norm": LEGACY_PROJ_NORM} if saved and "proj_norm" not in saved else {}
        return build_resnet3d(given, {**DEFAULTS, **legacy, **saved})

    return load_pretrained(checkpoint, NAME, options, make)


@hookimpl
def register_encoders(register):
    register(
        EncoderSpec(
            name=NAME,
            build=build,
            description="3D-ResNet18 pretrained by BYOL (predictor, EMA target, normalised MSE, temporal persistency)",
            pretrain=PretrainScheme(
                sampling="pair", build_objective=build_objective, defaults=SCHEME_DEFAULTS, hflip=False
            ),
        )
    )
