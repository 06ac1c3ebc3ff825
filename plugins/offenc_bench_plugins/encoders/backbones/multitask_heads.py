"""The YOLOPv2-style neck and task heads that sit on the shared 3D-ResNet18 during supervised pretraining.

None of this reaches the RL agent: after pretraining only the backbone is kept. Shapes (``s`` = the
finest pyramid level's stride: 4 without the stem max-pool, 8 with it)::

    backbone stages 2, 3, 4 (+ its output projection)  (C_i, T_i, H/s_i, W/s_i)
      -> mean over time (the labels describe the clip's last frame; the stages see all 4 frames)
    FPN neck: 1x1 laterals to ``channels``, top-down nearest upsample + sum, 3x3 conv -> (channels, H/s, W/s)
    detection head   (CenterNet, :mod:`.centernet`): heatmap (K), log size (2), offset (2) at H/s
    drivable head    3x3 conv, x2 upsample, 3x3 conv, 1x1 -> logits, bilinear to the label size (H, W)
    lane-line head   the same layout (its own weights)
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from offenc_bench_plugins.encoders.backbones.centernet import HEATMAP_PRIOR_BIAS
from offenc_bench_plugins.encoders.backbones.resnet3d import ResNet3d

#: Which backbone stages feed the neck (0-based; 1 = stride 4 without max-pool).
PYRAMID_STAGES = (1, 2, 3)


def pyramid_features(backbone: ResNet3d, clips: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
    """Time-collapsed maps of :data:`PYRAMID_STAGES` (the last after the output projection), finest first,
    and the backbone's ``fmap`` itself, from one pass through the layout ``resnet3d`` documents."""
    x = backbone.stem(backbone.normalize(clips))
    levels = []
    for index, stage in enumerate(backbone.stages):
        x = stage(x)
        if index == len(backbone.stages) - 1:
            x = backbone.out(x)
        if index in PYRAMID_STAGES:
            levels.append(x.mean(dim=2))
    return levels, x


def pyramid_channels(backbone: ResNet3d) -> list[int]:
    """Channel counts of :func:`pyramid_features`' levels for this backbone."""
    width = backbone.options["width"]
    channels = [width * 2**index for index in PYRAMID_STAGES]
    channels[-1] = backbone.fmap_channels
    return channels


def conv_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
    )


class FPNNeck(nn.Module):
    """Top-down pyramid ending at the finest level: ``[(C_i, H_i, W_i)]`` -> ``(channels, H_0, W_0)``"""

    def __init__(self, in_channels: list[int], channels: int) -> None:
        super().__init__()
        self.laterals = nn.ModuleList(nn.Conv2d(c, channels, 1) for c in in_channels)
        self.smooth = conv_bn_relu(channels, channels)

    def forward(self, levels: list[torch.Tensor]) -> torch.Tensor:
        x = self.laterals[-1](levels[-1])
        for lateral, level in zip(reversed(self.laterals[:-1]), reversed(levels[:-1]), strict=True):
            x = lateral(level) + F.interpolate(x, size=level.shape[-2:], mode="nearest")
        return self.smooth(x)


class SegmentationHead(nn.Module):
    """Binary segmentation: neck map -> one logit per label pixel, ``(B, H, W)`` at ``size``."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.pre = conv_bn_relu(channels, channels)
        # One learned x2 step before the bilinear resize: thin lane lines need more than stride-4 cells.
        self.post = conv_bn_relu(channels, channels // 2)
        self.logit = nn.Conv2d(channels // 2, 1, 1)

    def forward(self, x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        x = F.interpolate(self.pre(x), scale_factor=2.0, mode="bilinear", align_corners=False)
        logits = self.logit(self.post(x))
        return F.interpolate(logits, size=size, mode="bilinear", align_corners=False).squeeze(1)


class DetectionHead(nn.Module):
    """CenterNet branches on the neck map: ``heatmap (B, K, h, w)``, ``size`` and ``offset (B, 2, h, w)``."""

    def __init__(self, channels: int, num_classes: int) -> None:
        super().__init__()

        def branch(outputs: int) -> nn.Sequential:
            return nn.Sequential(
                nn.Conv2d(channels, channels, 3, padding=1),
                nn.ReLU(inplace=True),
                nn.Conv2d(channels, outputs, 1),
            )

        self.heatmap = branch(num_classes)
        self.size = branch(2)
        self.offset = branch(2)
        nn.init.constant_(self.heatmap[-1].bias, HEATMAP_PRIOR_BIAS)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"heatmap": self.heatmap(x), "size": self.size(x), "offset": self.offset(x)}


def segmentation_loss(
    logits: torch.Tensor, target: torch.Tensor, focal_gamma: float = 0.0
) -> dict[str, torch.Tensor]:
    """Pixel loss plus soft Dice of one binary mask: ``logits`` and ``target`` in {0, 1}, both ``(B, H, W)``.

    The pixel term is BCE (``focal_gamma = 0``) or the focal loss ``(1 - p_t)^gamma * BCE``, which puts
    the weight on the rare, hard pixels of thin lane lines; Dice (over the whole batch) keeps a small
    foreground from being drowned by the background.
    """
    logits, target = logits.float(), target.float()
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    if focal_gamma > 0:
        p_t = torch.exp(-bce)  # the probability given to the true class
        bce = (1 - p_t) ** focal_gamma * bce
    prob = torch.sigmoid(logits)
    dice = 1 - (2 * (prob * target).sum() + 1) / (prob.sum() + target.sum() + 1)
    return {"pixel": bce.mean(), "dice": dice}
