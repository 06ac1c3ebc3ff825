"""The ``vae`` encoder: a variational autoencoder that reconstructs all 4 frames of a clip.

Pretraining (``sampling="clip"``): a batch holds ``clips`` ``(B, 3, T, H, W)`` in [0, 1]::

    fmap = backbone(clips)                          (C, T', H', W'), T' = 1 at T = 4
    mu   = W_proj * fmap + b   (per position)       (D, T', H', W')   D = proj_dim: the latent channels
    logvar = 1x1x1 conv(fmap)                       (D, T', H', W')   (objective only, not exported)
    z    = mu + exp(logvar / 2) * eps               reparameterisation
    recon = decoder(z)                              (3, T, H, W) in [0, 1]
    sse  = sum over the clip's N = 3 T H W values of (recon - clips)^2
    kl   = KL(q(z|x) || N(0, I)), summed over the latent
    loss = mean over the batch of (sse + beta * kl) / N     reduction "value" (the default)
    loss = mean over the batch of  sse + beta * kl          reduction "clip"

The two reductions differ by the constant factor N only. ``"value"`` (mse + beta * kl / N, the default)
keeps the loss, its gradient norm (for ``grad_clip``) and ``beta`` independent of the image size;
``"clip"`` is the ELBO's own scale, one clip's summed error. Either way ``sse + beta * kl`` is ``beta``
times the negative ELBO of a Gaussian decoder with variance ``sigma^2 = beta / 2`` (whose log-likelihood
is ``-sse / (2 sigma^2)`` + a constant), so ``beta`` says how much pixel noise the decoder may assume.

The paper's KL weight: its Eq. 4 is the plain VAE loss, reconstruction + KL with weight 1, per clip, no
beta. ``reduction: clip, beta: 1.0`` is that loss exactly, with squared error as the reconstruction
(summed over the 4 frames' values, KL summed over the latent, averaged over the batch); the ``paper``
suite sets it. In our per-value normalisation the paper's weight is ``beta = 1`` as well (``reduction:
value, beta: 1.0`` is the same loss divided by N: the same minimiser and, with AdamW, the same steps up
to its epsilon; prefer it with ``grad_clip``, whose threshold would otherwise have to scale with N). So
the paper's weight is *not* our default 0.02: per value its KL weighs 50 times more. Weight 1 assumes a
pixel noise of 0.7 on [0, 1] images, which lets the latent drop most of the scene towards the prior;
``beta = 0.02`` (noise 0.1) is tight enough that the latent carries the scene. The plugin's default stays
``beta: 0.02, reduction: value`` for that, and so that results made with it stay reproducible.

The latent is a *map* (from ``fmap``), not one vector: a 3D-ResNet's global average would discard where
things are, which is what lane keeping needs, and a map keeps the encoder fully convolutional.

The exported (RL-facing) encoder is the 3D-ResNet18 whose ``proj`` head is the single linear layer that
computes ``mu``: ``fmap`` is the backbone's last stage and ``proj`` = ``Linear(mean of fmap)`` = the
spatial mean of ``mu`` exactly (a linear map commutes with the mean), so ``proj`` is the latent mean as
the encoder contract wants, with ``D = proj_dim``.

Decoder (objective only): a transposed conv ``(T, 1, 1)`` stride ``(T, 1, 1)`` turns the one latent
frame into 4 (one learned map per frame), then per spatial doubling ``Upsample(1, 2, 2)`` + ``Conv3d 3x3x3``
+ GroupNorm + ReLU (as many as the backbone halves: 4, or 5 with the stem max-pool; channels from
``8 * decoder_width`` down to ``decoder_width``), a ``Conv3d`` to RGB and a sigmoid. Sizes the backbone
does not divide exactly are matched with a final interpolation. Nearest upsampling + conv rather than
strided transposed convs, which leave checkerboard artefacts (Odena et al. 2016).

Normalisation: ``norm`` defaults to ``"batch"``; reconstruction has no negatives for batch statistics to
leak to. Horizontal flips are allowed (``hflip=True``): the decoder must reproduce the flip, so the
encoder learns no invariance to it.

Build options: ``checkpoint`` and the backbone options of :mod:`offenc_bench_plugins.encoders.backbones.resnet3d`.
Scheme options: :data:`SCHEME_DEFAULTS`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from offenc_bench import EncoderSpec, hookimpl
from offenc_bench.plugin_utils import (
    CLIP_FRAMES,
    Option,
    PretrainScheme,
    check_value,
    choice_option,
    int_option,
    load_pretrained,
    number_option,
    validate_options,
)
from offenc_bench_plugins.encoders.backbones.resnet3d import ResNet3d, build_resnet3d, make_norm

NAME = "vae"

#: Backbone defaults of this plugin (below presets and the suite's options).
DEFAULTS: dict[str, Any] = {"norm": "batch"}

#: ``reduction``: divide the clip's summed error and KL by its number of values, or keep the sums.
REDUCTIONS: tuple[str, ...] = ("value", "clip")

#: Scheme options: the KL weight and how the loss is normalised (see the module docstring for both and
#: for the paper's setting, ``beta: 1.0, reduction: clip``), and the decoder's narrowest width (null: the
#: backbone's ``width``).
SCHEME_OPTIONS: dict[str, Option] = {
    "beta": number_option(0.02, 0),
    "reduction": choice_option("value", REDUCTIONS),
    "decoder_width": int_option(None, 1, 1024, nullable=True),
}
SCHEME_DEFAULTS: dict[str, Any] = {name: option.default for name, option in SCHEME_OPTIONS.items()}

#: logvar is clamped to this range: exp(+-10) covers any useful variance and keeps exp() finite in fp16.
LOGVAR_RANGE = (-10.0, 10.0)


def resolve_scheme_options(options: Mapping[str, Any]) -> dict[str, Any]:
    """Validate the VAE's scheme options against :data:`SCHEME_OPTIONS`."""
    return validate_options(NAME, SCHEME_OPTIONS, options)


def build_vae_encoder(options: Mapping[str, Any], defaults: Mapping[str, Any]) -> ResNet3d:
    """The 3D-ResNet18 with a single linear ``proj`` (the mu head); see the module docstring."""
    model = build_resnet3d(options, defaults)
    seed = model.options["seed"]
    proj = nn.Linear(model.fmap_channels, model.options["proj_dim"])
    generator = None if seed is None else torch.Generator().manual_seed(seed + 1)
    nn.init.kaiming_normal_(proj.weight, nonlinearity="linear", generator=generator)
    nn.init.zeros_(proj.bias)
    model.proj = proj
    return model


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, exp(logvar)) || N(0, 1)) summed over all but the batch axis, shape (B,)."""
    kl = 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar)
    return kl.flatten(1).sum(dim=1)


def vae_loss(
    recon: torch.Tensor,
    clips: torch.Tensor,
    mu: torch.Tensor,
    logvar: torch.Tensor,
    beta: float,
    reduction: str = "value",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The loss of the module docstring, in float32, and what is logged: the mse per value and the KL
    per clip (both batch means, whatever the reduction, so curves of the two compare).

    Returns:
        ``(loss, mse, kl)``, scalars.
    """
    check_value(NAME, "reduction", SCHEME_OPTIONS["reduction"], reduction)
    recon, clips = recon.float(), clips.float()
    mse = F.mse_loss(recon, clips)
    kl = kl_divergence(mu.float(), logvar.float()).mean()
    if reduction == "value":
        return mse + beta * kl / clips[0].numel(), mse, kl
    sse = F.mse_loss(recon, clips, reduction="sum") / clips.shape[0]  # summed per clip, batch mean
    return sse + beta * kl, mse, kl


class VAEDecoder(nn.Module):
    """Latent map ``(D, 1, h, w)`` -> clip ``(3, T, H, W)`` in [0, 1] (see the module docstring)."""

    def __init__(self, latent: int, width: int, doublings: int, frames: int = CLIP_FRAMES) -> None:
        super().__init__()
        channels = [width * 2 ** min(3, doublings - 1 - i) for i in range(doublings)]
        self.expand = nn.ConvTranspose3d(latent, channels[0], (frames, 1, 1), stride=(frames, 1, 1))
        layers: list[nn.Module] = [make_norm("group", channels[0]), nn.ReLU(inplace=True)]
        previous = channels[0]
        for ch in channels:
            layers += [
                nn.Upsample(scale_factor=(1, 2, 2), mode="nearest"),
                nn.Conv3d(previous, ch, 3, padding=1, bias=False),
                make_norm("group", ch),
                nn.ReLU(inplace=True),
            ]
            previous = ch
        self.body = nn.Sequential(*layers)
        self.to_rgb = nn.Conv3d(previous, 3, 3, padding=1)

    def forward(self, z: torch.Tensor, size: tuple[int, int, int]) -> torch.Tensor:
        x = self.to_rgb(self.body(self.expand(z)))
        if tuple(x.shape[2:]) != tuple(size):
            x = F.interpolate(x, size=size, mode="trilinear", align_corners=False)
        return torch.sigmoid(x)


def _fmap_geometry(encoder: ResNet3d) -> tuple[int, int]:
    """(channels, spatial doublings the decoder needs), from one forward of a 64 px zero clip."""
    was_training = encoder.training
    encoder.eval()
    with torch.no_grad():
        fmap = encoder(torch.zeros(1, 3, CLIP_FRAMES, 64, 64))["fmap"]
    encoder.train(was_training)
    return fmap.shape[1], max(1, round(math.log2(64 / fmap.shape[-1])))


class VAEObjective(nn.Module):
    """The VAE loss module (a ``PretrainObjective``): encoder (mu via its proj), logvar head, decoder."""

    def __init__(self, encoder: nn.Module, options: Mapping[str, Any]) -> None:
        super().__init__()
        if not isinstance(encoder, ResNet3d) or not isinstance(encoder.proj, nn.Linear):
            raise TypeError(
                f"the vae objective trains the vae plugin's encoder (a ResNet3d with a linear proj), got "
                f"{type(encoder).__name__}; build it with the vae plugin"
            )
        resolved = resolve_scheme_options(options)
        self.encoder = encoder
        self.beta = float(resolved["beta"])
        self.reduction: str = resolved["reduction"]
        channels, doublings = _fmap_geometry(encoder)
        latent = encoder.proj.out_features
        self.logvar = nn.Conv3d(channels, latent, 1)
        width = resolved["decoder_width"] or encoder.options.get("width") or max(1, channels // 8)
        self.decoder = VAEDecoder(latent, width, doublings)

    def encode(self, clips: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mu, logvar)`` maps ``(B, D, T', H', W')``."""
        fmap = self.encoder(clips)["fmap"]
        weight = self.encoder.proj.weight[:, :, None, None, None]
        mu = F.conv3d(fmap, weight, self.encoder.proj.bias)
        return mu, self.logvar(fmap).clamp(*LOGVAR_RANGE)

    def forward(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        clips = batch["clips"]
        if clips.dim() != 5 or clips.shape[1] != 3:
            raise ValueError(f"vae expects batch['clips'] (B, 3, T, H, W), got shape {tuple(clips.shape)}")
        mu, logvar = self.encode(clips)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
        recon = self.decoder(z, tuple(clips.shape[2:]))
        loss, mse, kl = vae_loss(recon, clips, mu, logvar, self.beta, self.reduction)
        return loss, {"mse": float(mse.detach()), "kl": float(kl.detach())}

    def after_step(self, step: int) -> None:
        """The VAE has no EMA target or queue: nothing to do between steps."""


def build_objective(encoder: nn.Module, options: Mapping[str, Any]) -> VAEObjective:
    """The VAE ``PretrainObjective`` for an encoder made by :func:`build`."""
    return VAEObjective(encoder, options)


def build(checkpoint: Any = None, **options: Any) -> nn.Module:
    """The VAE's RL-facing encoder (``proj`` = mean of mu); with ``checkpoint=PATH`` a vae checkpoint's weights."""
    return load_pretrained(checkpoint, NAME, options, lambda given, saved: build_vae_encoder(given, {**DEFAULTS, **saved}))


@hookimpl
def register_encoders(register):
    register(
        EncoderSpec(
            name=NAME,
            build=build,
            description="3D-ResNet18 pretrained as a VAE (latent map, 4-frame reconstruction + beta * KL)",
            pretrain=PretrainScheme(
                sampling="clip", build_objective=build_objective, defaults=SCHEME_DEFAULTS, hflip=True
            ),
        )
    )
