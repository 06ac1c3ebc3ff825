"""The ``moco`` encoder: momentum contrast (MoCo v2, with v3's in-batch negatives) with temporal persistency.

Pretraining (``sampling="pair"``): a batch holds ``clips`` and ``positives``, two clips of the same
video at different times (Feichtenhofer et al. 2021: "temporal persistency" makes time the augmentation)::

    q = normalise(encoder(clips).proj)               the query: the RL-facing encoder and its proj head
    k = normalise(key_encoder(positives).proj)       no gradient; key_encoder = EMA of encoder
    logits_i = [q_i . k_j for every j in the batch] ++ [q_i . n for the queued keys n]   / temperature
               (-inf for keys of q_i's own video other than k_i: see below)
    loss = cross-entropy(logits_i, i)                (InfoNCE, :func:`info_nce`)

Same-video keys are not negatives (``same_video_negatives: false``, the default). Temporal persistency
declares two clips of one video positives, so a key of the query's own video other than its positive,
another sample of the batch drawn from that video or a queued key from an earlier batch, must not be
pushed away either: the loss would then fight the very invariance it teaches, and more so on a corpus of
few, long videos, where the queue soon holds many keys of every video. "pair" batches carry ``video``,
int64 ``(B,)``, the index of each sample's video among all the source's videos (unique across splits and
DataLoader workers, see :mod:`offenc_bench.data.clips`); the queue keeps each key's video beside it
(``queue_video``, a buffer, so resume restores it), and :func:`info_nce` sets the logits of those keys to
-inf, in the batch and in the queue. The positive always stays, so no row is left without a target. A
batch without ``video`` (a hand-made iterator) masks nothing: every sample counts as its own video and
its keys enter the queue with the id -1 ("unknown"), which matches no query. ``same_video_negatives:
true`` keeps every key a negative, the objective before issue 10 (to reproduce results made with it).

With ``symmetric`` (default) the roles swap too (queries from ``positives``, keys from ``clips``) and the
two losses are averaged, as in MoCo v3 and Feichtenhofer et al. After every optimizer step
(``after_step``) the key encoder moves towards the encoder (``momentum``) and the step's keys enter the
FIFO queue of ``queue_size`` negatives. The queue starts empty and fills up: slots not yet written are
left out of the softmax (MoCo starts from random vectors, which is noise for a short run).

Normalisation: ``norm`` defaults to ``"group"``. MoCo's key encoder needs shuffled BatchNorm across
devices (He et al. 2020, section 3.3): with plain BatchNorm the query and its positive key are computed
from batches with the same statistics while the queued negatives are not, so the network can find the
positive from the batch statistics alone (the loss falls, the features learn nothing). One device cannot
shuffle, and GroupNorm is per sample, so nothing leaks; it is also what the ``e2e`` baseline uses.
Pass ``norm: batch`` for the torchvision layout (in-batch negatives then share statistics too).

Horizontal flips are off (``hflip=False``): the two clips of a pair are augmented independently, so a
flip of one would teach the encoder that a left curve equals a right one, which steering cannot afford.

Build options: ``checkpoint`` (a moco checkpoint of the shared loop; options not given default to its)
and the backbone options of :mod:`offenc_bench_plugins.encoders.backbones.resnet3d`. The exported encoder is the
query encoder: ``fmap`` is its last stage, ``proj`` the (un-normalised) query projection.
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

NAME = "moco"

#: Backbone defaults of this plugin (below presets and the suite's options); see the module docstring.
DEFAULTS: dict[str, Any] = {"norm": "group"}

#: Scheme options: InfoNCE temperature (MoCo v2/v3: 0.1-0.2; the paper: 0.1), EMA momentum of the key
#: encoder (0.99: a short run needs a key encoder that keeps up; MoCo's 0.999 suits 200-epoch runs),
#: negatives kept in the queue (0: in-batch negatives only, as MoCo v3), the symmetric loss, and whether
#: keys of the query's own video count as negatives (false: they are masked out; see the module docstring).
SCHEME_OPTIONS: dict[str, Option] = {
    "temperature": number_option(0.1, above=0),
    "momentum": number_option(0.99, 0, 1),
    "queue_size": int_option(4096, 0, note="(0: no queue)"),
    "symmetric": flag_option(True),
    "same_video_negatives": flag_option(False),
}
SCHEME_DEFAULTS: dict[str, Any] = {name: option.default for name, option in SCHEME_OPTIONS.items()}

#: The video id of a key whose video is unknown (a batch without ``video``): it matches no query.
UNKNOWN_VIDEO = -1


def info_nce(
    queries: torch.Tensor,
    keys: torch.Tensor,
    queue: torch.Tensor | None = None,
    temperature: float = 0.1,
    videos: torch.Tensor | None = None,
    queue_videos: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """InfoNCE of L2-normalised ``queries`` (B, D) against their ``keys`` (B, D) and ``queue`` (K, D).

    Row i scores ``q_i`` against every key of the batch (its own, ``k_i``, is the positive; the others
    are negatives, as in MoCo v3) and every queued key (negatives, as in MoCo v2), divided by
    ``temperature``; the loss is the mean cross-entropy with target i. Computed in float32 whatever
    autocast chose (exp of similarity / 0.1 is fragile in half precision).

    With ``videos`` (B,), the video of sample i (of ``q_i`` and ``k_i`` alike), a key of the same video
    as ``q_i`` is no negative: its logit is -inf (it takes no part in the softmax), for the batch's keys
    other than ``k_i`` and for queued keys whose ``queue_videos`` (K,) entry equals ``videos[i]``.
    Negative ids (:data:`UNKNOWN_VIDEO`) match nothing. Without ``videos`` every key but ``k_i`` is a
    negative.

    Returns:
        the loss and the (B, B + K) logits (-inf where masked).
    """
    queries, keys = queries.float(), keys.float()
    logits = queries @ keys.t()
    if videos is not None:
        own = torch.eye(len(keys), dtype=torch.bool, device=logits.device)
        logits = logits.masked_fill(_same_video(videos, videos) & ~own, -math.inf)
    if queue is not None and queue.shape[0]:
        queued = queries @ queue.float().t()
        if videos is not None:
            if queue_videos is None or queue_videos.shape != queue.shape[:1]:
                raise ValueError(
                    f"info_nce needs queue_videos (K,) beside a queue of {queue.shape[0]} keys when videos "
                    f"are given, got {None if queue_videos is None else tuple(queue_videos.shape)}"
                )
            queued = queued.masked_fill(_same_video(videos, queue_videos), -math.inf)
        logits = torch.cat([logits, queued], dim=1)
    logits = logits / temperature
    target = torch.arange(queries.shape[0], device=queries.device)
    return F.cross_entropy(logits, target), logits


def _same_video(rows: torch.Tensor, columns: torch.Tensor) -> torch.Tensor:
    """(len(rows), len(columns)) bool: the two ids are of one known video (unknown ids, < 0, match none)."""
    rows = rows.to(columns.device)[:, None]
    return (rows == columns[None, :]) & (rows >= 0)


def resolve_scheme_options(options: Mapping[str, Any]) -> dict[str, Any]:
    """Validate MoCo's scheme options against :data:`SCHEME_OPTIONS`; errors name the option and the range."""
    return validate_options(NAME, SCHEME_OPTIONS, options)


class MoCoObjective(nn.Module):
    """The MoCo loss module (a ``PretrainObjective``): encoder (queries), EMA key encoder, key queue."""

    def __init__(self, encoder: nn.Module, options: Mapping[str, Any]) -> None:
        super().__init__()
        resolved = resolve_scheme_options(options)
        self.encoder = encoder
        self.key_encoder = ema_copy(encoder)
        self.temperature = float(resolved["temperature"])
        self.momentum = float(resolved["momentum"])
        self.symmetric: bool = resolved["symmetric"]
        self.same_video_negatives: bool = resolved["same_video_negatives"]
        size = resolved["queue_size"]
        # The queue, its keys' videos, its write pointer and fill count are buffers, so resume restores
        # them exactly.
        self.register_buffer("queue", torch.zeros(size, feature_shapes(encoder, 32)["proj"][0]))
        self.register_buffer("queue_video", torch.full((size,), UNKNOWN_VIDEO, dtype=torch.long))
        self.register_buffer("queue_ptr", torch.zeros((), dtype=torch.long))
        self.register_buffer("queue_len", torch.zeros((), dtype=torch.long))
        self._pending: tuple[torch.Tensor, torch.Tensor] | None = None

    def queued(self) -> torch.Tensor:
        """The keys written so far (all ``queue_size`` once the queue is full)."""
        return self.queue[: int(self.queue_len)]

    def queued_videos(self) -> torch.Tensor:
        """The videos of :meth:`queued`'s keys (:data:`UNKNOWN_VIDEO` where the batch had no ``video``)."""
        return self.queue_video[: int(self.queue_len)]

    def forward(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        clips, positives = batch["clips"], batch["positives"]
        if clips.shape != positives.shape:
            raise ValueError(
                f"moco expects batch['clips'] and batch['positives'] of one shape (B, 3, T, H, W), got "
                f"{tuple(clips.shape)} and {tuple(positives.shape)}"
            )
        b = clips.shape[0]
        videos = batch_videos(batch, b)
        views = torch.cat([clips, positives]) if self.symmetric else clips
        queries = F.normalize(self.encoder(views)["proj"].float(), dim=1)
        with torch.no_grad():
            key_views = torch.cat([positives, clips]) if self.symmetric else positives
            keys = F.normalize(self.key_encoder(key_views)["proj"].float(), dim=1)
        negatives, negative_videos = self.queued(), self.queued_videos()
        # Both directions share the videos: query i and key i are always clips of sample i's video.
        masked = None if self.same_video_negatives else videos
        loss, logits = info_nce(queries[:b], keys[:b], negatives, self.temperature, masked, negative_videos)
        if self.symmetric:
            # Each direction separately: in one softmax over 2B keys, k(clips_i) would be a negative of
            # q(clips_i), which is the same clip seen by the key encoder.
            other, other_logits = info_nce(
                queries[b:], keys[b:], negatives, self.temperature, masked, negative_videos
            )
            loss = 0.5 * (loss + other)
            logits = torch.cat([logits, other_logits])
        # The keys of `positives` join the queue after the step, with their videos.
        unknown = torch.full((b,), UNKNOWN_VIDEO, dtype=torch.long, device=keys.device)
        self._pending = keys[:b].detach(), unknown if videos is None else videos.to(keys.device)
        with torch.no_grad():
            rows = logits.shape[0]
            top1 = (logits.argmax(dim=1) == torch.arange(rows, device=logits.device) % b).float().mean()
        return loss, {"top1": float(top1), "queue_fill": float(self.queue_len) / max(1, self.queue.shape[0])}

    @torch.no_grad()
    def after_step(self, step: int) -> None:
        """Move the key encoder towards the encoder and enqueue the last batch's keys (FIFO)."""
        ema_update(self.key_encoder, self.encoder, self.momentum)
        pending, self._pending = self._pending, None
        size = self.queue.shape[0]
        if pending is None or size == 0:
            return
        keys, videos = pending[0][-size:], pending[1][-size:]
        index = (int(self.queue_ptr) + torch.arange(keys.shape[0], device=keys.device)) % size
        self.queue[index] = keys.to(self.queue.dtype)
        self.queue_video[index] = videos
        self.queue_ptr.fill_((int(self.queue_ptr) + keys.shape[0]) % size)
        self.queue_len.fill_(min(size, int(self.queue_len) + keys.shape[0]))


def batch_videos(batch: Mapping[str, torch.Tensor], size: int) -> torch.Tensor | None:
    """``batch["video"]`` checked to be integer ids ``(size,)``, or ``None`` when the batch has none."""
    videos = batch.get("video")
    if videos is None:
        return None
    if not isinstance(videos, torch.Tensor) or videos.shape != (size,) or videos.is_floating_point():
        shown = tuple(videos.shape) if isinstance(videos, torch.Tensor) else type(videos).__name__
        raise ValueError(
            f"moco expects batch['video'] int64 video ids ({size},), one per sample, got {shown}"
        )
    return videos.long()


def build_objective(encoder: nn.Module, options: Mapping[str, Any]) -> MoCoObjective:
    """The MoCo ``PretrainObjective`` for an encoder made by :func:`build`."""
    return MoCoObjective(encoder, options)


def build(checkpoint: Any = None, **options: Any) -> nn.Module:
    """A 3D-ResNet18 (GroupNorm by default); with ``checkpoint=PATH`` the weights of a moco checkpoint."""
    return load_pretrained(checkpoint, NAME, options, lambda given, saved: build_resnet3d(given, {**DEFAULTS, **saved}))


@hookimpl
def register_encoders(register):
    register(
        EncoderSpec(
            name=NAME,
            build=build,
            description="3D-ResNet18 pretrained by MoCo (InfoNCE, EMA key encoder, queue, temporal persistency)",
            pretrain=PretrainScheme(
                sampling="pair", build_objective=build_objective, defaults=SCHEME_DEFAULTS, hflip=False
            ),
        )
    )
