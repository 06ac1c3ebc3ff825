"""One time scale: the frame interval of pretraining clips, probe clips and the RL frame stack.

A frozen encoder sees 4 frames. Trained on clips whose frames are 0.2 s apart and used on an env whose
steps are 0.1 s apart, it reads motion at half the speed it learned. So the clip samplers take every
``stride``-th frame of a video, with ``stride = frame_interval x fps`` a whole number, and a suite's
``frame_interval`` is its env's step (``1 / env.metadata["render_fps"]``, the Gymnasium field every
env plugin sets). The video's frame rate is read from the file (PyAV), or from ``corpus.json`` for a
make-videos corpus; frame folders have none, and then ``stride`` must be given.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from offenc_bench.data.sources import VideoSource

#: The envs' default step (``dt`` 0.1 s): the frame interval where nothing else says otherwise.
DEFAULT_FRAME_INTERVAL = 0.1

#: How far ``frame_interval x fps`` may be from a whole number and still count as one (float noise).
TOLERANCE = 1e-3


def env_frame_interval(metadata: Mapping[str, Any], who: str = "the env") -> float:
    """Seconds between two steps of an env, from its Gymnasium ``metadata["render_fps"]``."""
    fps = metadata.get("render_fps")
    if isinstance(fps, bool) or not isinstance(fps, int | float) or not fps > 0:
        raise ValueError(f"{who} must set metadata['render_fps'] (its steps per second) to a positive "
                         f"number so clips can match its frame interval, got {fps!r}")
    return 1.0 / float(fps)


def source_fps(source: VideoSource) -> float | None:
    """The frame rate every video of ``source`` shares; ``None`` when it is unknown (frame folders).

    Raises ``ValueError`` naming two videos when the rates differ: one stride cannot serve both.
    """
    rates = {v.name: v.fps for v in source.videos}
    if any(fps is None for fps in rates.values()):
        return None
    first = next(iter(rates.items()))
    for name, fps in rates.items():
        if abs(fps - first[1]) > TOLERANCE * first[1]:
            raise ValueError(f"{source.root}: videos {first[0]} ({first[1]:g} fps) and {name} ({fps:g} fps) have "
                             "different frame rates, so no one stride gives every clip the same frame interval; "
                             "keep videos of one frame rate in a folder")
    return float(first[1])


def frame_stride(fps: float, interval: float, what: str) -> int:
    """``interval x fps`` as a whole number of frames (at least 1), or a ``ValueError`` saying what to change.

    ``what`` names the frames in the message (for example ``"corpus data/c (10 fps)"``).
    """
    frames = interval * fps
    stride = round(frames)
    if stride < 1 or abs(frames - stride) > TOLERANCE * max(1.0, frames):
        hint = ", ".join(f"{k / fps:g}" for k in range(1, 4))
        raise ValueError(
            f"{what}: frames are {1 / fps:g} s apart, and a frame interval of {interval:g} s is {frames:g} "
            f"frames, not a whole number; use a frame interval that is a multiple of {1 / fps:g} s "
            f"({hint}, ...) or video at a frame rate that is a multiple of {1 / interval:g} fps"
        )
    return stride


def clip_stride(source: VideoSource, interval: float | None, stride: int | None = None) -> int:
    """The stride that gives ``source``'s clips frames ``interval`` seconds apart.

    ``interval`` None: ``stride`` as given, else :data:`DEFAULT_FRAME_INTERVAL` (for frame folders, which
    have no frame rate, stride 1 with a warning). Given both, they must agree where the frame rate is
    known; with an interval, frame folders need ``stride``.
    """
    if interval is None and stride is not None:
        return stride
    fps = source_fps(source)
    if interval is None:
        if fps is None:  # nothing says what time scale these frames are on: every frame, as they come
            warnings.warn(f"{source.root}: frame folders have no frame rate; clips take consecutive frames "
                          "(stride 1). Set `stride` (or a suite's env) to put them on a known time scale",
                          stacklevel=2)
            return 1
        interval = DEFAULT_FRAME_INTERVAL
    if fps is None:
        if stride is None:
            raise ValueError(f"{source.root}: frame folders have no frame rate, so the clip stride cannot be "
                             f"derived from a {interval:g} s frame interval; set `stride` (frames) explicitly")
        return stride
    derived = frame_stride(fps, interval, f"{source.root} ({fps:g} fps)")
    if stride is not None and stride != derived:
        raise ValueError(f"stride {stride} gives clips {stride / fps:g} s apart at {source.root}'s {fps:g} fps, "
                         f"but the frame interval is {interval:g} s (stride {derived}); drop `stride` to derive it")
    return derived
