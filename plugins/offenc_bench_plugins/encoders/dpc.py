"""The ``dpc`` encoder: Dense Predictive Coding (Han, Xie & Zisserman 2019) on the 3D-ResNet18 backbone.

Pretraining (``sampling="sequence"``): a batch holds ``blocks (B, N, 3, T, H, W)``, N consecutive
non-overlapping 4-frame clips of one video per item. Shapes, with ``k = pred_steps``::

    each block  -> backbone (3D-ResNet18)  fmap (C, T', H', W') -> mean over T'     z_i  (C, H', W')
    z_1..z_{N-k} -> ConvGRU (``gru_kernel`` 1 or 3)                                  c    (C, H', W')
    roll-out, k times:  p = predictor(c) (1x1 conv, ReLU, 1x1 conv);  c = GRU(relu(p), c)
                                                          predictions  (B, k, C, H', W')
    dense InfoNCE: every predicted (item, step, position) feature must pick its own true feature
    z_{N-k+j}[:, y, x] among all B * k * H' * W' true features (other positions of the same block,
    other blocks, other videos are the negatives); score matrix (B k H' W', B k H' W').

Scores are cosine similarities over ``temperature`` (``normalize: true``, the default, as in the
authors' follow-up MemDPC: the logits stay within +-1/temperature whatever the feature scale);
``normalize: false, temperature: 1.0`` gives the 2019 paper's raw dot product (on the tiny test data
both learn alike). Everything is plain torch
and runs on CPU (the reference code is CUDA-only). The horizontal flip is allowed (``hflip=True``, as
in the reference code) provided the sampler flips all blocks of a sequence together; so must every other
augmentation be consistent across the N blocks, or the future is not predictable from the past.

The RL-facing module (what ``build`` returns) is :class:`DPCEncoder`: the backbone plus the ConvGRU.
With ``taps: backbone`` (default) ``fmap`` is the backbone's last stage ``(C, T', H', W')``, which is
the feature the dense InfoNCE shapes; with ``taps: context`` it is the ConvGRU state after one step on
the clip, ``(C, 1, H', W')``. There is no ``proj`` tap: DPC trains no projection head, so the backbone's
projection MLP is dropped rather than left random, and a pooling of ``fmap`` would only copy what the
``avg1d`` heads read; the ``pro1d`` heads are refused on ``dpc`` (the paper's DPC rows use the map too). The paper's DPC
actor-critic input is (8, 8, 128): ``preset: paper`` here means width 64, no stem max-pool and a 1x1x1
projection to 128 channels, which gives ``fmap (128, 1, 8, 8)`` at 128 px (``width: 16`` alone gives
the same shape with a narrower network).

Build options: ``checkpoint`` (a dpc file written by the shared pretraining loop; options not given
default to the checkpoint's, and ``taps`` may differ from the one it was trained with), ``taps``
(``backbone`` | ``context``), ``gru_kernel`` (1 as in the reference, or 3), ``preset`` (``paper``) and
the backbone options of :mod:`offenc_bench_plugins.encoders.backbones.resnet3d` except ``proj_dim`` (``norm``
defaults to ``batch``, as in the reference).
Scheme options (:data:`SCHEME_DEFAULTS`): ``blocks`` (N the sampler draws), ``pred_steps`` (k),
``temperature``, ``normalize``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from offenc_bench import EncoderSpec, hookimpl
from offenc_bench.plugin_utils import (
    Option,
    PretrainScheme,
    check_value,
    choice_option,
    flag_option,
    int_option,
    load_pretrained,
    number_option,
    validate_options,
)
from offenc_bench_plugins.encoders.backbones.convgru import ConvGRU
from offenc_bench_plugins.encoders.backbones.resnet3d import ResNet3d, build_resnet3d

NAME = "dpc"

#: Backbone defaults of this plugin (below presets and the suite's options).
DEFAULTS: dict[str, Any] = {"norm": "batch"}

#: DPC's own presets; ``paper`` reaches the paper's DPC shape (8, 8, 128) at 128 px.
PRESETS: dict[str, dict[str, Any]] = {"paper": {"width": 64, "maxpool": False, "out_channels": 128}}

#: Options of the DPC module itself (the rest go to the backbone; ``proj_dim`` does not apply).
TAPS = ("backbone", "context")
ENCODER_OPTIONS: dict[str, Option] = {
    "taps": choice_option("backbone", TAPS),
    "gru_kernel": int_option(1, 1, odd=True, note="(1 or 3)"),
}
ENCODER_DEFAULTS: dict[str, Any] = {name: option.default for name, option in ENCODER_OPTIONS.items()}

#: Scheme options the shared pretraining loop resolves and passes to :func:`build_objective`.
#: ``blocks`` is N, the number of consecutive clips the sequence sampler draws per item (the paper: 8).
SCHEME_OPTIONS: dict[str, Option] = {
    "blocks": int_option(8, 1),
    "pred_steps": int_option(3, 1),
    "temperature": number_option(0.1, above=0),
    "normalize": flag_option(True),
}
SCHEME_DEFAULTS: dict[str, Any] = {name: option.default for name, option in SCHEME_OPTIONS.items()}


class DPCEncoder(nn.Module):
    """The RL-facing DPC module: clips ``(B, 3, T, H, W)`` -> ``{"fmap"}`` (see the module doc).

    Attributes:
        backbone: the 3D-ResNet18 (its projection MLP dropped).
        aggregator: the ConvGRU over block features, trained by the DPC objective.
        taps: ``"backbone"`` or ``"context"``: which map ``fmap`` is.
        options: the resolved options that determine the weights (backbone and ``gru_kernel``; not
            ``taps``), recorded in checkpoints and compared when one is loaded.
    """

    def __init__(self, backbone: ResNet3d, taps: str, gru_kernel: int) -> None:
        super().__init__()
        backbone.drop_projection()  # DPC trains no projection head; see the module docstring
        self.backbone = backbone
        self.channels = backbone.fmap_channels
        self.aggregator = ConvGRU(self.channels, self.channels, gru_kernel)
        self.taps = taps
        # Only what determines the weights: `taps` picks an output and may differ from the checkpoint's.
        self.options: dict[str, Any] = {**backbone.options, "gru_kernel": gru_kernel}

    def block_features(self, clips: torch.Tensor) -> torch.Tensor:
        """One feature map per clip: the backbone fmap averaged over time, ``(B, C, H', W')``."""
        return self.backbone(clips)["fmap"].mean(dim=2)

    def forward(self, clips: torch.Tensor) -> dict[str, torch.Tensor]:
        if self.taps == "context":
            fmap = self.aggregator(self.block_features(clips).unsqueeze(1)).unsqueeze(2)
        else:
            fmap = self.backbone(clips)["fmap"]
        return {"fmap": fmap}


@dataclass
class DPCOutputs:
    """What one DPC forward computes (in the autocast dtype when one is active).

    Attributes:
        features: true block features ``(B, N, C, H', W')``.
        context: the ConvGRU state after the first ``N - k`` blocks, ``(B, C, H', W')``.
        predictions: the predicted features of the last ``k`` blocks, ``(B, k, C, H', W')``.
    """

    features: torch.Tensor
    context: torch.Tensor
    predictions: torch.Tensor


def dense_infonce(
    predictions: torch.Tensor, targets: torch.Tensor, temperature: float, normalize: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """DPC's dense InfoNCE of ``predictions`` against ``targets``, both ``(B, k, C, H, W)``.

    Every (item, step, y, x) is one query and one key, flattened in that order to ``P = B k H W`` rows;
    ``score[i, j] = <pred_i, target_j> / temperature`` (after L2 normalisation over C when
    ``normalize``), and the loss is the cross-entropy of each row against its own index (the diagonal).

    Returns:
        the mean loss and the ``(P, P)`` score matrix.
    """
    if predictions.shape != targets.shape or predictions.dim() != 5:
        raise ValueError(
            f"dense_infonce needs predictions and targets of the same shape (B, k, C, H, W), got "
            f"{tuple(predictions.shape)} and {tuple(targets.shape)}"
        )
    channels = predictions.shape[2]
    # float32 whatever autocast chose: unnormalised dot products overflow half precision.
    queries = predictions.float().permute(0, 1, 3, 4, 2).reshape(-1, channels)
    keys = targets.float().permute(0, 1, 3, 4, 2).reshape(-1, channels)
    if normalize:
        queries, keys = F.normalize(queries, dim=1), F.normalize(keys, dim=1)
    score = queries @ keys.t() / temperature
    labels = torch.arange(score.shape[0], device=score.device)
    return F.cross_entropy(score, labels), score


def resolve_scheme_options(options: Mapping[str, Any]) -> dict[str, Any]:
    """Validate DPC's scheme options against :data:`SCHEME_OPTIONS`; errors name the option and the fix."""
    resolved = validate_options(NAME, SCHEME_OPTIONS, options)
    if resolved["blocks"] <= resolved["pred_steps"]:
        raise ValueError(
            f"dpc option 'blocks' ({resolved['blocks']}) must exceed 'pred_steps' "
            f"({resolved['pred_steps']}): at least one block is needed as context"
        )
    return resolved


class DPCObjective(nn.Module):
    """The DPC loss module (a ``PretrainObjective``): encoder + predictor, dense InfoNCE on sequences."""

    def __init__(self, encoder: DPCEncoder, options: Mapping[str, Any]) -> None:
        super().__init__()
        if not isinstance(encoder, DPCEncoder):
            raise TypeError(
                "the dpc objective trains a DPCEncoder (from the dpc plugin's build), "
                f"got {type(encoder).__name__}"
            )
        resolved = resolve_scheme_options(options)
        self.encoder = encoder
        self.pred_steps: int = resolved["pred_steps"]
        self.temperature = float(resolved["temperature"])
        self.normalize: bool = resolved["normalize"]
        channels = encoder.channels
        self.predictor = nn.Sequential(
            nn.Conv2d(channels, channels, 1), nn.ReLU(inplace=True), nn.Conv2d(channels, channels, 1)
        )

    def predict(self, blocks: torch.Tensor) -> DPCOutputs:
        """Encode every block, aggregate the first ``N - k`` and roll out the last ``k``."""
        if blocks.dim() != 6 or blocks.shape[2] != 3:
            raise ValueError(
                f"dpc expects batch['blocks'] (B, N, 3, T, H, W), got shape {tuple(blocks.shape)}"
            )
        b, n = blocks.shape[:2]
        if n <= self.pred_steps:
            raise ValueError(
                f"dpc got {n} blocks per sequence but predicts {self.pred_steps}: the sampler must draw more "
                f"than pred_steps blocks (set the scheme option 'blocks', or lower 'pred_steps')"
            )
        z = self.encoder.block_features(blocks.flatten(0, 1))
        features = z.view(b, n, *z.shape[1:])
        context = self.encoder.aggregator(features[:, : n - self.pred_steps])
        predictions, state = [], context
        for _ in range(self.pred_steps):
            predicted = self.predictor(state)
            predictions.append(predicted)
            # Feed the prediction back like a real block; ReLU because true block features are post-ReLU.
            state = self.encoder.aggregator.step(F.relu(predicted), state)
        return DPCOutputs(features, context, torch.stack(predictions, dim=1))

    def forward(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        out = self.predict(batch["blocks"])
        targets = out.features[:, -self.pred_steps :]
        loss, score = dense_infonce(out.predictions, targets, self.temperature, self.normalize)
        with torch.no_grad():
            hits = score.argmax(dim=1) == torch.arange(score.shape[0], device=score.device)
            accuracy = hits.float().mean().item()
        return loss, {"infonce": loss.item(), "top1": accuracy}

    def after_step(self, step: int) -> None:
        """DPC has no EMA target or queue: nothing to do between steps."""


def build_objective(encoder: nn.Module, options: Mapping[str, Any]) -> DPCObjective:
    """The DPC ``PretrainObjective`` for an encoder made by :func:`build`."""
    return DPCObjective(encoder, options)  # type: ignore[arg-type]


def _build(options: Mapping[str, Any], saved: Mapping[str, Any] | None = None) -> DPCEncoder:
    """Build a DPC encoder from build options; ``saved`` (a checkpoint's options) sits below them."""
    options = dict(options)
    saved = dict(saved or {})
    taps = check_value(NAME, "taps", ENCODER_OPTIONS["taps"], options.pop("taps", ENCODER_DEFAULTS["taps"]))
    kernel = check_value(NAME, "gru_kernel", ENCODER_OPTIONS["gru_kernel"],
                         options.pop("gru_kernel", saved.pop("gru_kernel", ENCODER_DEFAULTS["gru_kernel"])))
    if "proj_dim" in options:
        raise ValueError(
            "dpc has no option 'proj_dim': it trains no projection, so it has no proj tap; "
            "set 'out_channels' to change fmap's C"
        )
    defaults = {**DEFAULTS, **saved}
    preset = options.pop("preset", None)
    if preset is not None:
        check_value(NAME, "preset", choice_option(None, sorted(PRESETS), nullable=True), preset)
        defaults.update(PRESETS[preset])
    return DPCEncoder(build_resnet3d(options, defaults), taps, kernel)


def build(checkpoint: Any = None, **options: Any) -> DPCEncoder:
    """A DPC encoder (see the module doc for options); with ``checkpoint=PATH`` the weights of a dpc
    checkpoint written by the shared loop (options not given default to the checkpoint's)."""
    return load_pretrained(checkpoint, NAME, options, _build)  # type: ignore[return-value]


@hookimpl
def register_encoders(register):
    register(
        EncoderSpec(
            name=NAME,
            build=build,
            description="3D-ResNet18 + ConvGRU pretrained by Dense Predictive Coding (future block features)",
            pretrain=PretrainScheme(
                sampling="sequence", build_objective=build_objective, defaults=SCHEME_DEFAULTS, hflip=True
            ),
        )
    )
