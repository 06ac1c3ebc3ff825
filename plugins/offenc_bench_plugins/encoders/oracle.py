"""The ``oracle`` control encoder: the 3D-ResNet18 trained on the driving state itself, in the RL env's look.

A pixel agent that does not drive may lack a representation (what pretraining should give) or may be held
back by everything after it: the head, PPO's settings, the budget, the frame size. The oracle separates
the two. It is the backbone trained, with labels no self-supervised scheme has, to regress the very
vector the ``state`` control drives on (lateral offset, heading error, curvature ahead, gap ahead), on
clips of an *in-domain* corpus (``corpus: {in_domain: true}``: the suite's own env, options, look and
routes). Frozen under a head like any encoder, it reads pixels but has the best features the backbone
can have for the task:

* the oracle drives and the pretrained encoders do not: the gap is the representation;
* the oracle does not drive either: the pixel-to-action path is what fails, and is fixed first.

It is a control (``controls: [{encoder: oracle, head: avg2d_s, pretrain: ...}]``), never ranked, and its
weights must never be read as a pretraining scheme's result.

Pretraining (``sampling="labelled"`` with ``targets``): a batch holds ``clips (B, 3, 4, H, W)`` and each
clip's last-frame ground truth; ``fmap`` is averaged over time and flattened (what ``avg2d``'s convs and
the probe see), a linear read-out predicts the targets divided by fixed scales (those of the ``state``
control, so no statistic of a corpus enters the objective; a corpus caps the gap at 30 m, so that target
lies in [0, 0.5]), and the loss is their mean squared error::

    y    = (lateral_offset / 1.75, heading_error / 0.1, curvature_ahead / 0.01, min(gap_ahead, cap) / cap)
    loss = mean over batch and targets of (readout(mean_T fmap) - y)^2

No random crop (a crop moves what the targets measure) and no flip by default (``hflip=False``: the RL
env drives on one side); colour jitter stays. ``norm`` defaults to ``group``: the frozen encoder's
features do not depend on the batch. Only the backbone is kept for RL (``fmap``; no ``proj``: the
read-out is not a projection, so ``pro1d`` is refused on ``oracle``).

Build options: ``checkpoint`` (an oracle checkpoint of the shared loop) and the backbone options of
:mod:`offenc_bench_plugins.encoders.backbones.resnet3d`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from offenc_bench import EncoderSpec, hookimpl
from offenc_bench.plugin_utils import STATE_GAP_CAP, PretrainScheme, load_pretrained, validate_options
from offenc_bench_plugins.encoders.backbones.resnet3d import ResNet3d, build_without_projection

NAME = "oracle"
#: This plugin's backbone defaults (below presets and the suite's options).
DEFAULTS: dict[str, Any] = {"norm": "group"}
#: The regression targets (labels of a make-videos corpus) and the fixed scale each is divided by: the
#: ``state`` control's (:data:`offenc_bench_plugins.encoders.state.SCALES`), the gap capped first.
TARGET_SCALES: dict[str, float] = {
    "lateral_offset": 1.75,  # m: half a 3.5 m lane
    "heading_error": 0.1,  # rad
    "curvature_ahead": 0.01,  # 1/m: a 100 m radius
    "gap_ahead": STATE_GAP_CAP,  # m
}
#: The scheme has no options of its own: what it regresses is fixed, so every oracle is the same control.
SCHEME_DEFAULTS: dict[str, Any] = {}


class OracleObjective(nn.Module):
    """The oracle's loss module (a ``PretrainObjective``): the backbone and a linear read-out of its
    time-averaged, flattened ``fmap`` onto the scaled driving state."""

    def __init__(self, encoder: nn.Module, options: Mapping[str, Any]) -> None:
        super().__init__()
        validate_options(NAME, {}, options)  # no scheme options: refuse any
        if not isinstance(encoder, ResNet3d):
            raise TypeError(f"the oracle objective trains the oracle plugin's ResNet3d, got {type(encoder).__name__}")
        self.encoder = encoder
        self.register_buffer("scale", torch.tensor(list(TARGET_SCALES.values()), dtype=torch.float32))
        self.register_buffer("gap_cap", torch.tensor(STATE_GAP_CAP, dtype=torch.float32))
        self.readout: nn.Linear | None = None  # its input is the flattened fmap: sized by prepare()

    def prepare(self, image_size: int, frames: int) -> None:
        """Build the read-out for clips of ``image_size`` px and ``frames`` frames (the loop calls this
        before it builds the optimizer)."""
        with torch.no_grad():
            was_training = self.encoder.training
            self.encoder.eval()
            fmap = self.encoder(torch.zeros(1, 3, frames, image_size, image_size))["fmap"]
            self.encoder.train(was_training)
        features = fmap.mean(dim=2).flatten(1).shape[1]
        if self.readout is None or self.readout.in_features != features:
            self.readout = nn.Linear(features, len(TARGET_SCALES))

    def targets(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """The scaled targets ``(B, 4)`` of a labelled batch (``targets=True``)."""
        missing = [key for key in TARGET_SCALES if key not in batch]
        if missing:
            raise ValueError(f"the oracle regresses {', '.join(TARGET_SCALES)}; the batch lacks {missing} (a corpus "
                             "rendered before curvature labels existed: delete it so `run` renders it again)")
        values = [batch[key].float() for key in TARGET_SCALES]
        values[-1] = values[-1].clamp(max=float(self.gap_cap))
        return torch.stack(values, dim=1) / self.scale

    def predict(self, clips: torch.Tensor) -> torch.Tensor:
        """Scaled predictions ``(B, 4)`` of clips ``(B, 3, T, H, W)``."""
        if self.readout is None:
            self.prepare(clips.shape[-1], clips.shape[2])
            self.readout.to(clips.device)
        return self.readout(self.encoder(clips)["fmap"].mean(dim=2).flatten(1))

    def forward(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        clips = batch["clips"]
        if clips.dim() != 5 or clips.shape[1] != 3:
            raise ValueError(f"oracle expects batch['clips'] (B, 3, T, H, W), got shape {tuple(clips.shape)}")
        target = self.targets(batch).to(clips.device)
        errors = (self.predict(clips) - target).pow(2)
        logged = {f"mse_{key}": float(e) for key, e in zip(TARGET_SCALES, errors.detach().mean(0))}
        return errors.mean(), logged

    def after_step(self, step: int) -> None:
        """No EMA target or queue: nothing to do between steps."""


def build_objective(encoder: nn.Module, options: Mapping[str, Any]) -> OracleObjective:
    """The oracle ``PretrainObjective`` for an encoder made by :func:`build`."""
    return OracleObjective(encoder, options)


def _build(options: Mapping[str, Any], saved: Mapping[str, Any] | None = None) -> ResNet3d:
    """The backbone without a projection (its read-out is not one); ``saved`` (a checkpoint's options) below."""
    return build_without_projection(NAME, options, DEFAULTS, saved)


def build(checkpoint: Any = None, **options: Any) -> nn.Module:
    """The oracle's backbone: untrained, or ``checkpoint=PATH`` (an oracle checkpoint; options not given
    default to its)."""
    return load_pretrained(checkpoint, NAME, options, _build)


@hookimpl
def register_encoders(register):
    register(
        EncoderSpec(
            name=NAME,
            build=build,
            description="control: 3D-ResNet18 trained to regress the driving state on in-domain clips, frozen",
            pretrain=PretrainScheme(
                sampling="labelled", build_objective=build_objective, defaults=SCHEME_DEFAULTS, hflip=False,
                augment={"crop_scale": None}, targets=True,
            ),
        )
    )
