"""The ``yolopv2`` encoder: a YOLOPv2-style supervised multi-task baseline on the 3D-ResNet18 backbone.

Pretraining (``sampling="labelled"``): a batch holds ``clips (B, 3, 4, H, W)`` and labels of each clip's
last frame: ``drivable`` and ``lanes`` uint8 masks ``(B, H, W)`` (any value > 0 is foreground) and
``boxes (B, M, 5)`` rows ``class, cx, cy, w, h`` in [0, 1] (class -1 pads). The shared encoder runs on
the whole clip; stages 2-4 are averaged over time and fed to a small FPN neck ending at stride 4 (8 with
the stem max-pool), and three heads share it (:mod:`.multitask_heads`)::

    detection  CenterNet (:mod:`.centernet`): class heatmaps, penalty-reduced focal loss; log box size
               and sub-cell offset, L1 at box centres. Anchor-free and NMS-free (a 3x3 max-pool picks
               peaks), with nothing to tune per dataset: the simple, robust choice for rendered labels.
    drivable   BCE + soft Dice on the drivable-area mask, logits upsampled to the label resolution.
    lanes      focal BCE (gamma ``lanes_focal_gamma``) + soft Dice: lane lines are a few pixels wide.

    loss = detection_weight * (heatmap + size + offset)
         + drivable_weight * (pixel + dice) + lanes_weight * (pixel + dice)

Every part is logged separately (``det_heatmap``, ``det_size``, ``det_offset``, ``drivable_pixel``,
``drivable_dice``, ``lanes_pixel``, ``lanes_dice``, and the IoUs ``drivable_iou``, ``lanes_iou`` at
probability 0.5). Horizontal flips are allowed (``hflip=True``): the sampler mirrors masks and boxes.
Only the backbone is kept for RL: ``fmap`` is its last stage. There is no ``proj`` tap (and no
``proj_dim`` option): the supervised heads train no projection, and a pooling of ``fmap`` would copy
what ``avg1d`` reads, so the ``pro1d`` heads are refused on ``yolopv2``. With
``preset: paper`` that is ``fmap (2048, 1, 4, 4)`` at 128 px, the paper's (4, 4, 2048).

Scheme options (:data:`SCHEME_DEFAULTS`): ``num_classes`` (box classes; a batch with a larger class
index is an error that says to raise it), ``neck_channels``, the three task weights and
``lanes_focal_gamma``. Build options: ``checkpoint`` (a yolopv2 checkpoint of the shared loop) and the
backbone options of :mod:`offenc_bench_plugins.encoders.backbones.resnet3d` (``norm`` defaults to ``batch``).

Your own YOLOPv2-style encoder (see ``docs/yolopv2-own-encoder.md``): ``build(torchscript=PATH,
layout="clip"|"frame", probe_size=64)`` loads a TorchScript file instead of building the backbone.
``layout: clip`` takes a module with the full encoder contract (clips -> ``fmap``, ``proj``);
``layout: frame`` takes a 2-D single-frame backbone (images ``(N, 3, H, W)`` -> ``(N, C, H', W')``),
applies it to each of the 4 frames and stacks the maps over time (``fmap (C, 4, H', W')``, no
``proj``). The module is checked with a zero clip of ``probe_size`` px at load (``null`` skips the probe)
and on every call; a contract breach raises :class:`~.own_encoder.ContractError` saying what is expected.
For ONNX, export a clip-level module and use the ``onnx`` encoder plugin. Such an encoder is already
trained: it is used frozen, and the yolopv2 scheme does not pretrain it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from offenc_bench import EncoderSpec, hookimpl
from offenc_bench.plugin_utils import (
    Option,
    PretrainScheme,
    int_option,
    load_pretrained,
    number_option,
    validate_options,
)
from offenc_bench_plugins.encoders.backbones import centernet
from offenc_bench_plugins.encoders.backbones.multitask_heads import (
    DetectionHead,
    FPNNeck,
    SegmentationHead,
    pyramid_channels,
    pyramid_features,
    segmentation_loss,
)
from offenc_bench_plugins.encoders.backbones.own_encoder import load_torchscript
from offenc_bench_plugins.encoders.backbones.resnet3d import ResNet3d, build_without_projection

NAME = "yolopv2"

#: Backbone defaults of this plugin (below presets and the suite's options).
DEFAULTS: dict[str, Any] = {"norm": "batch"}

#: Scheme options. Two box classes (vehicles, pedestrians) by default; an unused class costs nothing.
SCHEME_OPTIONS: dict[str, Option] = {
    "num_classes": int_option(2, 1),
    "neck_channels": int_option(64, 2),  # the mask heads halve the neck's channels once
    "detection_weight": number_option(1.0, 0),
    "drivable_weight": number_option(1.0, 0),
    "lanes_weight": number_option(1.0, 0),
    "lanes_focal_gamma": number_option(2.0, 0),
}
SCHEME_DEFAULTS: dict[str, Any] = {name: option.default for name, option in SCHEME_OPTIONS.items()}

#: Options of the own-encoder path (``build(torchscript=...)``).
OWN_ENCODER_OPTIONS = ("layout", "probe_size")


def resolve_scheme_options(options: Mapping[str, Any]) -> dict[str, Any]:
    """Validate the yolopv2 scheme options against :data:`SCHEME_OPTIONS`; errors name the option."""
    return validate_options(NAME, SCHEME_OPTIONS, options)


def _iou(logits: torch.Tensor, target: torch.Tensor) -> float:
    pred, truth = logits > 0, target > 0
    union = (pred | truth).sum()
    return float((pred & truth).sum() / union) if union else 1.0


class YOLOPv2Objective(nn.Module):
    """The multi-task loss module (a ``PretrainObjective``): backbone + FPN neck + three task heads."""

    def __init__(self, encoder: nn.Module, options: Mapping[str, Any]) -> None:
        super().__init__()
        if not isinstance(encoder, ResNet3d):
            raise TypeError(
                f"the yolopv2 scheme trains the 3D-ResNet18 that build() makes without 'torchscript', got "
                f"{type(encoder).__name__}; an encoder loaded with build(torchscript=...) is already trained"
            )
        resolved = resolve_scheme_options(options)
        self.encoder = encoder
        self.num_classes: int = resolved["num_classes"]
        self.weights = {
            task: float(resolved[f"{task}_weight"]) for task in ("detection", "drivable", "lanes")
        }
        self.lanes_gamma = float(resolved["lanes_focal_gamma"])
        channels = resolved["neck_channels"]
        self.neck = FPNNeck(pyramid_channels(encoder), channels)
        self.detection = DetectionHead(channels, self.num_classes)
        self.drivable = SegmentationHead(channels)
        self.lanes = SegmentationHead(channels)

    def heads(self, clips: torch.Tensor, size: tuple[int, int] | None = None) -> dict[str, torch.Tensor]:
        """All head outputs: ``heatmap (B, K, h, w)``, ``size``/``offset (B, 2, h, w)`` and the mask
        logits ``drivable``/``lanes (B, H, W)`` at ``size`` (default: the clip's)."""
        if clips.dim() != 5 or clips.shape[1] != 3:
            raise ValueError(
                f"yolopv2 expects batch['clips'] (B, 3, T, H, W), got shape {tuple(clips.shape)}"
            )
        size = size or (clips.shape[-2], clips.shape[-1])
        levels, _ = pyramid_features(self.encoder, clips)
        neck = self.neck(levels)
        return {
            **self.detection(neck),
            "drivable": self.drivable(neck, size),
            "lanes": self.lanes(neck, size),
        }

    def forward(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        drivable, lanes, boxes = batch["drivable"], batch["lanes"], batch["boxes"]
        if drivable.dim() != 3 or lanes.shape != drivable.shape:
            raise ValueError(
                f"yolopv2 expects batch['drivable'] and batch['lanes'] masks (B, H, W) of one shape, got "
                f"{tuple(drivable.shape)} and {tuple(lanes.shape)}"
            )
        out = self.heads(batch["clips"], (drivable.shape[-2], drivable.shape[-1]))
        targets = centernet.encode(boxes.float(), self.num_classes, *out["heatmap"].shape[-2:])
        parts = {
            "det_heatmap": centernet.focal_loss(out["heatmap"], targets.heatmap),
            "det_size": centernet.regression_loss(out["size"], targets.size, targets.mask),
            "det_offset": centernet.regression_loss(out["offset"], targets.offset, targets.mask),
        }
        for task, mask, gamma in (("drivable", drivable, 0.0), ("lanes", lanes, self.lanes_gamma)):
            for name, value in segmentation_loss(out[task], (mask > 0).float(), gamma).items():
                parts[f"{task}_{name}"] = value
        task_losses = {
            task: sum(value for name, value in parts.items() if name.startswith(prefix))
            for task, prefix in (("detection", "det_"), ("drivable", "drivable_"), ("lanes", "lanes_"))
        }
        loss = sum(self.weights[task] * value for task, value in task_losses.items())
        logged = {name: float(value.detach()) for name, value in {**task_losses, **parts}.items()}
        logged["drivable_iou"] = _iou(out["drivable"].detach(), drivable)
        logged["lanes_iou"] = _iou(out["lanes"].detach(), lanes)
        return loss, logged  # type: ignore[return-value]

    @torch.no_grad()
    def detect(self, clips: torch.Tensor, threshold: float = 0.3) -> list[torch.Tensor]:
        """Boxes per clip, ``(n, 6)`` rows ``class, score, cx, cy, w, h`` (see :func:`.centernet.decode`)."""
        out = self.heads(clips)
        return centernet.decode(out["heatmap"], out["size"], out["offset"], threshold)

    def after_step(self, step: int) -> None:
        """Supervised: nothing to update between steps."""


def build_objective(encoder: nn.Module, options: Mapping[str, Any]) -> YOLOPv2Objective:
    """The yolopv2 ``PretrainObjective`` for an encoder made by :func:`build`."""
    return YOLOPv2Objective(encoder, options)


def _build(options: Mapping[str, Any], saved: Mapping[str, Any] | None = None) -> ResNet3d:
    """The backbone without a projection (the heads train none); ``saved`` (a checkpoint's options) sits below."""
    return build_without_projection(NAME, options, DEFAULTS, saved)


def build(checkpoint: Any = None, torchscript: Any = None, **options: Any) -> nn.Module:
    """The yolopv2 encoder: untrained, or ``checkpoint=PATH`` (a yolopv2 checkpoint; options not given
    default to its), or ``torchscript=PATH`` (your own encoder; options ``layout``, ``probe_size``)."""
    if torchscript is not None:
        if checkpoint is not None:
            raise ValueError(
                "yolopv2: give either 'checkpoint' (our pretrained backbone) or 'torchscript', not both"
            )
        other = sorted(set(options) - set(OWN_ENCODER_OPTIONS))
        if other:
            raise ValueError(
                f"yolopv2 option {other[0]!r} does not apply to a 'torchscript' encoder "
                f"(allowed with it: {', '.join(OWN_ENCODER_OPTIONS)})"
            )
        return load_torchscript(torchscript, options.get("layout", "clip"), options.get("probe_size", 64))
    misplaced = sorted(set(options) & set(OWN_ENCODER_OPTIONS))
    if misplaced:
        raise ValueError(
            f"yolopv2 option {misplaced[0]!r} needs 'torchscript' (the path of your own encoder)"
        )
    return load_pretrained(checkpoint, NAME, options, _build)


@hookimpl
def register_encoders(register):
    register(
        EncoderSpec(
            name=NAME,
            build=build,
            description="3D-ResNet18 trained YOLOPv2-style on boxes, drivable area, lane lines (supervised)",
            pretrain=PretrainScheme(
                sampling="labelled", build_objective=build_objective, defaults=SCHEME_DEFAULTS, hflip=True
            ),
        )
    )
