"""Frame-level health of videos: which frames decode, found once before any clip is sampled.

A video that opens (:func:`offenc_bench.data.sources.open_source` decodes its first frame) can still fail
part-way: a damaged stretch of an mp4, a truncated tail, one corrupt PNG in a frame folder.
:func:`scan_videos` decodes every frame of each video once and records the ones that did not decode in
:attr:`Video.bad_frames`; :class:`offenc_bench.data.clips.ClipDataset` then draws clips only from the
unbroken runs of good frames, so a bad frame costs the clips that would hold it, not the whole video.

A video file is decoded packet by packet without colour conversion or resizing
(:func:`~offenc_bench.data.sources.decode_cleanly`; about 15,000 frames/s at 48 px on one core, a few
hundred at 720p); a frame folder's images are each loaded. Results are kept per file for the life of the
process (keyed by path, size and modification time), so the probe and several pretraining schemes in one
``run`` scan a corpus once. At BDD100K's size (70,000 videos of 40 s at 720p) a scan takes hours on a
laptop: pass ``scan=False`` to :func:`~offenc_bench.data.clips.make_loader` there, and frames found bad
while sampling are still skipped (each worker learns them on its own).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

from offenc_bench.data.sources import (
    UnreadableVideoWarning,
    Video,
    decode_cleanly,
    frame_number,
    one_decoding_thread,
)

#: (path, size, mtime_ns) of a video file or of every image of a frame folder -> its bad frames
_SCANNED: dict[tuple, tuple[int, ...]] = {}


def scan_videos(
    videos: Sequence[Video], progress: Callable[[int, int], None] | None = None
) -> list[Video]:
    """``videos`` with :attr:`Video.bad_frames` filled in, in the same order.

    Warns once per damaged video and process (:class:`UnreadableVideoWarning`): how many of its frames
    did not decode, which ones, and how many are left to sample from. ``progress(done, total)`` is called after
    each video.
    """
    out = []
    for done, video in enumerate(videos, start=1):
        key = _key(video)
        bad = _SCANNED.get(key)
        if bad is None:  # warn when first found: a second loader on the same files says nothing new
            bad = _SCANNED[key] = _bad_frames(video)
            if bad:
                warnings.warn(damage_summary(video, bad), UnreadableVideoWarning, stacklevel=3)
        out.append(replace(video, bad_frames=bad))
        if progress is not None:
            progress(done, len(videos))
    return out


def damage_summary(video: Video, bad: Sequence[int]) -> str:
    """One line on a damaged video: ``"video a.mp4: 9 of 40 frames did not decode (19-27); clips avoid
    them"``."""
    return (f"video {video.path}: {len(bad)} of {video.frames} frames did not decode ({frame_ranges(bad)}); "
            "clips avoid them")


def frame_ranges(indices: Sequence[int], limit: int = 4) -> str:
    """Sorted frame indices as ranges, ``"3, 19-27, 40-143"``; after ``limit`` ranges, ``", ..."``."""
    runs: list[list[int]] = []
    for i in indices:
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    text = [f"{a}" if a == b else f"{a}-{b}" for a, b in runs[:limit]]
    return ", ".join(text) + (", ..." if len(runs) > limit else "")


def good_runs(video: Video) -> list[tuple[int, int]]:
    """``(start, length)`` of each maximal run of consecutive good frames of ``video``, in order."""
    runs, start = [], 0
    for bad in (*video.bad_frames, video.frames):
        if bad > start:
            runs.append((start, bad - start))
        start = max(start, bad + 1)
    return runs


def _key(video: Video) -> tuple:
    files = video.frame_files or (video.path,)
    stats = []
    for file in files:
        try:
            stat = Path(file).stat()
            stats.append((str(file), stat.st_size, stat.st_mtime_ns))
        except OSError:
            stats.append((str(file), -1, -1))
    return tuple(stats)


def _bad_frames(video: Video) -> tuple[int, ...]:
    if video.frame_files:
        return _bad_images(video.frame_files)
    return _bad_video_frames(video)


def _bad_images(files: Sequence[Path]) -> tuple[int, ...]:
    from PIL import Image

    bad = []
    for i, file in enumerate(files):
        try:
            with Image.open(file) as image:
                image.load()
        except Exception:  # Pillow raises many types for a damaged image; each means: this frame is bad
            bad.append(i)
    return tuple(bad)


def _bad_video_frames(video: Video) -> tuple[int, ...]:
    import av

    good: set[int] = set()
    try:
        with av.open(str(video.path)) as container:
            stream = container.streams.video[0]
            one_decoding_thread(stream)
            start, base = stream.start_time or 0, stream.time_base
            for order, frame in enumerate(decode_cleanly(container, stream)):
                # FrameReader's numbering; frames without a timestamp count in order
                index = frame_number(frame, start, base, video.fps)
                good.add(order if index is None else index)
    except (av.error.FFmpegError, OSError):  # it opened when probed; now it does not: nothing is good
        good.clear()
    return tuple(i for i in range(video.frames) if i not in good)
