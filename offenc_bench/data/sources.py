"""Video sources: find the videos under a path, probe them, and read frames from them.

:func:`open_source` recognises four layouts (checked in this order):

* **corpus**: a folder written by ``offenc-bench make-videos`` (``corpus.json``, ``videos/*.mp4``,
  ``labels/*.npz``); the only layout with labels, and its videos carry the corpus' train/val split;
* **BDD100K**: ``videos/train`` and/or ``videos/val`` holding ``.mov``/``.mp4`` files; the split is the
  folder name;
* **video files**: a video file, or any folder searched recursively for ``.mp4 .mov .avi .mkv .webm``;
* **frame folders**: a folder whose subfolders each hold one video as sorted ``.png``/``.jpg`` images
  (natural order, so ``frame2`` comes before ``frame10``), or a folder of images itself.

Outside the corpus and BDD100K every video is in split ``"train"``.

Every video is probed when the source opens (its first frame is decoded); unreadable ones are skipped with
an :class:`UnreadableVideoWarning` naming each, then one warning with the count. A source with no readable
video is a ``ValueError`` naming the folder. Frames that fail further in are found by
:mod:`offenc_bench.data.scan` before sampling, and clips avoid them.

Frames are read by :class:`FrameReader` (one per process; it keeps a few containers open): video files
through PyAV, seeking to the keyframe before the first wanted frame and decoding only up to the last, and
swscale doing the resize; images through Pillow.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import warnings
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".webm")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
#: ``corpus.json``'s ``format`` field, written by :mod:`offenc_bench.data.corpus`.
CORPUS_FORMAT = "offenc-bench-video-corpus"
SPLITS = ("train", "val")


class UnreadableVideoWarning(UserWarning):
    """A video (file or frame folder) could not be opened or decoded and is left out."""


class DecodeError(RuntimeError):
    """Frames of a video that probed fine could not be read (a damaged stretch, a short file).

    ``missing`` holds the indices of the wanted frames that did not decode, when the reader knows them
    (the rest of the video may still be sampled); empty when the whole video failed (it cannot be opened).
    """

    def __init__(self, message: str, missing: Sequence[int] = ()) -> None:
        super().__init__(message)
        self.missing = tuple(missing)


@dataclass(frozen=True)
class Video:
    """One video of a source.

    Attributes:
        name: its path relative to the source's root (unique within the source).
        path: the video file, or the folder of frame images.
        frames: number of frames.
        fps: frames per second, or ``None`` when unknown (frame folders).
        width, height: frame size in pixels.
        split: ``"train"``, ``"val"`` or another BDD100K folder name.
        frame_files: for frame folders, the image files in order; empty for video files.
        labels: the corpus' ``labels/<name>.npz`` for this video, else ``None``.
        bad_frames: indices of frames that do not decode, sorted (found by
            :func:`offenc_bench.data.scan.scan_videos`; empty until scanned, or when every frame is good).
    """

    name: str
    path: Path
    frames: int
    fps: float | None
    width: int
    height: int
    split: str = "train"
    frame_files: tuple[Path, ...] = ()
    labels: Path | None = None
    bad_frames: tuple[int, ...] = ()

    @property
    def seconds(self) -> float | None:
        """Duration, when the frame rate is known."""
        return self.frames / self.fps if self.fps else None


@dataclass
class VideoSource:
    """The readable videos under ``root``, found by :func:`open_source`.

    Attributes:
        root: the path it was opened from.
        kind: ``"corpus"``, ``"bdd100k"``, ``"videos"`` or ``"frames"``.
        videos: the readable videos, sorted by name.
        skipped: ``(path, reason)`` of each unreadable video left out.
        info: the corpus' ``corpus.json`` (empty for other kinds).
    """

    root: Path
    kind: str
    videos: list[Video]
    skipped: list[tuple[Path, str]] = field(default_factory=list)
    info: dict = field(default_factory=dict)
    _files: list[Path] = field(default_factory=list, repr=False)

    @property
    def splits(self) -> list[str]:
        """The split names present, sorted."""
        return sorted({v.split for v in self.videos})

    @property
    def has_labels(self) -> bool:
        """Whether any video has per-frame labels (a make-videos corpus)."""
        return any(v.labels is not None for v in self.videos)

    def select(self, split: str | None) -> list[Video]:
        """The videos of ``split`` (``None`` or ``"all"``: every video); ``ValueError`` if there are none."""
        if split in (None, "all"):
            return list(self.videos)
        chosen = [v for v in self.videos if v.split == split]
        if not chosen:
            raise ValueError(
                f"no {split!r} videos in {self.root} ({self.kind}); its splits are {self.splits}. "
                "Pass split='all' to use every video, or use a corpus/BDD100K layout for a held-out split"
            )
        return chosen

    def fingerprint(self) -> str:
        """A sha256 hex digest that identifies the data (pretraining cache keys and run ids use it).

        A make-videos corpus is identified by what it was rendered from and what it shows: the bytes of
        ``corpus.json`` (generator, settings, every video's route, options and look) and of every labels
        file, and the video names. Not by the H.264 files' bytes: two renders of one recipe differ by a
        few pixel levels in some frames (and so in file size), and hashing them would make every fresh
        render, on every clone, a cache miss that redoes the pretraining and every run built on it.

        Any other source is identified by every file's relative name, size and mtime (hashing a
        BDD100K-sized folder on every open is not an option). Unreadable files count too, so replacing
        one changes the fingerprint; a copy elsewhere keeps names and sizes but not mtimes, so it
        fingerprints differently (a cache miss, never a wrong hit).
        """
        base = self.root if self.root.is_dir() else self.root.parent
        if self.kind == "corpus":
            digest = hashlib.sha256(b"offenc-bench-source-v2\ncorpus\n")
            for path in sorted(self._files):
                name = path.relative_to(base).as_posix()
                content = path.read_bytes() if path.suffix in (".json", ".npz") else b""
                digest.update(f"{name}\0{len(content)}\n".encode() + content)
            return digest.hexdigest()
        digest = hashlib.sha256(f"offenc-bench-source-v1\n{self.kind}\n".encode())
        for path in sorted(self._files):
            stat = path.stat()
            name = path.relative_to(base).as_posix()
            digest.update(f"{name}\0{stat.st_size}\0{stat.st_mtime_ns}\n".encode())
        return digest.hexdigest()

    def __len__(self) -> int:
        return len(self.videos)


# -- opening -------------------------------------------------------------------------------------------------


def open_source(path: str | os.PathLike) -> VideoSource:
    """Find and probe the videos under ``path`` (see the module docstring for the layouts).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: no readable video in it (the message names the folder and what was skipped).
    """
    root = Path(path).expanduser()
    if not root.exists():
        raise FileNotFoundError(f"video source {str(root)!r} does not exist")
    if not root.is_file() and not root.is_dir():  # a FIFO, a device, a socket: never opened
        raise ValueError(f"{root} is neither a video file nor a folder of videos or frames")
    if root.is_file():
        if root.suffix.lower() not in VIDEO_EXTENSIONS:
            raise ValueError(f"{root} is not a video file ({', '.join(VIDEO_EXTENSIONS)})")
        return _probe_all(root, "videos", [(root, root.name, "train")])
    if (root / "corpus.json").is_file():
        return _open_corpus(root)
    bdd = root / "videos"
    if any((bdd / split).is_dir() for split in SPLITS):
        entries = []
        for folder in sorted(p for p in bdd.iterdir() if p.is_dir()):
            entries += [(f, f.relative_to(root).as_posix(), folder.name) for f in _video_files(folder)]
        return _probe_all(root, "bdd100k", entries)
    files = _video_files(root)
    if files:
        return _probe_all(root, "videos", [(f, f.relative_to(root).as_posix(), "train") for f in files])
    folders = _frame_folders(root)
    if folders:
        return _probe_all(
            root, "frames", [(d, d.relative_to(root).as_posix() or d.name, "train") for d in folders]
        )
    raise ValueError(
        f"no videos found in {root}: expected video files ({' '.join(VIDEO_EXTENSIONS)}), a BDD100K layout "
        "(videos/train, videos/val), folders of frame images (.png/.jpg), or a corpus from "
        "`offenc-bench make-videos`"
    )


def _open_corpus(root: Path) -> VideoSource:
    index = root / "corpus.json"
    try:
        info = json.loads(index.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{index} is not readable JSON ({error}); rewrite it with make-videos") from error
    found = info.get("format") if isinstance(info, dict) else None
    if found != CORPUS_FORMAT:
        raise ValueError(f"{index}: field 'format' must be {CORPUS_FORMAT!r}, got {found!r}")
    entries, labels = [], {}
    for k, item in enumerate(info.get("videos", [])):
        if not isinstance(item, dict) or not {"name", "file"} <= set(item):
            raise ValueError(
                f"{index}: videos[{k}] needs the fields 'name' and 'file'; rewrite it with make-videos"
            )
        file = root / "videos" / item["file"]
        entries.append((file, item["name"], item.get("split", "train")))
        label_file = root / "labels" / f"{item['name']}.npz"
        labels[item["name"]] = label_file if label_file.is_file() else None
    source = _probe_all(root, "corpus", entries, extra_files=[index, *filter(None, labels.values())])
    source.info = info
    source.videos = [replace(v, labels=labels.get(v.name)) for v in source.videos]
    missing = [v.name for v in source.videos if v.labels is None]
    if missing:
        warnings.warn(
            f"{len(missing)} corpus videos in {root} have no labels file: {missing[:5]}", stacklevel=3
        )
    return source


def _video_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.suffix.lower() in VIDEO_EXTENSIONS and p.is_file())


def _natural_key(path: Path) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def _images(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file()]
    return sorted(files, key=_natural_key)


def _frame_folders(root: Path) -> list[Path]:
    if _images(root):
        return [root]
    return sorted(d for d in root.rglob("*") if d.is_dir() and _images(d))


def _probe_all(
    root: Path, kind: str, entries: Sequence[tuple[Path, str, str]], extra_files: Sequence[Path] = ()
) -> VideoSource:
    videos, skipped, files = [], [], list(extra_files)
    for path, name, split in entries:
        try:
            if path.is_dir():
                images = _images(path)
                files += images
                video = _probe_frames(path, name, split, images)
            else:
                files.append(path)
                video = _probe_file(path, name, split)
        except Exception as error:  # any failure to open or decode means: leave this video out
            reason = f"{type(error).__name__}: {error}"
            skipped.append((path, reason))
            warnings.warn(f"skipping unreadable video {path}: {reason}", UnreadableVideoWarning, stacklevel=3)
            continue
        videos.append(video)
    if skipped:
        warnings.warn(
            f"skipped {len(skipped)} of {len(entries)} videos in {root} as unreadable",
            UnreadableVideoWarning,
            stacklevel=3,
        )
    if not videos:
        raise ValueError(
            f"no decodable video in {root}: {len(skipped)} found, all unreadable"
            + (f" (first: {skipped[0][0]}: {skipped[0][1]})" if skipped else "")
        )
    videos.sort(key=lambda v: v.name)
    return VideoSource(root=root, kind=kind, videos=videos, skipped=skipped, _files=files)


def _probe_file(path: Path, name: str, split: str) -> Video:
    import av

    with av.open(str(path)) as container:
        if not container.streams.video:
            raise ValueError("no video stream")
        stream = container.streams.video[0]
        rate = stream.average_rate or stream.guessed_rate
        fps = float(rate) if rate else None
        frames = int(stream.frames or 0)
        if frames <= 0:  # containers without a frame count (mkv, webm): estimate from the duration
            if stream.duration is not None and stream.time_base is not None:
                seconds = float(stream.duration * stream.time_base)
            else:
                seconds = (container.duration or 0) / 1e6
            # One frame short of the estimate, so rounding never promises a frame that is not there.
            frames = int(math.floor(seconds * fps)) - 1 if fps else 0
        first = next(container.decode(stream), None)
        if first is None:
            raise ValueError("no decodable frame")
        if frames <= 0 or fps is None:
            raise ValueError("unknown frame count or frame rate")
        return Video(name, path, frames, fps, first.width, first.height, split)


def _probe_frames(folder: Path, name: str, split: str, images: list[Path]) -> Video:
    from PIL import Image

    with Image.open(images[0]) as image:
        image.load()  # decode it now: a truncated file fails here, not in a worker
        width, height = image.size
    return Video(name, folder, len(images), None, width, height, split, frame_files=tuple(images))


# -- reading frames ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Box:
    """A crop rectangle in fractions of the frame: left, top, width, height (all in [0, 1])."""

    x0: float
    y0: float
    w: float
    h: float


class FrameReader:
    """Reads chosen frames of a :class:`Video`, cropped and resized to a square; one per process.

    Keeps up to ``max_open`` containers open (least recently used closed first), so clips drawn from the
    same videos skip the container setup. Not thread-safe; never share one across processes (each
    DataLoader worker builds its own after it starts).
    """

    def __init__(self, max_open: int = 16) -> None:
        self.max_open = max_open
        self._open: OrderedDict[Path, object] = OrderedDict()

    def read(self, video: Video, indices: Sequence[int], box: Box, size: int) -> tuple[np.ndarray, Box]:
        """Frames ``indices`` of ``video``, the region ``box`` of each resized to ``size`` x ``size``.

        Returns uint8 ``(len(indices), size, size, 3)`` RGB and the box actually cut (video files round
        it to whole pixels of the rescaled frame; labels must use this one). Raises :class:`DecodeError`.
        """
        if video.frame_files:
            return self._read_images(video, indices, box, size), box
        return self._read_video(video, indices, box, size)

    def close(self) -> None:
        """Close every open container."""
        while self._open:
            _, container = self._open.popitem()
            container.close()

    def _read_images(self, video: Video, indices: Sequence[int], box: Box, size: int) -> np.ndarray:
        from PIL import Image

        out = np.empty((len(indices), size, size, 3), dtype=np.uint8)
        failed: dict[int, str] = {}
        for k, i in enumerate(indices):
            file = video.frame_files[i]
            try:
                with Image.open(file) as image:
                    w, h = image.size
                    region = (box.x0 * w, box.y0 * h, (box.x0 + box.w) * w, (box.y0 + box.h) * h)
                    # Pillow resizes straight from the region, antialiased (no full-size copy).
                    out[k] = np.asarray(image.convert("RGB").resize((size, size), Image.BILINEAR, box=region))
            except Exception as error:  # Pillow raises many types for a damaged image; each means: missing
                failed.setdefault(i, f"{file.name}: {type(error).__name__}: {error}")
        if failed:
            first = next(iter(failed.values()))
            raise DecodeError(f"{video.path}: {len(failed)} frame(s) did not decode (first: {first})",
                              missing=sorted(failed))
        return out

    def _container(self, path: Path):
        import av

        container = self._open.pop(path, None)
        if container is None:
            container = av.open(str(path))
            one_decoding_thread(container.streams.video[0])
            if len(self._open) >= self.max_open:
                _, oldest = self._open.popitem(last=False)
                oldest.close()
        self._open[path] = container
        return container

    def _read_video(
        self, video: Video, indices: Sequence[int], box: Box, size: int
    ) -> tuple[np.ndarray, Box]:
        # swscale resizes the whole frame so the box becomes size x size, then numpy cuts it out.
        sw, sh = max(round(size / box.w), size), max(round(size / box.h), size)
        c0 = min(max(round(box.x0 * sw), 0), sw - size)
        r0 = min(max(round(box.y0 * sh), 0), sh - size)
        cut = Box(c0 / sw, r0 / sh, size / sw, size / sh)
        wanted = {i: k for k, i in enumerate(indices)}  # frame index -> first slot wanting it
        out = np.empty((len(indices), size, size, 3), dtype=np.uint8)
        try:
            got = self._decode(video, sorted(wanted), sw, sh)
        except DecodeError:
            raise
        except Exception as error:  # PyAV's errors (damaged packets, I/O): drop the container, report
            self._drop(video.path)
            raise DecodeError(f"{video.path}: {type(error).__name__}: {error}") from error
        for k, i in enumerate(indices):
            out[k] = got[i][r0 : r0 + size, c0 : c0 + size]
        return out, cut

    def _drop(self, path: Path) -> None:
        container = self._open.pop(path, None)
        if container is not None:
            container.close()

    def _decode(self, video: Video, wanted: list[int], sw: int, sh: int) -> dict[int, np.ndarray]:
        container = self._container(video.path)
        stream = container.streams.video[0]
        fps, base = video.fps, stream.time_base
        start = stream.start_time or 0
        first, last, want = wanted[0], wanted[-1], set(wanted)
        got: dict[int, np.ndarray] = {}
        # A container may land after the wanted frame when seeking; then seek again a second earlier.
        for back in (0.0, 1.0, math.inf):
            seconds = max(first / fps - back, 0.0)
            container.seek(start + int(seconds / base), stream=stream, backward=True, any_frame=False)
            earliest = None
            for frame in decode_cleanly(container, stream):
                index = frame_number(frame, start, base, fps)
                if index is None:
                    raise DecodeError(f"{video.path}: frames without timestamps cannot be seeked")
                earliest = index if earliest is None else earliest
                if index in got or index not in want:
                    if index >= last:
                        break
                    continue
                got[index] = frame.to_ndarray(
                    width=sw, height=sh, format="rgb24", interpolation="AREA", threads=1
                )
                if index >= last:
                    break
            if len(got) == len(wanted) or earliest is None or earliest <= first:
                break
        missing = [i for i in wanted if i not in got]
        if missing:
            raise DecodeError(
                f"{video.path}: frames {missing[:4]}{' ...' if len(missing) > 4 else ''} of {video.frames} "
                "could not be decoded (a damaged stretch, a truncated file or a wrong frame count)",
                missing=missing,
            )
        return got


def one_decoding_thread(stream) -> None:
    """Decode ``stream`` on one thread: parallelism comes from the loader's worker processes, and a parent
    holding live FFmpeg threads when the DataLoader forks its workers can deadlock them."""
    stream.codec_context.thread_type, stream.codec_context.thread_count = "NONE", 1


def frame_number(frame, start: int, base, fps: float) -> int | None:
    """The index of a decoded ``frame`` in its video (from its timestamp, the stream's ``start_time``
    ``start`` and ``time_base`` ``base``), or ``None`` when it carries no timestamp."""
    return round(float((frame.pts - start) * base) * fps) if frame.pts is not None else None


def decode_cleanly(container, stream) -> Iterator:
    """The frames of ``stream`` from the container's position on, leaving out those that did not decode.

    Packet by packet, so one damaged packet costs its frames, not the rest of the video (PyAV's
    ``container.decode`` ends at the first error). A frame that comes out after a failed packet and before
    the next keyframe is left out too: the decoder paints it from the data it lost, so it decodes without
    an error but shows the wrong picture. A read error (a truncated file) ends the stream.
    """
    import av

    packets = container.demux(stream)
    tainted = False
    while True:
        try:
            packet = next(packets)
        except StopIteration:
            return
        except av.error.FFmpegError:  # the container cannot be read further: what follows is lost
            return
        try:
            frames = stream.decode(packet)
        except av.error.FFmpegError:
            tainted = True
            continue
        for frame in frames:
            if frame.key_frame:
                tainted = False
            if not tainted:
                yield frame
