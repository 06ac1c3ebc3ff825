"""What an env plugin's corpus recorder gives ``make-videos``: labelled frames, one video at a time.

An env plugin that can render a pretraining corpus puts a :class:`CorpusRecorder` on its
:class:`~offenc_bench.contracts.EnvSpec` (``recorder=``). ``offenc-bench make-videos --env NAME`` (and a
suite's ``corpus:`` block) then draws each video's random stream (:class:`VideoPlan`) and calls
``recorder.record(plan)``, which yields up to ``plan.frames`` :class:`FrameRecord` s (the frame, its
drivable-area and lane-paint masks, its boxes and the ground truth, the probe's targets included) and
fills ``plan.meta`` (route, options, look: written into ``corpus.json``) and ``plan.ended``. The core
writes the videos, labels and ``corpus.json``; it knows no simulator.

Two kinds of corpus: a *transfer* corpus (``plan.in_domain`` None), where every video draws its own look,
camera and road and none is the RL env's (the paper's BDD100K-to-CARLA setting), and an *in-domain* one
(``plan.in_domain`` an :class:`InDomain`), recorded by the RL env itself with a suite's env options, look
and routes: what the agent will see, for the in-domain probe and the oracle control. A recorder that
cannot record in-domain says so (``CorpusRecorder.in_domain = False``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: ``gap_ahead`` is capped here (m): about the farthest the camera sees ahead.
GAP_CAP = 30.0

#: The ground truth a corpus carries for the linear probe (:mod:`offenc_bench.run.probe.linear`), in result order:
#: defined here, with the labels that hold it, so the suite schema and the probe both read it from below.
PROBE_TARGETS = ("lateral_offset", "heading_error", "gap_ahead", "road_offset")
#: The label arrays that hold those targets, in the units the recorder's frame shows them in; every
#: recorder writes them.
PROBE_LABELS = tuple(f"probe_{target}" for target in PROBE_TARGETS)


@dataclass
class FrameRecord:
    """One rendered frame and what it shows: ``frame`` uint8 (H, W, 3); ``drivable``, ``lanes`` bool
    (H, W); ``boxes`` float32 (K, 5) (class, cx, cy, w, h in [0, 1]); ``truth``: the ground truth
    (``lateral_offset``, ``heading_error``, ``gap_ahead``, ``speed``, ``steering``, ``s``, ``lane``) and the
    probe's targets (:data:`PROBE_LABELS`)."""

    frame: np.ndarray  # uint8 (H, W, 3)
    drivable: np.ndarray  # bool (H, W)
    lanes: np.ndarray  # bool (H, W)
    boxes: np.ndarray  # float32 (K, 5)
    truth: dict[str, float]


@dataclass(frozen=True)
class InDomain:
    """The RL env's own setting for an in-domain corpus: the suite's env options (as written there; the
    recorder fills in the rest with the env's defaults, and sets ``image_size`` and ``dt`` from the corpus)
    and the routes the suite drives (``route_file``: a path the recorder can open; ``route_ids``)."""

    env_options: Mapping[str, Any]
    route_file: str
    route_ids: tuple[str, ...]

    def as_dict(self) -> dict[str, Any]:
        """Plain data for ``corpus.json``: the route file by name and content hash (a path would make the
        corpus' fingerprint depend on where the repository sits)."""
        import hashlib
        from pathlib import Path

        path = Path(self.route_file)
        return {"env_options": dict(self.env_options), "route_file": path.name,
                "route_file_sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
                "route_ids": list(self.route_ids)}


@dataclass
class VideoPlan:
    """What one video records: the recorder fills ``meta`` (route, options, appearance) and ``ended``.
    ``in_domain``: record in the RL env's own setting instead of a look of the video's own (see the
    module docstring)."""

    name: str
    frames: int
    image_size: int
    fps: int
    rng: np.random.Generator
    meta: dict[str, Any] = field(default_factory=dict)
    ended: str = "length"
    in_domain: InDomain | None = None
    #: A transfer corpus with a pool of shared looks (``make_videos(looks=N)``): the stream this video's
    #: look (appearance and camera mount) is drawn from, the same for every video of that look; None: the
    #: recorder draws the look from ``rng`` like the rest (a look of the video's own).
    look_rng: np.random.Generator | None = None

    @property
    def look_stream(self) -> np.random.Generator:
        """The stream a recorder draws the video's look from: the shared look's, else the video's own."""
        return self.look_rng if self.look_rng is not None else self.rng


#: A recorder yields up to ``plan.frames`` records for one video, filling ``plan.meta`` and ``plan.ended``.
Recorder = Callable[[VideoPlan], Iterator[FrameRecord]]


@dataclass(frozen=True)
class CorpusRecorder:
    """An env plugin's corpus recorder (``EnvSpec.recorder``).

    Attributes:
        record: ``record(plan) -> Iterator[FrameRecord]``, one video (see the module docstring).
        probe_units: for each of :data:`PROBE_LABELS`, ``(unit, what it measures)`` in this recorder's
            frame (written into ``corpus.json``: ``labels`` and ``probe_units``).
        box_classes: the names of the box classes, by class index.
        rl_appearance: the RL env's own look (``corpus.json`` keeps it for comparison), or None.
        appearance_note: how the corpus' looks differ from the RL env's, in one sentence.
        in_domain: whether ``record`` honours ``plan.in_domain`` (records in the RL env's own setting).
    """

    record: Recorder
    probe_units: Mapping[str, tuple[str, str]]
    box_classes: tuple[str, ...] = ("vehicle", "ego")
    rl_appearance: Callable[[], dict[str, Any]] | None = None
    appearance_note: str = ""
    in_domain: bool = False

    def __post_init__(self) -> None:
        if set(self.probe_units) != set(PROBE_LABELS):
            raise ValueError(f"a CorpusRecorder's probe_units must describe exactly {', '.join(PROBE_LABELS)}, "
                             f"got {sorted(self.probe_units)}")
