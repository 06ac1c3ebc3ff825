"""``offenc-bench make-videos --out DIR --hours H``: a labelled driving-video corpus for pretraining and the probe."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from offenc_bench.data.corpus import MIN_VIDEO_SECONDS, CorpusSummary, make_videos
from offenc_bench.plugins import PluginRegistry


def add_parser(commands: Any) -> None:
    """``offenc-bench make-videos``'s arguments."""
    parser = commands.add_parser(
        "make-videos", help="render a labelled driving-video corpus for pretraining",
        description="Drive our simulators with an autopilot and a camera whose look differs from the RL envs, "
                    "and write videos/*.mp4, labels/*.npz (drivable area, lane lines, vehicle boxes, probe "
                    "targets) and corpus.json.")
    add_arguments(parser)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The command-line arguments of ``offenc-bench make-videos``."""
    parser.add_argument("--out", required=True, type=Path, help="corpus folder to write")
    parser.add_argument("--hours", required=True, type=float, help="hours of footage (0.05 = 3 minutes)")
    parser.add_argument("--image-size", type=int, default=128, help="frame size in px (default 128)")
    parser.add_argument("--fps", type=int, default=10, help="frames per second (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--env", default="highway",
                        help="the env plugin that renders (one whose spec offers a corpus recorder: highway, "
                             "bullet, or a third party's; default highway)")
    parser.add_argument("--video-seconds", type=float, default=60.0,
                        help=f"length of each video in s (default 60, at least {MIN_VIDEO_SECONDS:g})")
    parser.add_argument("--looks", type=int, default=None,
                        help="a pool of this many looks (appearance and camera mount) shared by the videos "
                             "(default: every video its own look)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing corpus in --out")


def command(registry: PluginRegistry, args: argparse.Namespace) -> int:
    """Render the corpus the parsed arguments describe and print what was written (``registry``: unused,
    the recorders come from the plugin registry inside :func:`make_videos`)."""
    try:
        summary = _render_from_args(args)
    except (ValueError, FileExistsError) as err:  # a bad value or an existing corpus: one line, exit 2
        print(f"error: make-videos: {err}", file=sys.stderr)
        return 2
    print(
        f"wrote {summary.videos} videos, {summary.frames} frames ({summary.seconds / 60:.1f} min) to "
        f"{summary.out} at {summary.frames_per_second:.0f} frames/s"
    )
    return 0


def _render_from_args(args: argparse.Namespace) -> CorpusSummary:
    return make_videos(
        args.out,
        args.hours,
        image_size=args.image_size,
        fps=args.fps,
        seed=args.seed,
        env=args.env,
        video_seconds=args.video_seconds,
        overwrite=args.overwrite,
        looks=args.looks,
    )
