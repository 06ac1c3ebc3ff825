"""``make-videos``: a labelled driving-video corpus rendered from our simulators, for offline pretraining.

An autopilot drives the simulator (the built-in recorders' ``LaneKeepingAutopilot``, in
``offenc_bench.route_env.recording``: lane keeping with curvature
feed-forward and pure-pursuit feedback, weaving across the lane, lapses it recovers from, lane changes
towards traffic when there is room, steering noise; some videos start off-centre and turned, the others
after an unrecorded warm-up; a collision ends a video early) while a camera whose **appearance
differs from the RL environment's** records: every video draws its own scene look (ground, asphalt,
barrier and marking colours from one of several "biomes", car colours, world-fixed noise textures, light
level and colour, vignette, car shadows) and its own camera range (metres seen ahead of and behind the
car: the top-down view's "camera height"), none of them the RL env's, plus its own road (2-4 lanes, lane
width, shoulder), traffic density and speed on a random CARLA route. An encoder pretrained here and used
in the RL env therefore transfers zero-shot, as from BDD100K to CARLA in the paper.

Written under ``out``:

* ``videos/<name>.mp4``: H.264 (libx264; MPEG-4 part 2 where the PyAV wheel lacks it), ``fps`` frames
  per second, square ``image_size`` frames, a keyframe every second so clips seek fast;
* ``labels/<name>.npz``, per frame ``i`` of the video:

  - ``drivable``, ``lanes``: the masks of :class:`~offenc_bench.route_env.topdown.SceneLabels`
    (road between the edge lines / lane paint, not under a vehicle), bit-packed along the last axis with
    ``np.packbits``: uint8 ``(N, H, ceil(W / 8))``; ``mask_size`` = ``(H, W)``;
  - ``boxes``: float32 ``(N, K, 5)``: class (0 vehicle, 1 ego), cx, cy, w, h in [0, 1]; class -1 pads;
  - ground truth, float32 ``(N,)``: ``lateral_offset`` (m from the lane centre, positive left),
    ``heading_error`` (rad, positive left), ``gap_ahead`` (m bumper to bumper to the vehicle in the
    ego's path, capped at :data:`GAP_CAP`), ``speed`` (m/s), ``steering`` (command in [-1, 1]), ``s`` (m
    along the route); int8 ``lane`` (0 = rightmost);
  - the linear probe's targets (:data:`PROBE_LABELS`), float32 ``(N,)``, in units the frame shows:
    ``probe_lateral_offset``, ``probe_heading_error``, ``probe_gap_ahead``, ``probe_road_offset`` (from
    the road's centre line). ``highway``: pixels of the top-down frame (``highway_probe_targets``; the
    gap capped at ``GAP_CAP_FRACTION`` of the frame); ``bullet``: pixels of the first-person image but
    for the gap, in metres (``bullet_probe_targets`` says why). ``corpus.json`` describes
    each (``labels``) and gives its unit (``probe_units``);

* ``corpus.json``: what was rendered: format and version, env, seed, requested hours, size, fps, codec,
  label formats, the RL env's appearance for comparison, and per video its file, frames, split, route,
  seed, env options, appearance and why it ended. Written last: a folder without it is not a corpus.

Every 4th video (:data:`VAL_EVERY`; the last one of a corpus under four videos) is in split ``"val"``,
held out for probes. The whole corpus is a function of ``seed`` (and the package version).

Which simulator records is an env plugin's choice (``--env``): a plugin whose ``EnvSpec`` carries a
:class:`~offenc_bench.data.recording.CorpusRecorder` can render a corpus, and :func:`recorders` lists them;
this module writes what the recorder yields and imports no env plugin. The built-in ones:
``highway`` (the top-down view described above) and
``bullet``, the first-person camera of the pybullet env, mounted differently from the RL env's camera
(height, field of view, pitch) under its own randomised look: the dashcam setting of the paper. A
recorder turns a video's random stream into frames with labels; a new simulator adds its own.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from offenc_bench.data.recording import (
    GAP_CAP,
    PROBE_LABELS,
    CorpusRecorder,
    FrameRecord,
    InDomain,
    VideoPlan,
)
from offenc_bench.data.sources import CORPUS_FORMAT

#: 2: the autopilot weaves, lapses, follows traffic and warms up; probe labels in image units; val 1 in 4.
CORPUS_VERSION = 2
#: Videos cut short (a crash) below this many seconds are discarded.
MIN_VIDEO_SECONDS = 5.0
#: make-videos gives up after this many short videos in a row (a recorder that always crashes).
MAX_DISCARDS = 20
#: Every ``VAL_EVERY``-th video is held out as ``"val"``: a probe's confidence interval resamples held-out
#: videos, and needs some 20 of them (a suite's corpus of 90 short videos holds 22).
VAL_EVERY = 4




# -- one video ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VideoJob:
    """One video of a corpus to render: all its bytes depend on (picklable, for a worker process)."""

    env: str
    index: int
    frames: int
    image_size: int
    fps: int
    seed: int
    min_frames: int  #: a video cut shorter than this (a crash) is discarded
    looks: int | None = None
    in_domain: InDomain | None = None
    codec: str = "libx264"

    @property
    def name(self) -> str:
        return f"{self.env}-{self.index:05d}"


@dataclass(frozen=True)
class RenderedVideo:
    """A rendered video's files as bytes (None when it was discarded) and its ``corpus.json`` entry."""

    job: VideoJob
    frames: int
    meta: dict[str, Any]
    ended: str
    video: bytes | None
    labels: bytes | None

    def write(self, out: Path) -> None:
        """Write the video and its labels into corpus folder ``out``."""
        (out / "videos" / f"{self.job.name}.mp4").write_bytes(self.video or b"")
        (out / "labels" / f"{self.job.name}.npz").write_bytes(self.labels or b"")

    def entry(self) -> dict[str, Any]:
        """The video's entry in ``corpus.json`` (``split`` is added once all videos are known)."""
        return {"name": self.job.name, "file": f"{self.job.name}.mp4", "frames": self.frames,
                "seed": [self.job.seed, self.job.index], "ended": self.ended, **self.meta}


#: Renders jobs into videos, in order: :func:`make_videos`'s hook for rendering in parallel.
VideoRenderer = Callable[[Sequence[VideoJob]], Sequence[RenderedVideo]]


def render_video(job: VideoJob, on_frame: Callable[[], None] | None = None) -> RenderedVideo:
    """Record and encode one video (in memory; nothing is written): a function of ``job`` alone, so a
    video rendered in another process or on another node has the same bytes."""
    import tempfile

    recorder = recorders()[job.env]
    plan = VideoPlan(
        job.name, job.frames, job.image_size, job.fps, np.random.default_rng(np.random.SeedSequence([job.seed, job.index])),
        in_domain=job.in_domain,
        # the look's own stream: the same for every video of look k (a corpus' index, not its seed)
        look_rng=None if job.looks is None else np.random.default_rng([job.seed, 1 << 20, job.index % job.looks]),
    )
    if job.looks is not None:
        plan.meta["look"] = job.index % job.looks
    with tempfile.TemporaryDirectory(prefix="offenc-bench-video-") as tmp:
        path = Path(tmp, f"{job.name}.mp4")
        writer = VideoWriter(path, job.image_size, job.fps, job.codec)
        records: list[FrameRecord] = []
        for record in recorder.record(plan):
            writer.write(record.frame)
            record.frame = None  # the video holds it; keep only the labels in memory
            records.append(record)
            if on_frame is not None:
                on_frame()
        writer.close()
        if len(records) < job.min_frames:
            return RenderedVideo(job, len(records), dict(plan.meta), plan.ended, None, None)
        _save_labels(Path(tmp, f"{job.name}.npz"), records)
        return RenderedVideo(job, len(records), dict(plan.meta), plan.ended, path.read_bytes(),
                             Path(tmp, f"{job.name}.npz").read_bytes())


# -- writing ---------------------------------------------------------------------------------------------


def video_codec() -> str:
    """The encoder used: libx264 when the PyAV wheel has it, else MPEG-4 part 2."""
    import av

    return "libx264" if "libx264" in av.codecs_available else "mpeg4"


class VideoWriter:
    """Encodes uint8 RGB frames into an MP4 with PyAV (a keyframe every second for fast seeking)."""

    def __init__(self, path: Path, size: int, fps: int, codec: str) -> None:
        import av

        self._av = av
        self.container = av.open(str(path), "w")
        self.stream = self.container.add_stream(codec, rate=fps)
        self.stream.width = self.stream.height = size
        self.stream.pix_fmt = "yuv420p"
        self.stream.codec_context.gop_size = fps
        if codec == "libx264":
            self.stream.options = {"crf": "18", "preset": "veryfast"}
        else:
            self.stream.codec_context.bit_rate = 40 * size * size * fps // 10
        self.frames = 0

    def write(self, frame: np.ndarray) -> None:
        # Convert here with one swscale thread: a process holding swscale's worker threads must not fork
        # (the DataLoader's workers would hang).
        video_frame = self._av.VideoFrame.from_ndarray(frame, format="rgb24").reformat(
            format="yuv420p", threads=1
        )
        video_frame.pts = self.frames
        for packet in self.stream.encode(video_frame):
            self.container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def _save_labels(path: Path, records: list[FrameRecord]) -> None:
    n = len(records)
    k = max(1, max(len(r.boxes) for r in records))
    boxes = np.zeros((n, k, 5), dtype=np.float32)
    boxes[:, :, 0] = -1
    for i, r in enumerate(records):
        boxes[i, : len(r.boxes)] = r.boxes
    truth = {
        key: np.array([r.truth[key] for r in records], dtype=np.float32)
        for key in ("lateral_offset", "heading_error", "curvature_ahead", "gap_ahead", "speed", "steering", "s",
                    *PROBE_LABELS)
    }
    drivable = np.stack([r.drivable for r in records])
    np.savez_compressed(
        path,
        drivable=np.packbits(drivable, axis=-1),
        lanes=np.packbits(np.stack([r.lanes for r in records]), axis=-1),
        mask_size=np.array(drivable.shape[1:], dtype=np.int32),
        boxes=boxes,
        lane=np.array([r.truth["lane"] for r in records], dtype=np.int8),
        **truth,
    )


@dataclass(frozen=True)
class CorpusSummary:
    """What :func:`make_videos` wrote."""

    out: Path
    videos: int
    frames: int
    seconds: float
    render_seconds: float

    @property
    def frames_per_second(self) -> float:
        """Rendering throughput (frames per wall-clock second, labels and encoding included)."""
        return self.frames / self.render_seconds if self.render_seconds > 0 else float("inf")


def _progress(enabled: bool):
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        ProgressColumn,
        TextColumn,
        TimeRemainingColumn,
    )
    from rich.text import Text

    class FramesPerSecond(ProgressColumn):
        def render(self, task) -> Text:
            return Text(f"{task.speed or 0:.0f} frames/s")

    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        FramesPerSecond(),
        TimeRemainingColumn(),
        disable=not enabled,
    )


def make_videos(
    out: str | os.PathLike,
    hours: float,
    image_size: int = 128,
    fps: int = 10,
    seed: int = 0,
    env: str = "highway",
    video_seconds: float = 60.0,
    overwrite: bool = False,
    progress: bool = True,
    in_domain: InDomain | None = None,
    looks: int | None = None,
    render_many: VideoRenderer | None = None,
    render_parallel: int = 1,
) -> CorpusSummary:
    """Render ``hours`` of labelled driving video into ``out`` (layout in the module docstring).

    Args:
        out: the corpus folder; created if missing.
        hours: footage to render (e.g. 0.05 = 3 minutes).
        image_size: frame height and width (px), even, in [16, 512].
        fps: frames per second; also the simulation rate (``dt = 1/fps``), in [2, 50].
        seed: the corpus' random stream: same seed, same corpus.
        env: which simulator renders: an installed env plugin whose spec has a ``recorder``
            (:func:`recorders` lists them).
        video_seconds: length of each video; a crash or the route's end cut one short.
        overwrite: replace an existing corpus in ``out`` (else that is an error).
        progress: show a progress bar with frames/s.
        in_domain: record in the RL env's own setting (its options, look and routes) instead of a look per
            video: an in-domain corpus (:class:`~offenc_bench.data.recording.InDomain`).
        looks: a pool of this many looks (appearance and camera mount), each shared by every video that
            draws it (video ``i`` takes look ``i mod looks``), so that videos of one look are each other's
            negatives and recognising the look does not solve a contrastive task; None: every video its own.
        render_many: renders a list of :class:`VideoJob` into their :class:`RenderedVideo`, in order
            (e.g. as parallel Ray tasks); None renders each video here, in turn. Either way the corpus is
            the same, byte for byte: videos are rendered ahead at full length ``render_parallel`` at a time,
            and the last one, cut to what is left, again.
        render_parallel: how many videos ``render_many`` gets at once.

    Returns:
        a :class:`CorpusSummary`; open the corpus with :func:`offenc_bench.data.open_source`.
    """
    out = Path(out)
    available = recorders()
    if env not in available:
        raise ValueError(f"env {env!r} offers no corpus recorder for make-videos; envs that do: "
                         f"{', '.join(sorted(available)) or 'none installed'}")
    if in_domain is not None and not available[env].in_domain:
        raise ValueError(f"env {env!r}'s corpus recorder cannot record in the RL env's own setting "
                         "(in_domain); use a transfer corpus for it")
    if looks is not None and (isinstance(looks, bool) or not isinstance(looks, int) or looks < 1):
        raise ValueError(f"looks must be a positive integer (the size of the pool of shared looks), got {looks!r}")
    if looks is not None and in_domain is not None:
        raise ValueError("an in-domain corpus has the RL env's one look; looks is for transfer corpora")
    if not (isinstance(hours, (int, float)) and math.isfinite(hours) and hours > 0):
        raise ValueError(f"hours must be a positive number, got {hours!r}")
    if (
        isinstance(image_size, bool)
        or not isinstance(image_size, int)
        or not 16 <= image_size <= 512
        or image_size % 2
    ):
        raise ValueError(
            f"image_size must be an even integer in [16, 512] (H.264 needs even sizes), got {image_size!r}"
        )
    if isinstance(fps, bool) or not isinstance(fps, int) or not 2 <= fps <= 50:
        raise ValueError(f"fps must be an integer in [2, 50], got {fps!r}")
    if not video_seconds >= MIN_VIDEO_SECONDS:
        raise ValueError(f"video_seconds must be at least {MIN_VIDEO_SECONDS}, got {video_seconds!r}")
    existing = [p for p in (out / "corpus.json", out / "videos", out / "labels") if p.exists()]
    if existing and not overwrite:
        raise FileExistsError(
            f"{out} already holds a corpus ({existing[0].name}); pass overwrite=True "
            "(--overwrite) or choose another folder"
        )
    for path in existing:
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    (out / "videos").mkdir(parents=True, exist_ok=True)
    (out / "labels").mkdir(parents=True, exist_ok=True)

    from offenc_bench import __version__
    recorder, codec = available[env], video_codec()
    total = max(1, round(hours * 3600 * fps))
    per_video = max(round(video_seconds * fps), 2)
    min_frames = round(MIN_VIDEO_SECONDS * fps)

    def job(index: int, frames: int) -> VideoJob:
        return VideoJob(env, index, frames, image_size, fps, seed, min_frames, looks, in_domain, codec)

    entries: list[dict[str, Any]] = []
    done = index = discarded = 0
    ahead: dict[int, RenderedVideo] = {}  # render_many's videos rendered ahead at full length, by index
    started = time.perf_counter()
    with _progress(progress) as bar:
        task = bar.add_task(f"make-videos {env}", total=total)
        while done < total:
            # the serial rule: full videos, the last one cut to what is left (kept at its minimum length)
            frames = max(min(per_video, total - done), min(min_frames, per_video))
            if done + frames > total:  # a last video kept at its minimum length: the bar grows with it
                bar.update(task, total=done + frames)
            video = ahead.pop(index, None)
            if video is None or video.job.frames != frames:
                if render_many is None:
                    video = render_video(job(index, frames), on_frame=lambda: bar.advance(task))
                    bar.advance(task, -video.frames)  # counted again below, once it is kept
                elif frames == per_video:  # a wave of full videos, as many as render_many renders at once
                    width = max(1, render_parallel)
                    ahead = dict(zip(range(index, index + width),
                                     render_many([job(i, per_video) for i in range(index, index + width)])))
                    video = ahead.pop(index)
                else:
                    [video] = render_many([job(index, frames)])
            index += 1
            if video.video is None:  # a crash right after the start: not worth keeping
                discarded += 1
                if discarded >= MAX_DISCARDS:
                    raise RuntimeError(
                        f"{discarded} videos in a row ended within {MIN_VIDEO_SECONDS:g} s (last: "
                        f"{video.ended}); the {env!r} recorder cannot drive this setup"
                    )
                continue
            discarded = 0
            video.write(out)
            bar.advance(task, video.frames)
            done += video.frames
            entries.append(video.entry())
    elapsed = time.perf_counter() - started
    for k, entry in enumerate(entries):
        last_of_few = 2 <= len(entries) < VAL_EVERY and k == len(entries) - 1
        entry["split"] = "val" if k % VAL_EVERY == VAL_EVERY - 1 or last_of_few else "train"
    info = {
        "format": CORPUS_FORMAT,
        "version": CORPUS_VERSION,
        "generator": f"offenc-bench {__version__} make-videos",
        "env": env,
        "seed": seed,
        "hours_requested": hours,
        "image_size": image_size,
        "fps": fps,
        "video_seconds": video_seconds,
        "codec": codec,
        "frames": done,
        "seconds": done / fps,
        "labels": {
            "drivable": "uint8 (N, H, ceil(W/8)): np.packbits(axis=-1) of the bool road mask (no vehicle)",
            "lanes": "uint8 (N, H, ceil(W/8)): np.packbits(axis=-1) of the bool lane-paint mask",
            "mask_size": "(H, W)",
            "boxes": "float32 (N, K, 5): class, cx, cy, w, h in [0, 1] (x right, y down); class -1 pads",
            "box_classes": list(recorder.box_classes),
            "lateral_offset": "float32 (N,) m from the lane centre, positive left",
            "heading_error": "float32 (N,) rad, body minus road heading, positive left",
            "curvature_ahead": "float32 (N,) 1/m, the road's mean curvature over the next metres, positive left",
            "gap_ahead": f"float32 (N,) m bumper to bumper to the vehicle in the ego's path, <= {GAP_CAP:g}",
            "speed": "float32 (N,) m/s",
            "steering": "float32 (N,) command in [-1, 1]",
            "s": "float32 (N,) m along the route",
            "lane": "int8 (N,) 0 = rightmost",
            **{key: f"float32 (N,) {text}" for key, (_, text) in recorder.probe_units.items()},
        },
        # The unit of each probe target (offenc_bench.run.probe.linear reads it into its results).
        "probe_units": {key.removeprefix("probe_"): unit for key, (unit, _) in recorder.probe_units.items()},
        "appearance_note": recorder.appearance_note if in_domain is None else "in-domain: every video is an "
                           "episode of the RL env in its own look, camera and options, on the suite's routes",
        "rl_appearance": recorder.rl_appearance() if recorder.rl_appearance else None,
        **({} if in_domain is None else {"in_domain": in_domain.as_dict()}),
        **({} if looks is None else {"looks": looks}),
        "videos": entries,
    }
    tmp = out / "corpus.json.tmp"
    tmp.write_text(json.dumps(info, indent=1))
    tmp.replace(out / "corpus.json")
    return CorpusSummary(out, len(entries), done, done / fps, elapsed)


# -- a contact sheet for the docs ------------------------------------------------------------------------


def save_contact_sheet(
    corpus: str | os.PathLike, png: str | os.PathLike, count: int = 6, scale: int = 2
) -> Path:
    """A PNG of ``count`` frames from different videos of a corpus over their drivable and lane masks
    (and vehicle boxes): one column per frame, rows frame / masks, each pixel ``scale`` times."""
    from PIL import Image, ImageDraw

    from offenc_bench.data.sources import Box, FrameReader, open_source

    source = open_source(corpus)
    videos = source.videos[:: max(1, len(source.videos) // count)][:count]
    reader, tiles = FrameReader(), []
    for video in videos:
        index = video.frames // 2
        frame, _ = reader.read(video, [index], Box(0, 0, 1, 1), video.width)
        with np.load(video.labels) as labels:
            width = int(labels["mask_size"][1])
            drivable = np.unpackbits(labels["drivable"][index], axis=-1, count=width).astype(bool)
            lanes = np.unpackbits(labels["lanes"][index], axis=-1, count=width).astype(bool)
            boxes = labels["boxes"][index]
        masks = np.zeros_like(frame[0])
        masks[drivable] = (60, 160, 60)
        masks[lanes] = (255, 255, 255)
        tile = Image.fromarray(np.concatenate([frame[0], masks], axis=0))
        tile = tile.resize((tile.width * scale, tile.height * scale), Image.NEAREST)
        draw = ImageDraw.Draw(tile)
        size = video.width * scale
        for cls, cx, cy, w, h in boxes[boxes[:, 0] >= 0]:
            x0, y0 = (cx - w / 2) * size, (cy - h / 2) * size + size
            draw.rectangle(
                [x0, y0, x0 + w * size, y0 + h * size], outline=(255, 80, 80) if cls == 0 else (80, 160, 255)
            )
        tiles.append(tile)
    sheet = Image.new("RGB", (sum(t.width for t in tiles) + 2 * (len(tiles) - 1), tiles[0].height), "white")
    x = 0
    for tile in tiles:
        sheet.paste(tile, (x, 0))
        x += tile.width + 2
    reader.close()
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(png)
    return png


def recorders() -> dict[str, CorpusRecorder]:
    """``{env name: its corpus recorder}`` of every installed env plugin that offers one (through the
    plugin registry: the core imports no env plugin)."""
    from offenc_bench.plugins import get_registry

    registry = get_registry()
    specs = {name: registry.get("env", name) for name in registry.names("env")}
    return {name: spec.recorder for name, spec in specs.items() if getattr(spec, "recorder", None) is not None}

