"""Clip sampling: endless batches of clips, pairs, sequences or labelled clips for a pretraining scheme.

A **clip** is ``frames`` frames ``stride`` apart, oldest first, resized to ``image_size`` (the centred
square of the shorter side, or the augmentation's random resized crop), float32 ``(3, T, H, W)`` in [0, 1].
Where a clip starts is uniform over all the frames of the split (longer videos are drawn more often).

* ``"clip"``: ``{"clips"}``.
* ``"pair"`` (temporal persistency): ``{"clips", "positives", "video"}``, two clips of one video whose
  starts are ``min_gap`` to ``max_gap`` frames apart (default: from one clip span, so they share no frame,
  up to the whole video), which of the two comes first at random, each augmented independently, and
  ``video``, the int64 video id (below; so a contrastive scheme can tell which keys are not negatives).
* ``"sequence"`` (DPC): ``{"blocks"}`` ``(N, 3, T, H, W)``, ``blocks`` consecutive non-overlapping clips
  (block ``j`` starts ``j * frames * stride`` frames after the first) with one augmentation for the whole
  sequence, so predicting the next block's features is about motion, not a change of colour.
* ``"labelled"`` (make-videos corpora): ``{"clips", "drivable", "lanes", "boxes"}``, the masks uint8
  ``(H, W)`` and the boxes float32 ``(max_boxes, 5)`` (class, cx, cy, w, h in [0, 1]; class -1 pads) of
  the clip's last frame, cropped and flipped with it. ``targets=True`` adds that frame's ground truth
  ``lateral_offset`` (m, positive left), ``heading_error`` (rad, positive left), ``gap_ahead`` (m,
  capped) and, where the corpus has it (labels since 2026-12-24), ``curvature_ahead`` (1/m, positive left), and where the corpus has them (make-videos version 2) the probe's targets in image units
  ``probe_lateral_offset``, ``probe_heading_error``, ``probe_gap_ahead``, ``probe_road_offset`` (see
  ``corpus.json``'s ``probe_units``), float32 scalars, mirrored in sign by a flip, and ``video``, the
  int64 video id (so a probe can keep one video's near-duplicate clips in one cross-validation fold).

A **video id** is the index of the video among all the source's videos (``VideoSource.videos``, sorted by
name), whatever the split: unique across the corpus, the same in every worker and every loader.

The DataLoader collates these into batches (a leading ``B``). Workers are separate processes, each with
its own frame reader and random stream ``(seed, worker, epoch)``, so for a seed the batches are the same
on every run; with ``num_workers=0`` everything runs in the calling process.
"""

from __future__ import annotations

import math
import warnings
from collections import OrderedDict
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from offenc_bench.contracts import CLIP_FRAMES, SAMPLINGS
from offenc_bench.data.augment import AugmentConfig, ClipAugment, apply_colour, crop_boxes, crop_mask, draw
from offenc_bench.data.scan import frame_ranges, good_runs, scan_videos
from offenc_bench.data.sources import (
    DecodeError,
    FrameReader,
    UnreadableVideoWarning,
    Video,
    VideoSource,
    open_source,
)

#: Ground-truth arrays of a corpus' labels that ``targets=True`` adds to labelled samples (and their sign
#: under a horizontal flip).
TARGETS = {"lateral_offset": -1.0, "heading_error": -1.0, "curvature_ahead": -1.0, "gap_ahead": 1.0,
           "probe_lateral_offset": -1.0,
           "probe_heading_error": -1.0, "probe_gap_ahead": 1.0, "probe_road_offset": -1.0}
#: Bytes of decoded labels kept per worker, least recently used dropped first: a whole small corpus (the
#: quick suite's 87 videos take ~10 MB) stays decoded, where a cache of 6 files missed on nearly every
#: random draw (5,440 loads for 5,440 samples, 21 s of a 5-minute quick run); a full-size corpus' video
#: labels are a few MB each.
LABEL_CACHE_BYTES = 256 * 2**20


class NoUsableVideoError(ValueError):
    """No video has a stretch of good frames long enough for the sampling.

    Raised where the loader is made (after the scan), or inside a DataLoader worker when frames fail
    while sampling; there PyTorch re-raises it in the training process with the worker's traceback in
    the message, and :func:`worker_error_message` gets our sentence back out of it.
    """


def worker_error_message(error: BaseException) -> str:
    """``error``'s own message, also when a DataLoader worker raised it (the last line of the traceback
    PyTorch puts in the message, less the exception's name)."""
    text = str(error).strip()
    if "Original Traceback" not in text:
        return text
    last = text.splitlines()[-1]
    return last.split(": ", 1)[1] if ": " in last else last


@dataclass(frozen=True)
class Segment:
    """A run of consecutive good frames of a video: frames ``start`` to ``start + frames - 1``."""

    video: Video
    start: int
    frames: int


@dataclass(frozen=True)
class SamplingConfig:
    """What :class:`ClipDataset` draws; see the module docstring (checked by :func:`make_loader`)."""

    sampling: str
    image_size: int = 64
    frames: int = CLIP_FRAMES
    stride: int = 2
    blocks: int = 3
    min_gap: int | None = None
    max_gap: int | None = None
    hflip: bool = True
    max_boxes: int = 32
    targets: bool = False

    @property
    def span(self) -> int:
        """Frames from a clip's first to its last, inclusive."""
        return (self.frames - 1) * self.stride + 1

    @property
    def gaps(self) -> tuple[int, float]:
        """Allowed distance between a pair's starts, in frames."""
        low = self.frames * self.stride if self.min_gap is None else self.min_gap
        return low, math.inf if self.max_gap is None else self.max_gap

    def needed(self) -> int:
        """The fewest frames a video needs to give one sample."""
        if self.sampling == "pair":
            return self.span + self.gaps[0]
        if self.sampling == "sequence":
            return (self.blocks * self.frames - 1) * self.stride + 1
        return self.span


class ClipDataset(IterableDataset):
    """An endless stream of samples (dicts of tensors, no batch axis) drawn from ``videos``.

    A sample comes from one **segment**: a run of consecutive good frames of a video (the whole video
    unless :attr:`Video.bad_frames` lists some), so no clip holds a frame that did not decode. Segments
    too short for the sampling are left out, and a video with none is left out with a warning naming it.
    Frames that fail while sampling (a video changed since it was scanned, or one never scanned) join
    the video's bad frames in that worker, with a warning, and the sample is drawn again; a video that
    cannot be opened at all is dropped. When nothing is left, :class:`NoUsableVideoError`.
    """

    def __init__(
        self,
        videos: list[Video],
        config: SamplingConfig,
        augment: AugmentConfig,
        seed: int = 0,
        video_ids: Mapping[str, int] | None = None,
    ) -> None:
        """``video_ids``: each video's id by name (:func:`make_loader`: the source-wide ids of the module
        docstring); ``None`` numbers ``videos`` in order."""
        self.config, self.augment, self.seed = config, augment, seed
        if video_ids is None:
            video_ids = {v.name: i for i, v in enumerate(videos)}
        self._video_index = dict(video_ids)
        need = config.needed()
        if config.sampling == "labelled":
            unlabelled = [v for v in videos if v.labels is None]
            videos = [v for v in videos if v.labels is not None]
            if unlabelled and videos:
                warnings.warn(
                    f"{len(unlabelled)} videos without labels are left out of 'labelled' sampling",
                    stacklevel=3,
                )
        usable = {v.name for v in videos if self._segments(v)}
        short = [v for v in videos if v.name not in usable]
        self.videos = [v for v in videos if v.name in usable]
        if short and self.videos:
            damaged = sum(1 for v in short if v.bad_frames)
            warnings.warn(
                f"{len(short)} of {len(videos)} videos have no run of {need} good frames, too few for "
                f"{config.sampling!r} sampling (frames={config.frames}, stride={config.stride})"
                f"{f'; {damaged} of them for damaged frames' if damaged else ''}; left out: "
                f"{', '.join(v.name for v in short[:5])}{' ...' if len(short) > 5 else ''}",
                stacklevel=3,
            )
        if not self.videos:
            damaged = [v for v in videos if v.bad_frames]
            if damaged:
                raise NoUsableVideoError(
                    f"no video has a run of {need} good frames, too few for {config.sampling!r} sampling "
                    f"({len(damaged)} of {len(videos)} have frames that do not decode); lower stride, "
                    "frames, blocks or min_gap, or replace the damaged videos"
                )
            raise NoUsableVideoError(
                f"no video is long enough for {config.sampling!r} sampling: it needs {need} frames; "
                "lower stride, frames, blocks or min_gap, or use longer videos"
            )
        self._epoch = 0
        self._reader: FrameReader | None = None
        self._labels: OrderedDict[str, dict[str, np.ndarray]] = OrderedDict()
        self._label_bytes = 0

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        info = get_worker_info()
        worker = info.id if info is not None else 0
        self._epoch += 1  # a new pass (iter() again) continues with fresh draws, still reproducible
        rng = np.random.default_rng([self.seed, worker, self._epoch])
        if self._reader is None:
            self._reader = FrameReader()
        segments = [segment for video in self.videos for segment in self._segments(video)]
        cumulative = self._cumulative(segments)
        while True:
            # Weighted by the number of possible starts, so every moment of footage is equally likely.
            segment = segments[int(np.searchsorted(cumulative, rng.random() * cumulative[-1], side="right"))]
            try:
                with _one_thread():
                    sample = self.sample(segment, rng)
            except DecodeError as error:
                segments = self._after_failure(segments, segment.video, error)
                if not segments:
                    raise NoUsableVideoError(
                        f"every video failed to decode while sampling (last: {error}); check the files "
                        "with `ffprobe`, or leave the damaged ones out"
                    ) from error
                cumulative = self._cumulative(segments)
                continue
            yield sample

    def _segments(self, video: Video) -> list[Segment]:
        need = self.config.needed()
        return [Segment(video, start, length) for start, length in good_runs(video) if length >= need]

    def _after_failure(self, segments: list[Segment], video: Video, error: DecodeError) -> list[Segment]:
        """``segments`` without ``video``'s frames that just failed (or without ``video`` when it cannot
        be read at all), with a warning that says which."""
        others = [s for s in segments if s.video.name != video.name]
        if not error.missing:
            warnings.warn(f"dropping video {video.path} from sampling: {error}", UnreadableVideoWarning,
                          stacklevel=3)
            return others
        bad = tuple(sorted({*video.bad_frames, *error.missing}))
        damaged = replace(video, bad_frames=bad)
        kept = self._segments(damaged)
        warnings.warn(
            f"video {video.path}: frames {frame_ranges(error.missing)} did not decode while sampling; "
            + (f"sampling from its other {len(kept)} good stretch(es)" if kept else "dropping it from sampling"),
            UnreadableVideoWarning,
            stacklevel=3,
        )
        return others + kept

    def _cumulative(self, segments: list[Segment]) -> np.ndarray:
        need = self.config.needed()
        return np.cumsum([s.frames - need + 1 for s in segments], dtype=np.float64)

    # -- one sample --------------------------------------------------------------------------------------

    def sample(self, segment: Segment, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """One sample from ``segment`` (all its frames decode), as documented in the module docstring."""
        cfg, video, offset = self.config, segment.video, segment.start
        if cfg.sampling == "pair":
            low, high = cfg.gaps
            room = segment.frames - cfg.span
            gap = int(rng.integers(low, min(high, room) + 1))
            first = offset + int(rng.integers(0, room - gap + 1))
            starts = [first, first + gap] if rng.random() < 0.5 else [first + gap, first]
            a, _ = self._clip(video, self._indices(starts[0]), rng)
            b, _ = self._clip(video, self._indices(starts[1]), rng)
            return {"clips": a, "positives": b, "video": self._video_id(video)}
        if cfg.sampling == "sequence":
            block = cfg.frames * cfg.stride
            first = offset + int(rng.integers(0, segment.frames - cfg.needed() + 1))
            indices = [i for j in range(cfg.blocks) for i in self._indices(first + j * block)]
            clip, _ = self._clip(video, indices, rng)  # (3, N*T, H, W), one augmentation for all
            blocks = clip.reshape(3, cfg.blocks, cfg.frames, cfg.image_size, cfg.image_size)
            return {"blocks": blocks.permute(1, 0, 2, 3, 4).contiguous()}
        first = offset + int(rng.integers(0, segment.frames - cfg.span + 1))
        indices = self._indices(first)
        clip, aug = self._clip(video, indices, rng)
        if cfg.sampling == "clip":
            return {"clips": clip}
        return {"clips": clip, **self._labelled(video, indices[-1], aug)}

    def _indices(self, start: int) -> list[int]:
        return [start + k * self.config.stride for k in range(self.config.frames)]

    def _clip(
        self, video: Video, indices: list[int], rng: np.random.Generator
    ) -> tuple[torch.Tensor, ClipAugment]:
        aug = draw(self.augment, rng, video.width, video.height, self.config.hflip)
        frames, cut = self._reader.read(video, indices, aug.box, self.config.image_size)
        aug = ClipAugment(cut, aug.flip, aug.jitter, aug.gray)  # labels follow the box actually cut
        clip = torch.from_numpy(frames).permute(3, 0, 1, 2).float().div_(255)  # (3, T, H, W)
        if aug.flip:
            clip = clip.flip(-1)
        return apply_colour(clip, aug).contiguous(), aug

    def _labelled(self, video: Video, index: int, aug: ClipAugment) -> dict[str, torch.Tensor]:
        labels = self._load_labels(video)
        size, width = self.config.image_size, int(labels["mask_size"][1])
        out = {}
        for key in ("drivable", "lanes"):
            mask = np.unpackbits(labels[key][index], axis=-1, count=width)
            out[key] = torch.from_numpy(np.ascontiguousarray(crop_mask(mask, aug.box, size, aug.flip)))
        boxes = crop_boxes(labels["boxes"][index], aug.box, aug.flip, self.config.max_boxes, size=size)
        out["boxes"] = torch.from_numpy(boxes)
        if self.config.targets:
            for key, mirrored in TARGETS.items():
                if key not in labels:  # a corpus rendered before the probe labels existed
                    continue
                value = float(labels[key][index]) * (mirrored if aug.flip else 1.0)
                out[key] = torch.tensor(value, dtype=torch.float32)
            out["video"] = self._video_id(video)
        return out

    def _video_id(self, video: Video) -> torch.Tensor:
        return torch.tensor(self._video_index[video.name], dtype=torch.int64)

    def _load_labels(self, video: Video) -> dict[str, np.ndarray]:
        labels = self._labels.pop(video.name, None)
        if labels is None:
            try:
                with np.load(video.labels) as npz:
                    labels = {key: npz[key] for key in npz.files}
            except Exception as error:
                raise DecodeError(f"labels {video.labels}: {type(error).__name__}: {error}") from error
            self._label_bytes += _nbytes(labels)
            while self._labels and self._label_bytes > LABEL_CACHE_BYTES:
                _, dropped = self._labels.popitem(last=False)
                self._label_bytes -= _nbytes(dropped)
        self._labels[video.name] = labels
        return labels


def _nbytes(labels: dict[str, np.ndarray]) -> int:
    return sum(array.nbytes for array in labels.values())


@contextmanager
def _one_thread() -> Iterator[None]:
    """Run per-sample torch ops on one thread: on a clip they are too small to split, and handing them
    to a second thread made them several times slower (measured: 2.2 vs 0.4 ms for a 128 px clip)."""
    threads = torch.get_num_threads()
    if threads == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _scan(videos: list[Video]) -> list[Video]:
    """:func:`scan_videos`, with a progress bar when there are enough videos for it to take a while."""
    if len(videos) < 200:
        return scan_videos(videos)
    from rich.progress import Progress

    with Progress(transient=True) as bar:
        task = bar.add_task(f"checking the frames of {len(videos)} videos", total=len(videos))
        return scan_videos(videos, progress=lambda done, _: bar.update(task, completed=done))


def _collate(samples: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    with _one_thread():  # stacking is a copy: threads only add overhead here too
        return {key: torch.stack([sample[key] for sample in samples]) for key in samples[0]}


def _worker_init(_: int) -> None:
    # Each worker decodes and augments on one core; several threads per worker only fight each other.
    torch.set_num_threads(1)


def make_loader(
    source: VideoSource | str,
    sampling: str,
    *,
    image_size: int = 64,
    frames: int = CLIP_FRAMES,
    stride: int = 2,
    batch_size: int = 32,
    num_workers: int = 2,
    seed: int = 0,
    augment: AugmentConfig | None = None,
    hflip: bool = True,
    blocks: int = 3,
    split: str | None = "train",
    min_gap: int | None = None,
    max_gap: int | None = None,
    max_boxes: int = 32,
    targets: bool = False,
    prefetch: int = 4,
    pin_memory: bool = False,
    context: str | None = None,
    scan: bool = True,
) -> DataLoader:
    """An endless loader of batches for a scheme's ``sampling`` (see the module docstring).

    Args:
        source: a :class:`VideoSource` or a path for :func:`open_source`.
        sampling: one of ``"clip"``, ``"pair"``, ``"sequence"``, ``"labelled"``.
        image_size: output height and width (px).
        frames, stride: frames per clip and the step between them (in the video's frames).
        batch_size: samples per batch.
        num_workers: decoding processes (0: decode in the calling process).
        seed: the random stream; the same seed gives the same batches.
        augment: the augmentation; ``None`` means :class:`AugmentConfig` ``()`` (the SSL defaults);
            pass ``AugmentConfig.none()`` for plain centred clips.
        hflip: whether horizontal flips are allowed (the scheme's ``PretrainScheme.hflip``).
        blocks: clips per sequence (``"sequence"``).
        split: ``"train"``, ``"val"``, or ``None``/``"all"`` for every video.
        min_gap, max_gap: distance between a pair's starts, in frames (``"pair"``).
        max_boxes: box slots per labelled sample.
        targets: add the probe's ground truth to labelled samples.
        prefetch: batches each worker prepares ahead.
        pin_memory: pin batches (for a CUDA training loop).
        context: how worker processes start (``"fork"``, ``"forkserver"``, ``"spawn"``; default the
            platform's). Our own decoding is single-threaded, so forking is safe after it; a process that
            ran *threaded* FFmpeg work itself (PyAV's default ``to_ndarray`` scaling) must not fork: pass
            ``"forkserver"`` (its script then needs an ``if __name__ == "__main__":`` guard).
        scan: decode every frame of the split's videos first (:func:`offenc_bench.data.scan.scan_videos`),
            so clips avoid the frames that do not decode and a split with nothing usable fails here, not
            in a worker; one warning per damaged video. ``False`` skips it (BDD100K-sized sources, where
            it takes hours): bad frames are then found, and avoided, while sampling.

    Raises ``ValueError`` for a bad argument, and :class:`NoUsableVideoError` (a ``ValueError``) when no
    video of the split has enough good frames for one sample.

    ``iter(loader)`` never ends; take as many batches as needed.
    """
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling must be one of {', '.join(SAMPLINGS)}; got {sampling!r}")
    for name, value, low in (
        ("image_size", image_size, 8),
        ("frames", frames, 1),
        ("stride", stride, 1),
        ("batch_size", batch_size, 1),
        ("num_workers", num_workers, 0),
        ("blocks", blocks, 1),
        ("max_boxes", max_boxes, 1),
        ("prefetch", prefetch, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    if min_gap is not None and min_gap < 0 or max_gap is not None and max_gap < (min_gap or 0):
        raise ValueError(
            f"need 0 <= min_gap <= max_gap (in frames), got min_gap={min_gap}, max_gap={max_gap}"
        )
    if not isinstance(source, VideoSource):
        source = open_source(source)
    if sampling == "labelled" and not source.has_labels:
        raise ValueError(
            f"'labelled' sampling needs per-frame labels, which only a corpus written by "
            f"`offenc-bench make-videos` has; {source.root} is a {source.kind!r} source without labels"
        )
    config = SamplingConfig(
        sampling, image_size, frames, stride, blocks, min_gap, max_gap, hflip, max_boxes, targets
    )
    # Ids from every video of the source, not the split's: a val video's id is not a train video's.
    ids = {v.name: i for i, v in enumerate(source.videos)}
    videos = source.select(split)
    if scan:
        videos = _scan(videos)
    dataset = ClipDataset(videos, config, augment or AugmentConfig(), seed, ids)
    return DataLoader(
        dataset,
        batch_size=batch_size,
        num_workers=num_workers,
        collate_fn=_collate,
        worker_init_fn=_worker_init if num_workers else None,
        persistent_workers=num_workers > 0,
        prefetch_factor=prefetch if num_workers else None,
        pin_memory=pin_memory,
        multiprocessing_context=context if num_workers else None,
    )
